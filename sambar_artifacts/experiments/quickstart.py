"""The main job on the embedded default, end to end (what ``sambar quickstart`` runs).

demos for m pretraining tasks and one new task → pretrain bundle with Ω̄₀ → finetune the new
task with ``sft``, ``sambar`` and ``cotrain`` (replay of the pretraining demos: the ceiling a
replay-free method is measured against) → evaluate all four → a side-by-side table.
``examples/quickstart.py`` makes the same library calls one by one.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .. import machine
from ..bundle import Bundle
from ..data import DemoSet, concat_demos
from ..finetune import TrainConfig, finetune, pretrain
from ..training.config import PRETRAIN_DEFAULTS
from ..methods import METHODS
from .retention import evaluate_bundle
from ..sim import cached_demos

# Chosen so that the whole run fits in ~10 minutes on 2 CPU cores; see docs/quickstart.md.
PRETRAIN_TASKS = ("reach-v3", "push-v3", "drawer-open-v3", "button-press-topdown-v3", "window-open-v3")
NEW_TASK = "faucet-open-v3"


@dataclass(frozen=True)
class QuickstartConfig:
    """What the quickstart runs (defaults are the README's main job)."""

    suite: str = "metaworld"
    pretrain_tasks: tuple[str, ...] = PRETRAIN_TASKS
    new_task: str = NEW_TASK
    demo_episodes: int = 30
    demo_seed: int = 0
    pretrain: TrainConfig = TrainConfig(**PRETRAIN_DEFAULTS)
    finetune: TrainConfig = TrainConfig(steps=3000, lr=1e-4, batch_size=64, fisher_batches=50)
    sambar_steps: int = 3000
    rho: float = 0.02  # the sambar method's declared default (methods/sambar.py); tests keep them equal
    # sambar-ramp's cap, selected on sequence A for mlp-mse (docs/protocol.md, amendment 5, sixth note)
    rho_max: float = 1.0
    eval_episodes: int = 10
    eval_seeds: int = 3
    methods: tuple[str, ...] = ("sft", "sambar", "sambar-ramp", "cotrain")
    # The pretrained policy's family (mlp-gaussian, mlp-mse, mlp-flow, ...). mlp-mse with sambar-ramp
    # is the arm that passed round 4's rule in both phases (docs/results.md), so the main job shows it.
    family: str = "mlp-mse"
    policy_config: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


Stage = Callable[[str, int], Callable[[int, int], None]]


def _demos(cfg: QuickstartConfig, task: str, out: Path, stage: Stage) -> DemoSet:
    return cached_demos(cfg.suite, task, out / "demos" / task, cfg.demo_episodes, cfg.demo_seed,
                        make_progress=lambda: stage(f"demos {task}", cfg.demo_episodes))


def run(out: str | Path, cfg: QuickstartConfig = QuickstartConfig(), stage: Stage | None = None, overwrite: bool = False) -> dict[str, Any]:
    """Run the quickstart into ``out`` and return its summary (also written to ``summary.json``).

    Args:
        out: Output folder: demos/, pretrained/, sft/, sambar/ bundles, summary.json/.md, PNGs.
        cfg: What to run.
        stage: ``stage(description, total)`` returns a ``progress(done, total)`` callback, one
            per stage (the CLI passes rich progress bars).
        overwrite: Redo bundles that already exist (demos are reused either way).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stage = stage or (lambda desc, total: (lambda done, total_: None))
    pre_sets = [_demos(cfg, t, out, stage) for t in cfg.pretrain_tasks]
    new_set = _demos(cfg, cfg.new_task, out, stage)

    pre_path = out / "pretrained"
    if overwrite or not pre_path.exists():
        bar = stage("pretrain (multi-task BC)", cfg.pretrain.steps)
        pretrain(concat_demos(pre_sets), out=pre_path, family_name=cfg.family, policy_config=cfg.policy_config, config=cfg.pretrain,
                 overwrite=True, progress=lambda s, n, m: bar(s, n))
    pre = Bundle.load(pre_path)

    bundles: dict[str, Bundle] = {"pretrained": pre}
    for method in cfg.methods:
        path = out / method
        steps = cfg.sambar_steps if method.startswith("sambar") else cfg.finetune.steps
        if overwrite or not path.exists():
            bar = stage(f"finetune {cfg.new_task} ({method})", steps)
            tc = TrainConfig(**{**asdict(cfg.finetune), "steps": steps})
            replay = concat_demos(pre_sets) if METHODS[method].needs_replay else None  # cotrain: the old tasks' demos
            declared = METHODS[method].params()  # only methods that declare ρ (ρ_max) take it
            params = {k: v for k, v in (("rho", cfg.rho), ("rho_max", cfg.rho_max)) if k in declared}
            finetune(pre, new_set, task=cfg.new_task, method=method, method_params=params, config=tc, out=path, overwrite=True,
                     replay=replay, progress=lambda s, n, m: bar(s, n))
        bundles[method] = Bundle.load(path)

    tasks = [*cfg.pretrain_tasks, cfg.new_task]
    rows = {}
    for name, b in bundles.items():
        bar = stage(f"evaluate {name}", len(tasks) * cfg.eval_episodes * cfg.eval_seeds)
        rec = evaluate_bundle(b, suite=cfg.suite, tasks=tasks, episodes=cfg.eval_episodes, seeds=cfg.eval_seeds, progress=bar,
                              finetune_tasks=[cfg.new_task], record=True)  # bundles this run made
        rows[name] = rec
    summary = {
        "config": {**asdict(cfg), "pretrain": asdict(cfg.pretrain), "finetune": asdict(cfg.finetune)},
        "bundles": {k: str(out / k) for k in bundles},
        "machine": machine.record(),  # results move with the CPU's kernels (sambar_artifacts.machine)
        "results": {
            name: {
                "pretrain_sr": rec["metrics"]["pretrain_sr"],
                "finetune_sr": rec["metrics"]["finetune_sr"],
                "weighted_avg_sr": rec["metrics"]["weighted_avg_sr"],
                "per_task": {t: v["sr"] for t, v in rec["per_task"].items()},
            }
            for name, rec in rows.items()
        },
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "summary.md").write_text(summary_table(summary, cfg.new_task))
    _plot(summary, out / "summary.png", cfg.new_task)
    return summary


def _fmt(m: dict[str, Any] | None) -> str:
    if not m:
        return "–"
    ci = f" ± {100 * m['ci']:.1f}" if m.get("ci") is not None else ""
    return f"{100 * m['mean']:.1f}{ci}"


def summary_table(summary: dict[str, Any], new_task: str) -> str:
    """Markdown table of Pretrain / Finetune / Weighted Avg SR (percent, mean ± 95% CI over seeds)."""
    lines = [
        f"| bundle | Pretrain SR | Finetune SR ({new_task}) | Weighted Avg SR |",
        "| --- | --- | --- | --- |",
    ]
    for name, r in summary["results"].items():
        lines.append(f"| {name} | {_fmt(r['pretrain_sr'])} | {_fmt(r['finetune_sr'])} | {_fmt(r['weighted_avg_sr'])} |")
    return "\n".join(lines) + "\n"


def _plot(summary: dict[str, Any], path: Path, new_task: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = list(summary["results"])
    metrics = [("pretrain_sr", "Pretrain SR"), ("finetune_sr", f"Finetune SR ({new_task})"), ("weighted_avg_sr", "Weighted Avg SR")]
    fig = Figure(figsize=(8, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    width = 0.8 / len(names)
    for i, name in enumerate(names):
        vals, errs = [], []
        for key, _ in metrics:
            m = summary["results"][name][key]
            vals.append(100 * m["mean"])
            errs.append(100 * (m.get("ci") or 0.0))
        # Error bars clipped to the feasible 0..100 % (a t interval over few seeds can exceed it).
        yerr = [[min(e, v) for v, e in zip(vals, errs)], [min(e, 100 - v) for v, e in zip(vals, errs)]]
        ax.bar([j + i * width for j in range(len(metrics))], vals, width, yerr=yerr, capsize=3, label=name)
    ax.set_xticks([j + width * (len(names) - 1) / 2 for j in range(len(metrics))], [label for _, label in metrics])
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend()
    ax.set_title("Quickstart: forgetting after one new task")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def task_list(text: str | Sequence[str]) -> tuple[str, ...]:
    """Comma-separated task names to a tuple."""
    if isinstance(text, str):
        return tuple(t.strip() for t in text.split(",") if t.strip())
    return tuple(text)
