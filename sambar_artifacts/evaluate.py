"""Evaluation math: success rates, Student-t confidence intervals, suite metrics, retention gate.

Pure functions over rollout outcomes; nothing here runs a simulator. Rollout outcomes come as
``results[task][seed] -> list[bool]`` (what ``sambar_artifacts.sim.metaworld.evaluate``
returns); per-seed rates (floats) are accepted wherever outcomes are.

Conventions:
    * Success rates (SR) are fractions in [0, 1]; drops are in percentage points.
    * Every metric is computed per seed first and the confidence interval is taken over the
      per-seed values: ``mean ± t_{(1+c)/2, n-1} * s / sqrt(n)`` with ``s`` the sample
      standard deviation (ddof=1) and ``n`` the number of seeds. With one seed there is no
      interval (``ci`` is ``None``).
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import __version__
from .errors import SambarError

Results = Mapping[str, Mapping[Any, Any]]

# ---------------------------------------------------------------------------------------------
# Student t quantile (scipy is not a dependency)


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz; Numerical Recipes 6.4)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 1000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta function ``I_x(a, b)``."""
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"x must be in [0, 1], got {x}")
    if x in (0.0, 1.0):
        return x
    ln_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    front = math.exp(ln_front)
    # The continued fraction converges fast for x < (a+1)/(a+b+2); use the symmetry otherwise.
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """CDF of Student's t distribution with ``df`` degrees of freedom."""
    if df <= 0:
        raise ValueError(f"df must be positive, got {df}")
    tail = 0.5 * betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: float) -> float:
    """Quantile ``t_{p, df}`` of Student's t, by bisection on :func:`t_cdf` (|error| < 1e-10).

    Examples: ``t_quantile(0.975, 4) = 2.7764``, ``t_quantile(0.975, 1) = 12.706``.
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, hi * 2.0
        if hi > 1e12:
            return math.inf
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


# ---------------------------------------------------------------------------------------------
# means and intervals


@dataclass(frozen=True)
class MeanCI:
    """A mean over seeds with its confidence interval half-width.

    Attributes:
        mean: Mean of the per-seed values.
        ci: Half-width of the ``confidence`` interval (Student t, df = n - 1); ``None`` for n < 2.
        std: Sample standard deviation (ddof=1); ``None`` for n < 2.
        n: Number of per-seed values.
        confidence: Coverage of the interval, e.g. 0.95.
    """

    mean: float
    ci: float | None
    std: float | None
    n: int
    confidence: float = 0.95

    def as_dict(self) -> dict:
        """JSON-able form (``ci``/``std`` may be null)."""
        return {"mean": self.mean, "ci": self.ci, "std": self.std, "n": self.n}

    def __str__(self) -> str:
        pct = f"{100 * self.mean:.1f}"
        return pct + (f" ± {100 * self.ci:.1f}" if self.ci is not None else "") + " %"


def mean_ci(values: Sequence[float], confidence: float = 0.95) -> MeanCI:
    """Mean and Student-t confidence half-width of ``values`` (one value per seed).

    Raises:
        SambarError: No values, or a confidence outside (0, 1).
    """
    vals = [float(v) for v in values]
    if not vals:
        raise SambarError("cannot average zero values (no seeds)")
    if not 0.0 < confidence < 1.0:
        raise SambarError(f"confidence must be in (0, 1), got {confidence}")
    n = len(vals)
    m = math.fsum(vals) / n
    if n < 2:
        return MeanCI(mean=m, ci=None, std=None, n=n, confidence=confidence)
    s = math.sqrt(math.fsum((v - m) ** 2 for v in vals) / (n - 1))
    half = t_quantile(0.5 + confidence / 2.0, n - 1) * s / math.sqrt(n)
    return MeanCI(mean=m, ci=half, std=s, n=n, confidence=confidence)


def success_rate(outcomes: Sequence[bool] | float) -> float:
    """Fraction of successful episodes (a float is taken as an already computed rate)."""
    if isinstance(outcomes, (int, float)) and not isinstance(outcomes, bool):
        rate = float(outcomes)
    else:
        outs = list(outcomes)
        if not outs:
            raise SambarError("cannot compute a success rate over zero episodes")
        rate = sum(bool(o) for o in outs) / len(outs)
    if not 0.0 <= rate <= 1.0:
        raise SambarError(f"success rate {rate} is outside [0, 1]")
    return rate


def _seed_key(seed: Any) -> Any:
    # Seeds come back from JSON as strings; keep them comparable with the int seeds of a run.
    if isinstance(seed, str) and seed.lstrip("-").isdigit():
        return int(seed)
    return seed


def per_seed_rates(results: Results) -> dict[str, dict[Any, float]]:
    """``results[task][seed]`` (episode outcomes or rates) -> ``rates[task][seed]``."""
    if not results:
        raise SambarError("no evaluation results (no tasks)")
    out: dict[str, dict[Any, float]] = {}
    for task, by_seed in results.items():
        if not isinstance(by_seed, Mapping) or not by_seed:
            raise SambarError(f"task {task}: expected a non-empty mapping seed -> outcomes")
        out[task] = {_seed_key(s): success_rate(v) for s, v in by_seed.items()}
    return out


def task_summary(results: Results, confidence: float = 0.95) -> dict[str, MeanCI]:
    """Per task: its success rate as mean ± CI over seeds."""
    return {t: mean_ci(list(r.values()), confidence) for t, r in per_seed_rates(results).items()}


def _common_seeds(rates: Mapping[str, Mapping[Any, float]], tasks: Sequence[str], what: str) -> list:
    seeds = list(rates[tasks[0]])
    for t in tasks[1:]:
        if set(rates[t]) != set(seeds):
            raise SambarError(
                f"{what}: task {t} was evaluated on seeds {sorted(rates[t], key=str)} but "
                f"{tasks[0]} on {sorted(seeds, key=str)}; metrics need the same seeds for every task"
            )
    return seeds


def suite_metrics(
    results: Results,
    pretrain_tasks: Sequence[str],
    finetune_tasks: Sequence[str] = (),
    confidence: float = 0.95,
) -> dict[str, MeanCI | None]:
    """Pretrain SR, Finetune SR and Weighted Avg SR, each as mean ± CI over seeds.

    Per seed ``s``: ``SR_pre(s)`` is the mean over ``pretrain_tasks`` of the task's rate at
    ``s``, ``SR_ft(s)`` likewise over ``finetune_tasks``, and
    ``WA(s) = (N_pre SR_pre(s) + N_ft SR_ft(s)) / (N_pre + N_ft)``; each metric's CI is taken
    over its per-seed values.

    Returns:
        ``{"pretrain_sr", "finetune_sr", "weighted_avg_sr"}``; a metric over an empty task
        list is ``None``.

    Raises:
        SambarError: A task without results, a task in both lists, no tasks at all, or tasks
            evaluated on different seeds.
    """
    rates = per_seed_rates(results)
    pre, ft = list(dict.fromkeys(pretrain_tasks)), list(dict.fromkeys(finetune_tasks))
    both = sorted(set(pre) & set(ft))
    if both:
        raise SambarError(f"task(s) {', '.join(both)} listed as both pretraining and finetuning tasks")
    if not pre and not ft:
        raise SambarError("suite_metrics needs at least one pretraining or finetuning task")
    missing = [t for t in pre + ft if t not in rates]
    if missing:
        raise SambarError(f"no evaluation results for task(s) {', '.join(missing)}")
    seeds = _common_seeds(rates, pre + ft, "suite_metrics")

    def per_seed(tasks: list[str]) -> list[float]:
        return [math.fsum(rates[t][s] for t in tasks) / len(tasks) for s in seeds]

    out: dict[str, MeanCI | None] = {"pretrain_sr": None, "finetune_sr": None}
    pre_v = per_seed(pre) if pre else None
    ft_v = per_seed(ft) if ft else None
    if pre_v is not None:
        out["pretrain_sr"] = mean_ci(pre_v, confidence)
    if ft_v is not None:
        out["finetune_sr"] = mean_ci(ft_v, confidence)
    n_pre, n_ft = len(pre), len(ft)
    wa = [
        ((n_pre * (pre_v[i] if pre_v else 0.0)) + (n_ft * (ft_v[i] if ft_v else 0.0))) / (n_pre + n_ft)
        for i in range(len(seeds))
    ]
    out["weighted_avg_sr"] = mean_ci(wa, confidence)
    return out


# ---------------------------------------------------------------------------------------------
# retention gate


@dataclass(frozen=True)
class Violation:
    """One failed gate check.

    Attributes:
        check: ``"max_drop"``, ``"missing_task"``, ``"min_pretrain_sr"`` or ``"min_finetune_sr"``.
        task: The task concerned (``None`` for the suite-level SR checks).
        value: Observed value (drop in points, or SR as a fraction).
        limit: The threshold it broke.
        message: One line for the CLI.
    """

    check: str
    task: str | None
    value: float
    limit: float
    message: str

    def __str__(self) -> str:
        return self.message


def task_rates(evaluation: Any) -> dict[str, float]:
    """Per-task SR (mean over seeds) from a result record, ``results[task][seed]`` or ``{task: rate}``."""
    if isinstance(evaluation, Mapping) and "per_task" in evaluation and isinstance(evaluation["per_task"], Mapping):
        per = evaluation["per_task"]
        return {t: float(v["sr"] if isinstance(v, Mapping) else v) for t, v in per.items()}
    if not isinstance(evaluation, Mapping) or not evaluation:
        raise SambarError("expected evaluation results: a result record, results[task][seed] or {task: rate}")
    out = {}
    for t, v in evaluation.items():
        if isinstance(v, Mapping):
            out[t] = math.fsum(per_seed_rates({t: v})[t].values()) / len(v)
        else:
            out[t] = success_rate(v)
    return out


def task_drops(new: Any, parent: Any) -> dict[str, float]:
    """Per task evaluated in both: ``100 * (SR_parent - SR_new)`` (positive = forgot)."""
    n, p = task_rates(new), task_rates(parent)
    return {t: 100.0 * (p[t] - n[t]) for t in p if t in n}


def _fraction(name: str, v: float | None) -> float | None:
    if v is None:
        return None
    if not 0.0 <= v <= 1.0:
        raise SambarError(f"{name} is a success-rate fraction in [0, 1], got {v} (e.g. 0.8 for 80 %)")
    return float(v)


def retention_gate(
    new: Any,
    parent: Any | None = None,
    *,
    max_drop: float | None = None,
    min_pretrain_sr: float | None = None,
    min_finetune_sr: float | None = None,
    pretrain_tasks: Sequence[str] | None = None,
    finetune_tasks: Sequence[str] | None = None,
) -> list[Violation]:
    """Check a finetuned policy's evaluation against its parent's.

    Args:
        new: The new policy's evaluation (record, ``results[task][seed]`` or ``{task: rate}``).
        parent: The parent's evaluation, same forms; needed for ``max_drop`` and the defaults.
        max_drop: Largest allowed per-task drop, in percentage points, on every task the parent
            was evaluated on (a parent task missing from ``new`` is a violation).
        min_pretrain_sr: Smallest allowed mean SR (fraction) over ``pretrain_tasks``.
        min_finetune_sr: Smallest allowed mean SR (fraction) over ``finetune_tasks``.
        pretrain_tasks: Defaults to the parent's tasks.
        finetune_tasks: Defaults to the new tasks absent from the parent.

    Returns:
        The violations, in a stable order (per-task drops first, by task); empty if all pass.
    """
    if max_drop is not None and (not math.isfinite(max_drop) or max_drop < 0):
        raise SambarError(f"max_drop is in percentage points and must be >= 0, got {max_drop}")
    min_pre = _fraction("min_pretrain_sr", min_pretrain_sr)
    min_ft = _fraction("min_finetune_sr", min_finetune_sr)
    n = task_rates(new)
    p = task_rates(parent) if parent is not None else None
    if max_drop is not None and p is None:
        raise SambarError("max_drop needs the parent's evaluation")
    if pretrain_tasks is None:
        pretrain_tasks = list(p) if p is not None else []
    if finetune_tasks is None:
        finetune_tasks = [t for t in n if p is None or t not in p]
    out: list[Violation] = []
    if max_drop is not None and p is not None:
        for t in p:
            if t not in n:
                out.append(Violation("missing_task", t, math.nan, max_drop,
                                     f"{t}: evaluated for the parent but not for the new policy"))
                continue
            drop = 100.0 * (p[t] - n[t])
            if drop > max_drop + 1e-9:
                out.append(Violation(
                    "max_drop", t, drop, max_drop,
                    f"{t}: success rate dropped {drop:.1f} points ({100 * p[t]:.1f} % -> "
                    f"{100 * n[t]:.1f} %), more than the allowed {max_drop:g}",
                ))
    for check, limit, tasks, label in (
        ("min_pretrain_sr", min_pre, pretrain_tasks, "pretrain"),
        ("min_finetune_sr", min_ft, finetune_tasks, "finetune"),
    ):
        if limit is None:
            continue
        tasks = list(tasks)
        missing = [t for t in tasks if t not in n]
        if not tasks or missing:
            what = f"missing {', '.join(missing)}" if missing else "no tasks"
            out.append(Violation(check, None, math.nan, limit,
                                 f"{label} SR cannot be checked ({what} in the new evaluation)"))
            continue
        sr = math.fsum(n[t] for t in tasks) / len(tasks)
        if sr < limit - 1e-12:
            worst = sorted(tasks, key=lambda t: n[t])[:3]
            out.append(Violation(
                check, None, sr, limit,
                f"{label} SR {100 * sr:.1f} % is below the minimum {100 * limit:.1f} % over "
                f"{len(tasks)} task(s) (lowest: " + ", ".join(f"{t} {100 * n[t]:.0f} %" for t in worst) + ")",
            ))
    return out


# ---------------------------------------------------------------------------------------------
# result record (goes into a bundle manifest's "evaluations" list)


def result_record(
    results: Results,
    *,
    suite: str,
    pretrain_tasks: Sequence[str] | None = None,
    finetune_tasks: Sequence[str] = (),
    episodes: int | None = None,
    confidence: float = 0.95,
    date: str | None = None,
    tool_version: str | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict:
    """A JSON-able record of one evaluation.

    Args:
        results: ``results[task][seed] -> list[bool]`` (a ``Rollouts`` adds its step counts).
        suite: Simulator suite, e.g. ``"metaworld"``.
        pretrain_tasks: Tasks counted as pretraining tasks; default: every task not in
            ``finetune_tasks``.
        finetune_tasks: Tasks counted as finetuned tasks.
        episodes: Episodes per (task, seed); inferred from ``results`` when they are outcomes.
        confidence: Interval coverage.
        date: ISO-8601 UTC timestamp; default now.
        tool_version: Default ``sambar_artifacts.__version__``.
        extra: Merged in under ``"extra"`` (e.g. the policy's sha256).

    Returns:
        ``{"suite", "tasks", "pretrain_tasks", "finetune_tasks", "episodes", "seeds",
        "per_task": {task: {"sr", "ci", "std", "per_seed": {seed: rate}, "successes",
        "episodes"}}, "metrics": {name: {"mean", "ci", "std", "n"} | None}, "confidence",
        "ci_method", "date", "tool": {"name", "version"}[, "rollout"][, "extra"]}``.
    """
    rates = per_seed_rates(results)
    tasks = list(rates)
    ft = list(dict.fromkeys(finetune_tasks))
    pre = list(dict.fromkeys(pretrain_tasks)) if pretrain_tasks is not None else [t for t in tasks if t not in ft]
    metrics = suite_metrics(results, pre, ft, confidence)
    seeds = _common_seeds(rates, tasks, "result_record")
    ep_counts = {
        len(v) for by_seed in results.values() for v in by_seed.values() if not isinstance(v, (int, float))
    }
    if episodes is None and len(ep_counts) == 1:
        episodes = ep_counts.pop()
    summary = task_summary(results, confidence)
    per_task = {}
    for t in tasks:
        succ = [v for v in results[t].values() if not isinstance(v, (int, float))]
        entry: dict[str, Any] = {
            "sr": summary[t].mean,
            "ci": summary[t].ci,
            "std": summary[t].std,
            "per_seed": {str(s): r for s, r in rates[t].items()},
        }
        if succ:
            entry["successes"] = int(sum(sum(bool(x) for x in v) for v in succ))
            entry["episodes"] = int(sum(len(v) for v in succ))
        per_task[t] = entry
    record: dict[str, Any] = {
        "suite": suite,
        "tasks": tasks,
        "pretrain_tasks": pre,
        "finetune_tasks": ft,
        "episodes": episodes,
        "seeds": seeds,
        "per_task": per_task,
        "metrics": {k: (v.as_dict() if v is not None else None) for k, v in metrics.items()},
        "confidence": confidence,
        "ci_method": "student-t over per-seed values, df = seeds - 1; rates are fractions",
        "date": date or _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z"),
        "tool": {"name": "sambar-artifacts", "version": tool_version or __version__},
    }
    summary_fn = getattr(results, "summary", None)
    if callable(summary_fn):
        record["rollout"] = summary_fn()
    if extra:
        record["extra"] = dict(extra)
    return record


# ---------------------------------------------------------------------------------------------
# chart


def _per_task(evaluation: Any, confidence: float) -> tuple[list[str], list[float], list[float], list[str]]:
    if isinstance(evaluation, Mapping) and "per_task" in evaluation:
        per = evaluation["per_task"]
        tasks = list(per)
        means = [100 * float(per[t]["sr"]) for t in tasks]
        cis = [100 * float(per[t]["ci"]) if per[t].get("ci") is not None else 0.0 for t in tasks]
        return tasks, means, cis, list(evaluation.get("finetune_tasks", []))
    summary = task_summary(evaluation, confidence)
    tasks = list(summary)
    return tasks, [100 * summary[t].mean for t in tasks], [100 * summary[t].ci if summary[t].ci is not None else 0.0 for t in tasks], []


def _clipped(means: Sequence[float], cis: Sequence[float]) -> list[list[float]]:
    # Error bars are clipped to the feasible 0..100 % range (a t interval over few seeds can exceed it).
    return [[min(c, m) for m, c in zip(means, cis)], [min(c, 100 - m) for m, c in zip(means, cis)]]


def task_success_figure(
    evaluation: Any,
    title: str | None = None,
    finetune_tasks: Sequence[str] | None = None,
    confidence: float = 0.95,
    parent: Any = None,
    parent_label: str = "parent",
) -> Any:
    """The matplotlib figure of :func:`plot_task_success` (for tests and notebooks)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    tasks, means, cis, recorded_ft = _per_task(evaluation, confidence)
    if finetune_tasks is None:
        finetune_tasks = recorded_ft
    ft = set(finetune_tasks or [])
    colors = ["#d95f02" if t in ft else "#1b9e77" for t in tasks]
    width = 0.8 if parent is None else 0.4
    fig = Figure(figsize=(max(4.0, (0.55 if parent is None else 0.8) * len(tasks) + 2.5), 4.0), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    xs = list(range(len(tasks)))
    handles = []
    if parent is not None:
        # The parent beside the child, task by task (a task the parent lacks has no grey bar).
        p_tasks, p_means, p_cis, _ = _per_task(parent, confidence)
        pm = dict(zip(p_tasks, p_means))
        pc = dict(zip(p_tasks, p_cis))
        have = [i for i, t in enumerate(tasks) if t in pm]
        pmeans = [pm[tasks[i]] for i in have]
        ax.bar([xs[i] - width / 2 for i in have], pmeans, width, yerr=_clipped(pmeans, [pc[tasks[i]] for i in have]),
               capsize=2, color="#bbbbbb", edgecolor="black", linewidth=0.5)
        handles.append(Patch(color="#bbbbbb", label=parent_label))
    ax.bar([x + (width / 2 if parent is not None else 0) for x in xs], means, width, yerr=_clipped(means, cis), capsize=3,
           color=colors, edgecolor="black", linewidth=0.5)
    ax.set_xticks(xs)
    ax.set_xticklabels(tasks, rotation=45, ha="right", fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success rate (%)")
    ax.grid(axis="y", alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    if ft or parent is not None:
        handles += [Patch(color="#1b9e77", label="pretrain"), Patch(color="#d95f02", label="finetune")]
        # Outside the axes, right of them: a legend inside would cover a bar at 100 %.
        ax.legend(handles=handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return fig


def plot_task_success(
    evaluation: Any,
    path: str | Path,
    title: str | None = None,
    finetune_tasks: Sequence[str] | None = None,
    confidence: float = 0.95,
    parent: Any = None,
    parent_label: str = "parent",
) -> Path:
    """Write a PNG bar chart of per-task SR (percent) with CI error bars (clipped to 0–100 %).

    Args:
        evaluation: A :func:`result_record` or ``results[task][seed]``.
        path: PNG file to write (replaced atomically).
        title: Chart title.
        finetune_tasks: Drawn in a second colour (default: the record's ``finetune_tasks``).
        confidence: Used when ``evaluation`` is raw results.
        parent: The parent's evaluation (same forms), drawn in grey beside each task's bar.
        parent_label: Its legend entry.

    Returns:
        The PNG path.
    """
    fig = task_success_figure(evaluation, title, finetune_tasks, confidence, parent, parent_label)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
