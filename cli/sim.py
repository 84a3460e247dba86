"""`sambar demos generate`, `sambar pretrain`, `sambar eval`, `sambar quickstart`: the simulator side."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from sambar_artifacts.bundle import Bundle, check_bundle_output
from sambar_artifacts.data import concat_demos, load_demos, write_demos
from sambar_artifacts.errors import SambarError
from sambar_artifacts.evaluate import plot_task_success
from sambar_artifacts.finetune import TrainConfig, check_pretrain, pretrain as run_pretrain
from sambar_artifacts.experiments.retention import check_retention, evaluate_bundle, latest_evaluation
from sambar_artifacts.sim import cached_demos, get_suite, list_suites, record_demos
from sambar_artifacts.training.config import PRETRAIN_DEFAULTS

from ._common import MetricsLogger, StepProgress, check_log_to, config_callback, console, err_console, examples, handle_errors, note, percent, save_resolved_config
from ._params import config_options

app = typer.Typer()
_SUITE_HELP = f"Simulator suite: {', '.join(list_suites())}."
demos_app = typer.Typer(help="Make demonstration sets.", no_args_is_help=True)


def _stage_bars(enabled: bool):
    """A factory of one progress bar per stage, each closed when the next one starts."""
    state: dict = {"bar": None}

    def stage(description: str, total: int):
        if state["bar"] is not None:
            state["bar"].__exit__(None, None, None)
        bar = StepProgress(description, total, enabled=enabled).__enter__()
        state["bar"] = bar
        return lambda done, total_=total: bar.advance_to(done, total_)

    def close() -> None:
        if state["bar"] is not None:
            state["bar"].__exit__(None, None, None)
            state["bar"] = None

    return stage, close


@demos_app.command("generate", epilog=examples("sambar demos generate --tasks reach-v3,push-v3 --episodes 20 -o demos/two"))
@handle_errors
def demos_generate(
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset directory (LeRobotDataset v3).")],
    task: Annotated[list[str], typer.Option("--tasks", "--task", help="Comma-separated task names or a set (mt10); repeatable.")],
    suite: Annotated[str, typer.Option(help=_SUITE_HELP)] = "metaworld",
    episodes: Annotated[int, typer.Option(help="Successful episodes per task.")] = 50,
    seed: Annotated[int, typer.Option(help="Demo seed (demo goals never overlap evaluation goals).")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing dataset.")] = False,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
) -> None:
    """Record scripted-expert demonstrations (successful episodes only) with each task's instruction."""
    s = get_suite(suite)
    tasks = s.resolve_tasks([t for item in task for t in item.split(",") if t])
    if out.exists() and not overwrite:
        raise SambarError(f"{out}: dataset directory already exists (pass --overwrite to replace it)")
    all_eps, stats = [], []
    stage, close = _stage_bars(progress)
    try:
        for t in tasks:
            eps, st = record_demos(s, t, episodes, seed, progress=stage(f"demos {t}", episodes))
            all_eps += eps
            stats.append({k: v for k, v in st.items() if k != "goals"})
    finally:
        close()
    write_demos(out, all_eps, overwrite=overwrite, extra_info={"generation": stats})
    for st in stats:
        console.print(f"{st['task']}: kept {st['kept']} of {st['attempted']} expert episodes ({st['failed']} failed), {st['frames']} frames", highlight=False)
    console.print(f"[green]wrote[/] {out}", highlight=False)


# Every training field bar checkpoint_every: pretraining has no resume.
_PRETRAIN_FIELDS = tuple(f.name for f in fields(TrainConfig) if f.name != "checkpoint_every")


