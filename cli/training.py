"""`sambar fisher`, `sambar finetune`: learn one new task into a bundle."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from sambar_artifacts.errors import SambarError
from sambar_artifacts.methods import METHODS

from ._common import MetricsLogger, StepProgress, check_log_to, config_callback, console, examples, fail, handle_errors, note, save_resolved_config
from ._params import finetuning_sources, method_options

app = typer.Typer()

_METHOD_HELP = "Method (`sambar methods`)."
_FINETUNE_EXAMPLES = examples(
    "sambar finetune pre --data demos/faucet --task faucet-open-v3 -o faucet",
    "sambar finetune pre --config faucet.yaml --lr 3e-4   # flags override",
    "sambar finetune pre --data D --task T -o OUT --checkpoint-every 500",
) + "\n\n  Method parameters: `sambar methods`. Every flag can be set in --config."
_STRATEGY_HELP = "none; torchrun: ddp, fsdp."


@app.command("fisher", epilog=examples("sambar fisher model --data demos/reach-v3 -o omega.safetensors"))
@handle_errors
def fisher(
    bundle: Annotated[Path, typer.Argument(help="Bundle whose policy the importance is for.")],
    data: Annotated[Path, typer.Option("--data", help="Demonstrations (LeRobotDataset v3 directory).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Where to write Ω (a float32 safetensors file).")],
    batches: Annotated[int, typer.Option("--batches", help="N_B, the number of minibatches.")] = 50,
    batch_size: Annotated[int, typer.Option(help="Minibatch size.")] = 64,
    granularity: Annotated[str, typer.Option(help="batch (Algorithm 1) or sample (eq. 10).")] = "batch",
    estimator: Annotated[str, typer.Option(help="Importance estimator: empirical (Algorithm 1: demonstrated actions) or expected (actions sampled from the policy).")] = "empirical",
    seed: Annotated[int, typer.Option(help="Seed of the minibatch draw.")] = 0,
    device: Annotated[str, typer.Option(help="cpu, cuda, cuda:N or mps.")] = "cpu",
    precision: Annotated[str, typer.Option(help="fp32, or bf16 autocast.")] = "fp32",
    num_workers: Annotated[int, typer.Option(help="Threads gathering each minibatch.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing output file.")] = False,
    strategy: Annotated[str, typer.Option(help=_STRATEGY_HELP)] = "none",
    trust_remote_code: Annotated[bool, typer.Option(help="Allow a 'module:factory' policy family.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Compute the importance Ω (diagonal empirical Fisher) of a demo set for a bundle's policy."""
    from sambar_artifacts.finetune import TrainConfig, fisher as estimate_fisher
    from sambar_artifacts.importance_file import save_importance

    if out.exists() and not overwrite:
        raise SambarError(f"{out}: already exists (pass --overwrite to replace it)")
    cfg = TrainConfig(batch_size=batch_size, fisher_batches=batches, granularity=granularity, estimator=estimator, seed=seed, device=device, precision=precision, num_workers=num_workers)
    main = int(os.environ.get("RANK", "0")) == 0 or strategy == "none"
    with StepProgress(f"importance of {data.name}", batches, enabled=progress and main) as bar:
        omega, prov = estimate_fisher(bundle, data, cfg, strategy=strategy, trust_remote_code=trust_remote_code,
                                      progress=lambda done: bar.advance_to(done, batches))
    if not omega:  # a rank other than 0 of a distributed run: rank 0 writes
        return
    save_importance(out, omega, prov)
    total = sum(float(v.sum()) for v in omega.values())
    count = sum(v.numel() for v in omega.values())
    console.print(f"[green]wrote[/] {out}: Ω over {len(omega)} tensors, mean {total / max(count, 1):.3g} ({prov['estimator']}, {prov['granularity']}, {batches}×{prov['batch_size']})", highlight=False, soft_wrap=True)


def _resume_command() -> str:
    """The command line that continues this run: the same arguments, with --resume."""
    import shlex
    import sys

    args = [a for a in sys.argv[1:] if a not in ("--restart", "--resume", "--no-resume", "--dry-run")]
    return shlex.join(["sambar", *args, "--resume"])