@app.command("pretrain", epilog=examples(
    "sambar pretrain --tasks mt10 -o pretrained",
    "sambar pretrain --data demos/two --tasks reach-v3 -o reach-only",
    "sambar pretrain --config pretrain.yaml --steps 2000",
))
@handle_errors
@config_options(TrainConfig, only=_PRETRAIN_FIELDS, defaults=PRETRAIN_DEFAULTS)
def pretrain(
    ctx: typer.Context,
    out: Annotated[Path, typer.Option("--out", "-o", help="The pretrained bundle's directory.")],
    config: Annotated[Optional[Path], typer.Option("--config", "-c", is_eager=True, callback=config_callback(), help="YAML file of options (any flag by name); the command line overrides it.")] = None,
    tasks: Annotated[Optional[str], typer.Option(help="mt10, all, or comma-separated task names [mt10; with --data: every task in it].")] = None,
    suite: Annotated[str, typer.Option(help=_SUITE_HELP)] = "metaworld",
    data: Annotated[Optional[Path], typer.Option(help="Use this demo set instead of generating demos.")] = None,
    episodes: Annotated[int, typer.Option(help="Demo episodes per task to generate.")] = 50,
    demo_seed: Annotated[int, typer.Option(help="Demo seed.")] = 0,
    hidden: Annotated[Optional[str], typer.Option(help="Hidden layer widths, e.g. 256,256 (default: the family's).")] = None,
    log_to: Annotated[Optional[str], typer.Option("--log-to", metavar="tensorboard|wandb", help="Also log metrics to TensorBoard (OUT.tb) or W&B.")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing bundle.")] = False,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
    family: Annotated[str, typer.Option(help="Policy family of the new policy.")] = "mlp-gaussian",
    trust_remote_code: Annotated[bool, typer.Option(help="Allow a policy family given as 'package.module:factory' that is not built in or installed (importing it runs its code).")] = False,
    train: TrainConfig | None = None,
) -> None:
    """Multi-task BC of the built-in policy on m tasks, then Ω̄₀ = the mean per-task importance."""
    check_bundle_output(out, overwrite)
    check_log_to(log_to)
    # Every argument before any work (generating demos takes minutes): suite, tasks, family, config.
    s = get_suite(suite)
    wanted = s.resolve_tasks(tasks) if tasks is not None else None
    cfg = train or TrainConfig(**PRETRAIN_DEFAULTS)
    check_pretrain(family, cfg, trust_remote_code=trust_remote_code)
    stage, close = _stage_bars(progress)
    logger = MetricsLogger(log_to, out, ctx.params, every=cfg.log_every)
    try:
        if data is not None:
            demos = load_demos(data)
        else:
            names = wanted or s.resolve_tasks("mt10")
            sets = []
            cache = out.parent / f"{out.name}.demos"
            for t in names:
                sets.append(cached_demos(s, t, cache / t, episodes, demo_seed, make_progress=lambda t=t: stage(f"demos {t}", episodes)))
            demos = concat_demos(sets)
        bar = stage("pretrain (multi-task BC)", cfg.steps)
        bundle = run_pretrain(
            demos, out=out, config=cfg, overwrite=overwrite, tasks=wanted if data is not None else None,
            policy_config={"hidden": [int(h) for h in hidden.split(",")]} if hidden else None,
            family_name=family, trust_remote_code=trust_remote_code,
            progress=lambda st, n, m: (bar(st, n), logger(st, n, m)),
        )
    finally:
        close()
        logger.close()
    saved = save_resolved_config(out.parent / f"{out.name}.config.yaml", ctx.params)
    console.print(f"[green]wrote[/] {out}: {bundle.task_count.pretrain} pretraining tasks with Ω̄₀ ({bundle.content_id})", highlight=False, soft_wrap=True)
    note(f"options in {saved} (rerun with --config {saved})")


def _pct(m: dict | None) -> str:
    if not m:
        return "–"
    return f"{100 * m['mean']:.1f}" + (f" ± {100 * m['ci']:.1f}" if m.get("ci") is not None else "")


@app.command("eval", epilog=examples(
    "sambar eval faucet --episodes 10 --seeds 5 --plot faucet.png",
    "sambar eval faucet --against pretrained --max-drop 10 --min-finetune-sr 80",
))
@handle_errors
def eval_(
    bundle: Annotated[Path, typer.Argument(help="Bundle to evaluate.")],
    suite: Annotated[str, typer.Option(help=_SUITE_HELP)] = "metaworld",
    tasks: Annotated[str, typer.Option(help="all | pretrain | finetune | comma-separated names.")] = "all",
    episodes: Annotated[int, typer.Option(help="Episodes per task and seed.")] = 10,
    seeds: Annotated[int, typer.Option(help="Evaluation seeds (0..N-1).")] = 5,
    against: Annotated[Optional[Path], typer.Option(help="Parent bundle: report per-task drops against its recorded (or a fresh) evaluation.")] = None,
    max_drop: Annotated[Optional[float], typer.Option(help="Fail (exit 1) if any parent task drops more than this many points (%).")] = None,
    min_pretrain_sr: Annotated[Optional[float], typer.Option(help="Fail if Pretrain SR is below this percentage (0–100).")] = None,
    min_finetune_sr: Annotated[Optional[float], typer.Option(help="Fail if Finetune SR is below this percentage (0–100).")] = None,
    workers: Annotated[Optional[int], typer.Option(help="Rollout worker processes (default: all cores).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the evaluation record (and gate) as JSON.")] = False,
    plot: Annotated[Optional[Path], typer.Option(help="Write a PNG bar chart of per-task SR.")] = None,
    record: Annotated[bool, typer.Option(help="Record the evaluation in the bundle's manifest (the --against parent is never changed).")] = False,
    use_recorded: Annotated[bool, typer.Option(help="Gate against the parent's recorded evaluation (bound to its content id) instead of evaluating it afresh.")] = False,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
    trust_remote_code: Annotated[bool, typer.Option(help="Allow a policy family given as 'package.module:factory' that is not built in or installed (importing it runs its code).")] = False,
) -> None:
    """Per-task success rates, Pretrain / Finetune / Weighted Avg SR (mean ± 95% CI over seeds); optional retention gate."""
    # Every argument is checked before the (long) evaluation starts.
    if max_drop is not None and against is None:
        raise SambarError("--max-drop needs --against PARENT")
    if max_drop is not None and not max_drop >= 0:
        raise SambarError(f"--max-drop: percentage points >= 0, got {max_drop:g}")
    min_pre, min_ft = percent(min_pretrain_sr, "--min-pretrain-sr"), percent(min_finetune_sr, "--min-finetune-sr")
    b = Bundle.load(bundle)
    parent_bundle = Bundle.load(against) if against is not None else None
    if tasks not in ("all", "pretrain", "finetune"):
        get_suite(suite).resolve_tasks(tasks)  # a typo fails now, not after the simulator started
    stage, close = _stage_bars(progress and not as_json)
    parent_rec, parent_source = None, None
    try:
        rec = evaluate_bundle(b, suite=suite, tasks=tasks, episodes=episodes, seeds=seeds, workers=workers, record=record,
                              progress=stage(f"evaluate {bundle.name}", 1), trust_remote_code=trust_remote_code)
        if parent_bundle is not None:
            parent = parent_bundle
            parent_tasks = [t["name"] for t in parent.tasks if t["name"] in rec["per_task"]] or None
            # A recorded evaluation is only as trustworthy as whoever wrote the parent's manifest:
            # the gate evaluates the parent afresh unless asked to use the record, and says which.
            parent_rec = latest_evaluation(parent, suite, parent_tasks, episodes) if use_recorded else None
            parent_source = "recorded"
            if use_recorded and parent_rec is None:
                note(f"{against}: no recorded evaluation bound to {parent.content_id} covers these tasks; evaluating it afresh")
            if parent_rec is None:
                parent_source = "fresh"
                # Evaluated fresh and not recorded: an evaluation never modifies the parent.
                parent_rec = evaluate_bundle(parent, suite=suite, tasks=parent_tasks or tasks, episodes=episodes, seeds=seeds,
                                             workers=workers, record=False, progress=stage(f"evaluate {against.name}", 1),
                                             trust_remote_code=trust_remote_code)
    finally:
        close()
    broken = check_retention(rec, parent_rec, max_drop=max_drop, min_pretrain_sr=min_pre, min_finetune_sr=min_ft)
    if plot is not None:
        plot_task_success(rec, plot, title=f"{bundle.name} ({suite}, {episodes} episodes × {len(rec['seeds'])} seeds)",
                          parent=parent_rec, parent_label=against.name if against is not None else "parent")
    if as_json:
        typer.echo(json.dumps({"evaluation": rec, "parent": parent_rec, "parent_source": parent_source,
                               "gate": {"passed": not broken, "violations": broken}}, indent=2))
    else:
        t = Table(title=f"{escape(str(bundle))} on {suite}: {episodes} episodes × {len(rec['seeds'])} seeds, SR % (mean ± 95% CI)")
        for col in ("task", "role", "SR"):
            t.add_column(col)
        if parent_rec:
            t.add_column("parent")
            t.add_column("drop")
        pre_set = set(rec["pretrain_tasks"])
        for name, v in rec["per_task"].items():
            row = [name, "pretrain" if name in pre_set else "finetune", _pct({"mean": v["sr"], "ci": v["ci"]})]
            if parent_rec:
                p = parent_rec["per_task"].get(name)
                row += [f"{100 * p['sr']:.1f}" if p else "–", f"{100 * (p['sr'] - v['sr']):+.1f}" if p else "–"]
            t.add_row(*row)
        console.print(t)
        m = rec["metrics"]
        console.print(f"Pretrain SR {_pct(m['pretrain_sr'])}   Finetune SR {_pct(m['finetune_sr'])}   Weighted Avg SR {_pct(m['weighted_avg_sr'])}", highlight=False)
        if parent_rec is not None:
            console.print(f"parent {against}: {'its recorded evaluation' if parent_source == 'recorded' else 'evaluated afresh (pass --use-recorded to use its recorded evaluation)'}",
                          highlight=False, markup=False)
    if broken:
        for msg in broken:
            err_console.print(f"[bold red]gate:[/] {escape(msg)}", highlight=False, soft_wrap=True)
        raise typer.Exit(1)


@app.command("quickstart", epilog=examples("sambar quickstart", "sambar quickstart -o qs --new-task door-unlock-v3 --seeds 3"))
@handle_errors
def quickstart(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (bundles, demos, summary table and plot).")] = Path("quickstart-out"),
    pretrain_tasks: Annotated[Optional[str], typer.Option(help="Comma-separated pretraining tasks.")] = None,
    new_task: Annotated[Optional[str], typer.Option(help="The new task to learn.")] = None,
    episodes: Annotated[Optional[int], typer.Option(help="Evaluation episodes per task and seed.")] = None,
    seeds: Annotated[Optional[int], typer.Option(help="Evaluation seeds.")] = None,
    family: Annotated[str, typer.Option(help="Policy family of the pretrained policy: mlp-gaussian, mlp-mse or mlp-flow (docs/policies.md).")] = "mlp-mse",
    overwrite: Annotated[bool, typer.Option(help="Retrain bundles that already exist in OUT (demos are reused).")] = False,
    progress: Annotated[bool, typer.Option(help="Show progress bars.")] = True,
) -> None:
    """The main job: demos → pretrain with Ω̄₀ → finetune a new task with sft, sambar, sambar-ramp and cotrain (replay, the ceiling) → evaluate → compare."""
    from dataclasses import replace

    from sambar_artifacts.experiments import quickstart as qs

    from sambar_artifacts.policies import get_family

    get_family(family)  # an unknown family is refused before any demo is generated
    cfg = qs.QuickstartConfig(family=family)
    if pretrain_tasks:
        cfg = replace(cfg, pretrain_tasks=qs.task_list(pretrain_tasks))
    if new_task:
        cfg = replace(cfg, new_task=new_task)
    if episodes:
        cfg = replace(cfg, eval_episodes=episodes)
    if seeds:
        cfg = replace(cfg, eval_seeds=seeds)
    stage, close = _stage_bars(progress)
    try:
        summary = qs.run(out, cfg, stage=stage, overwrite=overwrite)
    finally:
        close()
    t = Table(title=f"after learning {cfg.new_task}: SR % (mean ± 95% CI over {cfg.eval_seeds} seeds × {cfg.eval_episodes} episodes)")
    for col in ("bundle", "Pretrain SR", f"Finetune SR ({cfg.new_task})", "Weighted Avg SR"):
        t.add_column(col)
    for name, r in summary["results"].items():
        t.add_row(name, _pct(r["pretrain_sr"]), _pct(r["finetune_sr"]), _pct(r["weighted_avg_sr"]))
    console.print(t)
    console.print(f"bundles, summary.md and summary.png in {out}", highlight=False)