@app.command("finetune", epilog=_FINETUNE_EXAMPLES)
@handle_errors
@method_options(finetuning_sources)
def finetune(
    ctx: typer.Context,
    bundle: Annotated[Path, typer.Argument(help="The bundle to continue from (θ*, Ω̄, task count).")],
    data: Annotated[Path, typer.Option("--data", help="The new task's demos (LeRobot v3).")],
    task: Annotated[str, typer.Option("--task", help="The new task: the demo set's task.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The new bundle's directory.")],
    config: Annotated[Optional[Path], typer.Option("--config", "-c", is_eager=True, callback=config_callback(), help="YAML options file; flags override it.")] = None,
    instruction: Annotated[Optional[str], typer.Option(help="Language instruction [the demo set's].")] = None,
    method: Annotated[str, typer.Option("--method", "-m", help=_METHOD_HELP)] = "sambar",
    steps: Annotated[int, typer.Option(help="Optimizer steps K.")] = 3000,
    batch_size: Annotated[int, typer.Option(help="Minibatch size.")] = 64,
    lr: Annotated[float, typer.Option(help="AdamW learning rate.")] = 1e-4,
    weight_decay: Annotated[float, typer.Option(help="AdamW weight decay.")] = 0.0,
    fisher_batches: Annotated[int, typer.Option(help="N_B for the task importance Ωᵢ.")] = 50,
    granularity: Annotated[str, typer.Option(help="Ω: batch or sample.")] = "batch",
    estimator: Annotated[str, typer.Option(help="Ω: empirical or expected.")] = "empirical",
    replay: Annotated[Optional[Path], typer.Option(help="cotrain: earlier tasks' demonstrations.")] = None,
    seed: Annotated[int, typer.Option(help="Seed (sampling, initialization).")] = 0,
    device: Annotated[str, typer.Option(help="cpu, cuda, cuda:N or mps.")] = "cpu",
    precision: Annotated[str, typer.Option(help="fp32, or bf16 autocast.")] = "fp32",
    num_workers: Annotated[int, typer.Option(help="Threads gathering each minibatch.")] = 0,
    grad_accum: Annotated[int, typer.Option(help="Minibatches per optimizer step.")] = 1,
    grad_clip: Annotated[Optional[float], typer.Option(help="Clip the gradient norm.")] = None,
    checkpoint_every: Annotated[int, typer.Option(help="Checkpoint OUT.ckpt every N steps.")] = 0,
    resume: Annotated[bool, typer.Option("--resume", help="Continue an interrupted run from OUT.ckpt.")] = False,
    restart: Annotated[bool, typer.Option("--restart", help="Discard OUT.ckpt and start again.")] = False,
    allow_repeat: Annotated[bool, typer.Option("--allow-repeat", help="Learn a task already in the ledger again.")] = False,
    allow_task_mismatch: Annotated[bool, typer.Option("--allow-task-mismatch", help="Accept a --task that is not the demo set's task.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output bundle.")] = False,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Check everything, print the plan, train nothing.")] = False,
    log_to: Annotated[Optional[str], typer.Option("--log-to", metavar="tensorboard|wandb", help="Also log metrics to TensorBoard (OUT.tb) or W&B.")] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    strategy: Annotated[str, typer.Option(help=_STRATEGY_HELP)] = "none",
    trust_remote_code: Annotated[bool, typer.Option(help="Allow a 'module:factory' policy family.")] = False,
    method_params: dict | None = None,
) -> None:
    """Learn one new task into a bundle: new θ*, Ω̄ by eq. (11), task appended."""
    from sambar_artifacts.finetune import TrainConfig, checkpoint_path, checkpoint_step, finetune as run_finetune, plan_finetune
    from sambar_artifacts.methods import get_method_class
    from sambar_artifacts.params import split_known

    # Every argument is checked before anything is drawn or trained.
    check_log_to(log_to)
    # Keep only what this method declares: --rho means nothing to sft, and saying so beats ignoring it.
    params = split_known(method, get_method_class(method).params(), method_params or {})
    cfg = TrainConfig(
        steps=steps, batch_size=batch_size, lr=lr, weight_decay=weight_decay, seed=seed, grad_clip=grad_clip,
        fisher_batches=fisher_batches, granularity=granularity, estimator=estimator, checkpoint_every=checkpoint_every,
        device=device, precision=precision, grad_accum=grad_accum, num_workers=num_workers,
    )
    kwargs = dict(task=task, out=out, instruction=instruction, method=method, method_params=params, config=cfg, replay=replay,
                  allow_repeat=allow_repeat, overwrite=overwrite, resume=resume, restart=restart, allow_task_mismatch=allow_task_mismatch,
                  trust_remote_code=trust_remote_code)
    main = int(os.environ.get("RANK", "0")) == 0 or strategy == "none"
    if strategy == "none" or dry_run:  # a torchrun job runs the same checks on every rank itself
        plan = plan_finetune(bundle, data, **kwargs)
        if dry_run:
            import yaml

            if main:
                console.print("[bold]dry run[/]: every check passed; nothing trained or written", highlight=False)
                typer.echo(yaml.safe_dump(plan if strategy == "none" else {**plan, "strategy": strategy}, sort_keys=False, allow_unicode=True).rstrip())
            return
    logger = MetricsLogger(log_to, out, {**ctx.params, "method_params": params}, every=cfg.log_every)
    ckpt = checkpoint_path(out)

    def report(step: int, total: int, metrics: dict) -> None:
        bar(step, total, metrics)
        logger(step, total, metrics)

    try:
        with StepProgress(f"finetune {task} ({method})", steps, enabled=progress and main) as bar:
            child = run_finetune(bundle, data, **kwargs, progress=report, strategy=strategy)
    except KeyboardInterrupt:
        at = checkpoint_step(ckpt)
        if at is None:
            hint = "no checkpoint was saved (pass --checkpoint-every N to make a run resumable)"
        else:
            hint = f"checkpoint {ckpt} is at step {at} of {steps}; resume with:\n  {_resume_command()}"
        raise fail(f"interrupted; {hint}", 130) from None
    finally:
        logger.close()
    if child is None:  # a rank other than 0 of a distributed run: rank 0 wrote the bundle
        return
    saved = save_resolved_config(out.parent / f"{out.name}.config.yaml", {**ctx.params, "method_params": params})
    tc = child.task_count
    console.print(f"[green]wrote[/] {out}: {tc.pretrain} + {tc.finetune} tasks ({child.content_id})", highlight=False, soft_wrap=True)
    note(f"options in {saved} (rerun with --config {saved})")


@app.command("methods", epilog=examples("sambar methods", "sambar methods --json"))
@handle_errors
def methods(
    as_json: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")] = False,
    markdown: Annotated[bool, typer.Option("--markdown", help="Print the Markdown table of docs/methods.md.")] = False,
) -> None:
    """List the finetuning methods, what each does, and its parameters with defaults and ranges."""
    from sambar_artifacts.methods import methods_markdown
    from sambar_artifacts.params import params_table

    if markdown:
        typer.echo(methods_markdown())
        return

    rows = []
    for name in METHODS.names():
        cls = METHODS.get(name)
        rows.append({"name": name, "description": cls.description, "needs_importance": cls.needs_importance,
                     "needs_replay": cls.needs_replay, "params": [dict(zip(("name", "default", "range", "help"), r)) for r in params_table(cls.params())]})
    if as_json:
        typer.echo(json.dumps(rows, indent=2, ensure_ascii=False))
        return
    for r in rows:
        needs = [w for w, flag in (("needs Ω̄", r["needs_importance"]), ("needs --replay", r["needs_replay"])) if flag]
        console.print(f"[bold]{r['name']}[/]  {r['description']}" + (f"  [dim]({', '.join(needs)})[/]" if needs else ""), highlight=False)
        for p in r["params"]:
            rng = f", {p['range']}" if p["range"] else ""
            console.print(f"    --{p['name'].replace('_', '-')} {p['default']}{rng}: {p['help']}", highlight=False)
