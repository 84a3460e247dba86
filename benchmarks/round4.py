"""Round 4 of the retention protocol (docs/protocol.md, amendment 5): loss family × schedule.

    narrow   phase 1: the quickstart's single-task regime (5 pretraining tasks, faucet-open-v3) for
             every family × schedule × method × run; rows to docs/results/round4/narrow.jsonl
    table    the phase-1 tables, paired differences, the registered verdicts and the plot
    screen   phase 2 (i): pretrain the family on MT10, walk round 3's draw order (without A, B, C) until
             6 tasks qualify (sft learns it, the pretrained policy does not solve it): sequences D, E
    seq      phase 2: train and evaluate methods through report sequences (round 3's report step)
    seq-table  phase 2's tables, paired differences and the registered verdict per sequence
    mechanism  per arm, run 0: ‖θ − z‖ and ‖u‖ over the SAMBAR stage, the new task's Fisher mass
             over the mean pretraining task's, and the drift |θ* − θ*₀| by decile of
             w = Ω̄₀/(Ω̄₀ + Ω₁ + ε) for sambar and sft (docs/results/round4/mechanism.{json,png})

Every run is deterministic under its seeds. Stages and evaluations are cached under ROOT
(default ``out/round4``), so an interrupted run resumes; a row already in the committed JSONL is
not recomputed. The portable CPU setting (sambar_artifacts.machine) is put into the
environment before torch is imported, and the machine record goes into every row.

Usage: python benchmarks/round4.py narrow [--families mlp-gaussian,mlp-mse,mlp-flow] [--schedules s3,paper]
                                          [--runs 0,1,2] [--methods pretrained,sft,sambar,cotrain]
       python benchmarks/round4.py table
       python benchmarks/round4.py screen [--family mlp-flow] [--shard 0/2]
       python benchmarks/round4.py seq [--family mlp-flow] --sequences D [--runs 0,1,2]
       python benchmarks/round4.py seq-table [--family mlp-flow]
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from sambar_artifacts.machine import PORTABLE_CPU_ENV  # noqa: E402  (no torch import yet)

for _k, _v in PORTABLE_CPU_ENV.items():
    os.environ.setdefault(_k, _v)

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

from sambar_artifacts import machine  # noqa: E402
from sambar_artifacts.bundle import Bundle  # noqa: E402
from sambar_artifacts.data import DemoSet, concat_demos  # noqa: E402
from sambar_artifacts.evaluate import mean_ci  # noqa: E402
from sambar_artifacts.experiments.quickstart import NEW_TASK, PRETRAIN_TASKS  # noqa: E402
from sambar_artifacts.finetune import TrainConfig, finetune, pretrain  # noqa: E402
from sambar_artifacts.methods import METHODS  # noqa: E402
from sambar_artifacts.experiments.retention import evaluate_bundle  # noqa: E402
from sambar_artifacts.sim import cached_demos  # noqa: E402

FAMILIES = ("mlp-gaussian", "mlp-mse", "mlp-flow")
DEMOS, DEMO_SEED = 30, 0  # the quickstart's
PRE_CFG = TrainConfig(steps=6000, lr=1e-3, batch_size=128, fisher_batches=50)  # the quickstart's
# Schedules (amendment 5): round 3's, and the paper's ratios (10x smaller lr, batch 16, SAMBAR 2K).
# Ω_i is always N_B = 50 minibatches of 64 (the same estimate under both schedules).
SCHEDULES: dict[str, dict[str, Any]] = {
    "s3": {"cfg": TrainConfig(steps=3000, lr=1e-4, batch_size=64, fisher_batches=50, fisher_batch_size=64), "sambar_mult": 1},
    "paper": {"cfg": TrainConfig(steps=10000, lr=1e-5, batch_size=16, fisher_batches=50, fisher_batch_size=64), "sambar_mult": 2},
}
METHOD_PARAMS = {"sft": {}, "sambar": {"rho": 0.02}, "cotrain": {}}
RUNS, EPISODES = (0, 1, 2), 10
TASKS = [*PRETRAIN_TASKS, NEW_TASK]
DOCS = Path(__file__).resolve().parent.parent / "docs" / "results" / "round4"


def method_params(family: str, method: str) -> dict[str, Any]:
    """The phase-1 method parameters; sambar-ramp takes the ρ_max its family selected on A (sixth note)."""
    if method == "sambar-ramp":
        sel = json.loads((DOCS / f"seq-{family}" / "selection.json").read_text())["selected"]
        return dict(rp.SETTINGS[sel][1])
    return METHOD_PARAMS[method]


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


class Narrow:
    def __init__(self, root: Path):
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        DOCS.mkdir(parents=True, exist_ok=True)
        self.rows_path = DOCS / "narrow.jsonl"

    def demos(self, task: str) -> DemoSet:
        return cached_demos("metaworld", task, self.root / "demos" / task, DEMOS, DEMO_SEED)

    def pretrained(self, family: str) -> Bundle:
        path = self.root / family / "pretrained"
        if not path.exists():
            t0 = time.perf_counter()
            pretrain(concat_demos([self.demos(t) for t in PRETRAIN_TASKS]), out=path, family_name=family, config=PRE_CFG)
            log(f"{family}: pretrained in {time.perf_counter() - t0:.0f} s")
        return Bundle.load(path)

    def stage(self, family: str, schedule: str, method: str, run: int) -> tuple[Bundle, float]:
        path = self.root / family / schedule / method / f"run{run}"
        seconds = 0.0
        if not path.exists():
            spec = SCHEDULES[schedule]
            cfg: TrainConfig = spec["cfg"]
            steps = cfg.steps * (spec["sambar_mult"] if method.startswith("sambar") else 1)
            cfg = dataclasses.replace(cfg, steps=steps, seed=run)
            replay = concat_demos([self.demos(t) for t in PRETRAIN_TASKS]) if METHODS[method].needs_replay else None
            t0 = time.perf_counter()
            finetune(self.pretrained(family), self.demos(NEW_TASK), task=NEW_TASK, out=path, method=method,
                     method_params=method_params(family, method), config=cfg, replay=replay)
            seconds = time.perf_counter() - t0
            log(f"{family} {schedule} {method} run {run}: trained {steps} steps in {seconds:.0f} s")
        return Bundle.load(path), seconds

    def done(self) -> set[str]:
        if not self.rows_path.exists():
            return set()
        return {r["key"] for r in map(json.loads, self.rows_path.read_text().splitlines()) if r}

    def row(self, family: str, schedule: str, method: str, run: int) -> None:
        key = f"{family}/{schedule}/{method}/run{run}"
        if key in self.done():
            return
        if method == "pretrained":
            bundle, seconds = self.pretrained(family), 0.0
        else:
            bundle, seconds = self.stage(family, schedule, method, run)
        t0 = time.perf_counter()
        rec = evaluate_bundle(bundle, tasks=TASKS, episodes=EPISODES, seeds=[run], finetune_tasks=[NEW_TASK])
        ev = time.perf_counter() - t0
        m = rec["metrics"]
        row = {
            "key": key, "family": family, "schedule": schedule, "method": method, "run": run,
            "train_seed": run, "eval_seed": run, "episodes": EPISODES,
            "per_task": {t: v["sr"] for t, v in rec["per_task"].items()},
            "pretrain_sr": m["pretrain_sr"]["mean"], "finetune_sr": m["finetune_sr"]["mean"], "weighted_avg_sr": m["weighted_avg_sr"]["mean"],
            "content_id": bundle.content_id, "train_seconds": round(seconds, 1), "eval_seconds": round(ev, 1),
            "machine": machine.record(), "time": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        with self.rows_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        log(f"{key}: pretrain {100 * row['pretrain_sr']:.1f} finetune {100 * row['finetune_sr']:.1f} weighted {100 * row['weighted_avg_sr']:.1f} (eval {ev:.0f} s)")

    def run(self, families: list[str], schedules: list[str], methods: list[str], runs: list[int]) -> None:
        # Run by run, so that every arm has its first runs before any has its last.
        for run in runs:
            for family in families:
                for schedule in schedules:
                    for method in methods:
                        if method == "pretrained" and schedule != schedules[0]:
                            continue  # one pretrained row per family and run (it has no schedule)
                        self.row(family, schedule, method, run)

    # ------------------------------------------------------------------ tables
    def rows(self) -> list[dict[str, Any]]:
        """One row per key (two processes may both have evaluated a stage; runs are deterministic)."""
        rows: dict[str, dict[str, Any]] = {}
        for x in self.rows_path.read_text().splitlines():
            if x.strip():
                r = json.loads(x)
                rows.setdefault(r["key"], r)
        return list(rows.values())

    def table(self) -> None:
        rows = self.rows()
        by = {(r["family"], r["schedule"] if r["method"] != "pretrained" else "-", r["method"], r["run"]): r for r in rows}
        out: dict[str, Any] = {"arms": {}}
        lines = ["# Round 4, phase 1: the quickstart's single-task regime (amendment 5)", "",
                 f"Pretraining: {', '.join(PRETRAIN_TASKS)} ({DEMOS} demos each); new task {NEW_TASK}. "
                 f"Runs: train seed s, evaluation seed s, {EPISODES} episodes per task. Percent, mean ± 95% CI (t over runs).", ""]
        for family in FAMILIES:
            for schedule in SCHEDULES:
                arm: dict[str, Any] = {}
                for method in ("pretrained", "sft", "sambar", "cotrain"):
                    sched = "-" if method == "pretrained" else schedule
                    rs = [by[k] for k in sorted(by) if k[:3] == (family, sched, method)]
                    if rs:
                        arm[method] = {"runs": [r["run"] for r in rs], **{k: mean_ci([r[k] for r in rs]).as_dict() for k in ("pretrain_sr", "finetune_sr", "weighted_avg_sr")},
                                       "per_run": {r["run"]: r["weighted_avg_sr"] for r in rs}}
                if not arm:
                    continue
                out["arms"][f"{family}/{schedule}"] = arm
                lines += [f"## {family}, schedule {schedule}", "", "| method | runs | Pretrain SR | Finetune SR | Weighted Avg SR |", "| --- | ---: | ---: | ---: | ---: |"]
                for method, a in arm.items():
                    lines.append(f"| {method} | {len(a['runs'])} | {_fmt(a['pretrain_sr'])} | {_fmt(a['finetune_sr'])} | {_fmt(a['weighted_avg_sr'])} |")
                diffs = _paired(arm)
                if diffs:
                    lines += ["", "| sambar − … (paired by run) | runs | mean ± 95% CI | per run |", "| --- | ---: | ---: | --- |"]
                    for other, d in diffs.items():
                        lines.append(f"| {other} | {d['n']} | {_fmt(d)} | {', '.join(f'{100 * v:+.1f}' for v in d['per_run'])} |")
                    arm["paired"] = diffs
                    arm["verdict"] = _verdict(diffs, len(RUNS))
                    lines += ["", f"Verdict (registered rule): **{arm['verdict']}**"]
                lines.append("")
        out["machine"] = sorted({json.dumps(r["machine"], sort_keys=True) for r in rows})
        (DOCS / "narrow.json").write_text(json.dumps(out, indent=1, default=str) + "\n")
        (DOCS / "narrow.md").write_text("\n".join(lines) + "\n")
        _plot(out, DOCS / "narrow.png")
        print("\n".join(lines))


def mechanism(root: Path) -> None:
    import numpy as np

    m_tasks, eps = len(PRETRAIN_TASKS), 1e-8
    out: dict[str, Any] = {}
    for family in FAMILIES:
        pre_path = root / family / "pretrained"
        if not pre_path.exists():
            continue
        pre = Bundle.load(pre_path)
        keys = sorted(pre.importance)

        def flat(t: Any) -> np.ndarray:
            return np.concatenate([t[k].detach().double().flatten().numpy() for k in keys])

        theta0, omega_bar0 = flat(pre.weights), flat(pre.importance)
        for schedule in SCHEDULES:
            sam_path = root / family / schedule / "sambar" / "run0"
            if not sam_path.exists():
                continue
            sam = Bundle.load(sam_path)
            omega1 = (m_tasks + 1) * flat(sam.importance) - m_tasks * omega_bar0  # eq. (11) inverted
            w = omega_bar0 / (omega_bar0 + np.clip(omega1, 0, None) + eps)
            dec = np.empty(len(w), dtype=np.int64)  # deciles by rank: ties (many equal w) still fill all ten
            dec[np.argsort(w, kind="stable")] = np.arange(len(w)) * 10 // len(w)
            arm: dict[str, Any] = {
                "mass_ratio_new_over_mean_pretrain": float(omega1.sum() / omega_bar0.sum()),
                "pretrain_share_of_omega_bar1": float(m_tasks * omega_bar0.sum() / ((m_tasks + 1) * flat(sam.importance).sum())),
                "w_gt_half": float((w > 0.5).mean()),
                "drift_by_w_decile": {},
            }
            for method in ("sambar", "sft"):
                path = root / family / schedule / method / "run0"
                if path.exists():
                    d = np.abs(flat(Bundle.load(path).weights) - theta0)
                    arm["drift_by_w_decile"][method] = [float(d[dec == i].mean()) for i in range(10)]
            lines = [json.loads(x) for x in (root / family / schedule / "sambar" / "run0.metrics.jsonl").read_text().splitlines() if x.strip()]
            arm["curve"] = {k: [r[k] for r in lines] for k in ("step", "violation", "u_norm", "loss")}
            out[f"{family}/{schedule}"] = arm
    (DOCS / "mechanism.json").write_text(json.dumps(out, indent=1) + "\n")
    _plot_mechanism(out, DOCS / "mechanism.png")
    for arm, a in out.items():
        print(f"{arm}: mass ratio {a['mass_ratio_new_over_mean_pretrain']:.3g}, pretraining share of Ω̄₁ {100 * a['pretrain_share_of_omega_bar1']:.1f} %, "
              f"w > 0.5 on {100 * a['w_gt_half']:.0f} %, final ‖θ − z‖ {a['curve']['violation'][-1]:.3g}, ‖u‖ {a['curve']['u_norm'][-1]:.3g}")


def _plot_mechanism(res: dict[str, Any], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not res:
        return
    fig = Figure(figsize=(13, 3.6))
    FigureCanvasAgg(fig)
    ax1, ax2, ax3, ax4 = fig.subplots(1, 4)
    for arm, a in res.items():
        c = a["curve"]
        ax1.plot(c["step"], c["violation"], label=arm)
        ax2.plot(c["step"], c["u_norm"], label=arm)
        ax4.plot(range(1, 11), a["drift_by_w_decile"].get("sambar", [float("nan")] * 10), label=f"{arm} sambar")
        if "sft" in a["drift_by_w_decile"]:
            ax4.plot(range(1, 11), a["drift_by_w_decile"]["sft"], "--", label=f"{arm} sft")
    arms = list(res)
    ax3.bar(range(len(arms)), [res[a]["mass_ratio_new_over_mean_pretrain"] for a in arms])
    ax3.set_yscale("log")
    ax3.set_xticks(range(len(arms)), [a.replace("/", "\n") for a in arms], fontsize=6)
    ax1.set_title("‖θ − z‖ over the SAMBAR stage", fontsize=9)
    ax2.set_title("‖u‖ over the SAMBAR stage", fontsize=9)
    ax3.set_title("ΣΩ₁ / ΣΩ̄₀ (new task / mean pretraining task)", fontsize=9)
    ax4.set_title("mean |θ* − θ*₀| by decile of w", fontsize=9)
    ax1.set_yscale("log")
    ax2.set_yscale("log")
    ax4.set_yscale("log")
    ax1.legend(fontsize=6)
    ax4.legend(fontsize=5)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _fmt(m: dict[str, Any]) -> str:
    ci = m.get("ci")
    return f"{100 * m['mean']:.1f}" + (f" ± {100 * ci:.1f}" if ci is not None else "")


def _paired(arm: dict[str, Any]) -> dict[str, Any]:
    if "sambar" not in arm:
        return {}
    out = {}
    for other in ("sft", "cotrain"):
        if other not in arm:
            continue
        common = sorted(set(arm["sambar"]["per_run"]) & set(arm[other]["per_run"]))
        if not common:
            continue
        vals = [arm["sambar"]["per_run"][r] - arm[other]["per_run"][r] for r in common]
        out[other] = {**mean_ci(vals).as_dict(), "n": len(vals), "per_run": vals}
    return out


def _verdict(diffs: dict[str, Any], needed: int) -> str:
    """Amendment 5's rule: within 3 points of cotrain, or > 5 points above SFT with a CI excluding 0."""
    if any(d["n"] < needed for d in diffs.values()) or len(diffs) < 2:
        return f"descriptive only (fewer than {needed} paired runs)"
    co, sft = diffs["cotrain"], diffs["sft"]
    if co["mean"] >= -0.03:
        return "passes (within 3 points of cotrain)"
    if sft["mean"] > 0.05 and sft.get("ci") is not None and sft["mean"] - sft["ci"] > 0:
        return "passes (more than 5 points above sft, CI excludes 0)"
    return "does not pass"


def _table_verdicts(res: dict[str, Any]) -> dict[str, str]:
    """The registered verdict per sequence of a Protocol.table result (its paired differences against sft and cotrain)."""
    out = {}
    for name, r in res.items():
        paired = (r.get("paired") or {}).get("differences", {})
        out[name] = _verdict({m: {**d, "n": len(d["per_run"])} for m, d in paired.items() if m in ("sft", "cotrain")}, len(RUNS))
    return out


def _plot(res: dict[str, Any], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    arms = list(res["arms"])
    if not arms:
        return
    methods = ["pretrained", "sft", "sambar", "cotrain"]
    fig = Figure(figsize=(max(6, 1.6 * len(arms)), 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    width = 0.8 / len(methods)
    for i, method in enumerate(methods):
        vals = [100 * res["arms"][a].get(method, {}).get("weighted_avg_sr", {}).get("mean", float("nan")) for a in arms]
        errs = [100 * (res["arms"][a].get(method, {}).get("weighted_avg_sr", {}).get("ci") or 0.0) for a in arms]
        # Clipped to the feasible 0..100 % (a t interval over 2-3 runs can exceed it).
        yerr = [[min(e, v) for v, e in zip(vals, errs)], [min(e, 100 - v) for v, e in zip(vals, errs)]]
        ax.bar([j + i * width for j in range(len(arms))], vals, width, yerr=yerr, capsize=2, label=method)
    ax.set_xticks([j + width * 1.5 for j in range(len(arms))], [a.replace("/", "\n") for a in arms], fontsize=8)
    ax.set_ylabel("Weighted Avg SR (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.set_title(f"Round 4 phase 1: after learning {NEW_TASK} (mean ± 95% CI over runs)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


# ---------------------------------------------------------------------- phase 2 (sequences)
# Round 3's protocol with the family as a factor: its pretraining, training and report steps are
# reused as they are (benchmarks/retention_protocol.py); only the pretrained policy's family and
# amendment 5's screening differ.
import shutil  # noqa: E402

import retention_protocol as rp  # noqa: E402  (benchmarks/ is on the path when run as a script)

RAMP_LABELS = ("sambar-ramp rho_max=0.2", "sambar-ramp rho_max=1")  # the grid of amendment 5 (iii), fifth note
SEQ_QUALIFY, SEQ_SFT_MIN = 6, 0.8  # D and E: 3 tasks each; sft must reach 80 % on validation
SEQ_DOCS = DOCS


class Sequences(rp.Protocol):
    def __init__(self, family: str, root: Path):
        super().__init__(root / "seq" / family, SEQ_DOCS / f"seq-{family}")
        self.family, self.demo_root = family, root / "seq" / "demos"

    def demos(self, task: str) -> DemoSet:
        return cached_demos(rp.SUITE, task, self.demo_root / task, rp.DEMOS, rp.DEMO_SEED)

    def pretrained(self, estimator: str = "empirical") -> Bundle:
        if estimator != "empirical":
            raise SystemExit(f"phase 2 pretrains with the empirical estimator only, not {estimator}")
        path = self.root / "pretrained"
        if not path.exists():
            t0 = time.perf_counter()
            pretrain(concat_demos([self.demos(t) for t in rp.PRETRAIN_TASKS]), out=path, family_name=self.family, config=rp.PRE_CFG)
            log(f"{self.family}: pretrained on MT10 in {time.perf_counter() - t0:.0f} s")
        return Bundle.load(path)

    def train(self, label: str, seq_name: str, sequence: list[str], seed: int, **kw: Any) -> list[Path]:
        # sft's first stage at seed 0 is the screening's stage (the same parent, demos, config and
        # seed: bit-identical under determinism), so it is copied, not retrained.
        first = self.root / "screen" / sequence[0] / "runs" / "screen" / "sft" / "seed0" / f"1-{sequence[0]}"
        out = self.root / "runs" / seq_name / "sft" / "seed0" / f"1-{sequence[0]}"
        if label == "sft" and seed == 0 and seq_name != "screen" and kw.get("root") is None and first.exists() and not out.exists():
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copytree(first, out)
        return super().train(label, seq_name, sequence, seed, **kw)

    def draw_record(self) -> dict[str, Any]:
        path = self.root / "sequences.json"
        if not path.exists():
            raise SystemExit(f"{path}: run the screen step first")
        return json.loads(path.read_text())

    def sequences(self) -> dict[str, list[str]]:
        # round 3's tuning sequence A joins the family's own D, E (and B, C): the variants tune on it (fifth note)
        r3 = json.loads((DOCS.parent / "protocol" / "sequences.json").read_text())["sequences"]
        return {"A": r3["A"], **self.draw_record()["sequences"]}

    def candidates(self) -> list[str]:
        r3 = json.loads((DOCS.parent / "protocol" / "sequences.json").read_text())
        drawn = {t for seq in r3["sequences"].values() for t in seq}
        return [t for t in r3["order"] if t not in drawn]

    def screen_one(self, task: str) -> dict[str, Any]:
        """Amendment 5 (i) for one task, cached: pretrained ≤ 30 % on seed 100 × 10, then sft ≥ 80 % on 100, 101 × 5."""
        pre = self.pretrained()
        rec = self.evaluate(pre, self.root / "screen" / task, [task], [rp.SCREEN_SEED], rp.SCREEN_EPISODES, [task])
        row: dict[str, Any] = {"task": task, "pretrained_sr_seed100": rec["per_task"][task]["sr"]}
        if row["pretrained_sr_seed100"] > rp.SOLVED_MAX:
            return {**row, "verdict": f"passed over: the pretrained policy solves it ({row['pretrained_sr_seed100']:.0%} > {rp.SOLVED_MAX:.0%})"}
        try:
            self.demos(task)
        except Exception as exc:  # noqa: BLE001 - an expert that cannot yield the demos is a screening outcome
            return {**row, "verdict": f"passed over: no demos ({exc})"}
        (stage,) = self.train("sft", "screen", [task], 0, root=self.root / "screen" / task)
        val = self.evaluate(Bundle.load(stage), stage.parent / "validation", [task], rp.VALIDATION_SEEDS, rp.VALIDATION_EPISODES, [task])
        row["sft_sr_validation"] = val["per_task"][task]["sr"]
        if row["sft_sr_validation"] < SEQ_SFT_MIN:
            return {**row, "verdict": f"passed over: sft does not learn it ({row['sft_sr_validation']:.0%} < {SEQ_SFT_MIN:.0%})"}
        return {**row, "verdict": "qualifies"}

    def assemble(self) -> tuple[list[dict[str, Any]], list[str], bool]:
        """Verdicts in draw order as far as they are known; complete when 6 qualify (or the pool is walked)."""
        rows, qualified = [], []
        for task in self.candidates():
            if len(qualified) == SEQ_QUALIFY:
                return rows, qualified, True
            path = self.root / "screen" / task / "verdict.json"
            if not path.exists():
                return rows, qualified, False
            rows.append(json.loads(path.read_text()))
            if rows[-1]["verdict"] == "qualifies":
                qualified.append(rows[-1]["task"])
        return rows, qualified, True

    def screen(self, shard: int, shards: int) -> None:
        self.pretrained()
        for i, task in enumerate(self.candidates()):
            if self.assemble()[2]:
                break
            path = self.root / "screen" / task / "verdict.json"
            if i % shards != shard or path.exists():
                continue
            row = self.screen_one(task)
            path.write_text(json.dumps(row))
            log(f"{self.family} screen {task}: {row['verdict']}")
        rows, qualified, complete = self.assemble()
        if not complete:
            log("screening: waiting for the other shard's verdicts")
            return
        r3 = json.loads((DOCS.parent / "protocol" / "sequences.json").read_text())["sequences"]
        record = {"rule": "docs/protocol.md amendment 5 (i)", "family": self.family, "order": self.candidates(), "screened": rows,
                  "sequences": {"D": qualified[0:3], "E": qualified[3:6], "B": r3["B"], "C": r3["C"]}}
        (self.root / "sequences.json").write_text(json.dumps(record, indent=2))
        self.copy("sequences.json")
        log(f"{self.family}: D = {record['sequences']['D']}, E = {record['sequences']['E']}")

    def seq_table(self) -> None:
        self.table(None, "report")
        res = json.loads((self.docs / "report.json").read_text())
        verdicts = _table_verdicts(res)
        (self.docs / "verdicts.json").write_text(json.dumps(verdicts, indent=2))
        print(json.dumps(verdicts, indent=2))

    def seq_mechanism(self, seq_names: list[str]) -> None:
        """Per sequence, run 0, per SAMBAR stage i: ‖θ − z‖ and ‖u‖ over the stage, ΣΩᵢ / ΣΩ̄ᵢ₋₁ (the new
        task's mass over the mean earlier task's, Ωᵢ from eq. (11) inverted), and after the last stage the
        drift |θ − θ*₀| by decile of w = Ω̄₀ / (Ω̄₀ + Ω₁ + ε) for sambar and sft."""
        import numpy as np

        eps, out = 1e-8, {}
        pre = self.pretrained()
        keys = sorted(pre.importance)

        def flat(t: Any) -> np.ndarray:
            return np.concatenate([t[k].detach().double().flatten().numpy() for k in keys])

        theta0 = flat(pre.weights)
        for name in seq_names:
            seq = self.sequences()[name]
            base = self.root / "runs" / name
            stages = [base / "sambar" / "seed0" / f"{i + 1}-{t}" for i, t in enumerate(seq)]
            if not all(p.exists() for p in stages):
                continue
            prev, prev_n, arm = flat(pre.importance), int(pre.task_count.total), {"stages": []}
            w = None
            for path in stages:
                b = Bundle.load(path)
                n = int(b.task_count.total)
                omega_i = np.clip(n * flat(b.importance) - prev_n * prev, 0, None)
                if w is None:
                    w = prev / (prev + omega_i + eps)
                lines = [json.loads(x) for x in path.with_name(path.name + ".metrics.jsonl").read_text().splitlines() if x.strip()]
                arm["stages"].append({"task": path.name.split("-", 1)[1], "mass_ratio": float(omega_i.sum() / prev.sum()),
                                      "curve": {k: [r[k] for r in lines] for k in ("step", "violation", "u_norm")}})
                prev, prev_n = flat(b.importance), n
            dec = np.empty(len(w), dtype=np.int64)  # deciles by rank, as in the narrow regime's mechanism
            dec[np.argsort(w, kind="stable")] = np.arange(len(w)) * 10 // len(w)
            arm["drift_by_w_decile"] = {}
            for method in ("sambar", "sft"):
                last = base / method / "seed0" / f"{len(seq)}-{seq[-1]}"
                if last.exists():
                    d = np.abs(flat(Bundle.load(last).weights) - theta0)
                    arm["drift_by_w_decile"][method] = [float(d[dec == i].mean()) for i in range(10)]
            out[name] = arm
        (self.docs / "mechanism.json").write_text(json.dumps(out, indent=1) + "\n")
        _plot_seq_mechanism(out, self.docs / "mechanism.png", self.family)
        for name, a in out.items():
            print(name, [(s["task"], f"{s['mass_ratio']:.3g}", f"{s['curve']['violation'][-1]:.3g}", f"{s['curve']['u_norm'][-1]:.3g}") for s in a["stages"]])


class Narrow30(Sequences):
    """Amendment 5 (ii), fifth note: the paper's narrow regime with m = 30 pretraining tasks and one new task."""

    def __init__(self, family: str, root: Path):
        super().__init__(family, root)
        self.n30 = root / "narrow30" / family

    def tasks30(self) -> list[str]:
        return json.loads((DOCS.parent / "protocol" / "regime-tasks.json").read_text())["pretrain_tasks"]

    def pretrained30(self) -> Bundle:
        path = self.n30 / "pretrained"
        if not path.exists():
            tasks = self.tasks30()
            cfg = dataclasses.replace(rp.PRE_CFG, steps=rp.REGIME_STEPS_PER_TASK * len(tasks))
            t0 = time.perf_counter()
            pretrain(concat_demos([self.demos(t) for t in tasks]), out=path, family_name=self.family, config=cfg)
            log(f"{self.family}: pretrained on {len(tasks)} tasks ({cfg.steps} steps) in {time.perf_counter() - t0:.0f} s")
        return Bundle.load(path)

    def new_task(self) -> str:
        """The first phase-2 qualifier outside the 30 that the m = 30 policy does not solve (cached, recorded)."""
        path = self.n30 / "new-task.json"
        if path.exists():
            return json.loads(path.read_text())["task"]
        tasks30, walk = set(self.tasks30()), []
        for row in json.loads((self.docs / "sequences.json").read_text())["screened"]:
            if row["verdict"] != "qualifies" or row["task"] in tasks30:
                continue
            rec = self.evaluate(self.pretrained30(), self.n30 / "screen" / row["task"], [row["task"]], [rp.SCREEN_SEED], rp.SCREEN_EPISODES, [row["task"]])
            sr = rec["per_task"][row["task"]]["sr"]
            walk.append({"task": row["task"], "pretrained30_sr_seed100": sr})
            if sr <= rp.SOLVED_MAX:
                record = {"rule": "docs/protocol.md amendment 5, fifth note (ii)", "family": self.family, "walk": walk, "task": row["task"]}
                path.write_text(json.dumps(record, indent=2))
                shutil.copyfile(path, self.docs / "narrow30-task.json")
                return row["task"]
        raise SystemExit(f"{self.family}: no phase-2 qualifier outside the 30 tasks is left unsolved by the m = 30 policy ({walk})")

    def run(self, labels: list[str], runs: list[int]) -> None:
        pre, tasks30, task = self.pretrained30(), self.tasks30(), self.new_task()
        tasks = [*tasks30, task]
        done = {(r["label"], r["run"]) for r in self._rows("narrow30.jsonl")}
        for run in runs:
            for label in ["pretrained", *labels]:
                if (label, run) in done:
                    continue
                t0 = time.perf_counter()
                if label == "pretrained":
                    bundle, where = pre, self.n30 / "runs" / "pretrained" / f"seed{run}"
                else:
                    (path,) = self.train(label, "N30", [task], run, pretrained=pre, pretrain_tasks=tasks30, root=self.n30)
                    bundle, where = Bundle.load(path), path.parent / "report"
                rec = self.evaluate(bundle, where, tasks, [run], rp.REPORT_EPISODES, [task])
                row = {**self._report_row("N30", label, run, [task], rec, time.perf_counter() - t0), "m": len(tasks30), "machine": machine.record()}
                self._append("narrow30.jsonl", row)
                log(f"narrow30 {self.family} {label} run {run}: pre {row['pretrain_sr']:.2f} new {row['new']} wavg {row['weighted_avg_sr']:.3f}")

    def narrow30_table(self) -> None:
        self.table(None, "narrow30", rows_name="narrow30.jsonl")
        res = json.loads((self.docs / "narrow30.json").read_text())
        verdicts = _table_verdicts(res)
        (self.docs / "narrow30-verdict.json").write_text(json.dumps(verdicts, indent=2))
        print(json.dumps(verdicts, indent=2))


def ramp_table(family: str, root: Path) -> None:
    """(iii): the selected sambar-ramp setting against the family's sft, sambar and cotrain rows on D, E, paired by run."""
    sq = Sequences(family, root)
    sel = json.loads((sq.docs / "selection.json").read_text())["selected"]
    sq.table(None, "report-ramp", reference=sel)
    res = json.loads((sq.docs / "report-ramp.json").read_text())
    verdicts = _table_verdicts(res)
    (sq.docs / "verdicts-ramp.json").write_text(json.dumps({"selected": sel, "verdicts": verdicts}, indent=2))
    print(json.dumps(verdicts, indent=2))


# ---------------------------------------------------------------------- (iv) checkpoint selection
SNAPSHOTS = 5  # per stage, evenly spaced; the last is the stage's own end


class Selection(Narrow):
    """Amendment 5 (iv), fifth note, on phase 1's arm: each stage rerun with weight snapshots; the best on validation."""

    def snap_stage(self, family: str, method: str, run: int) -> tuple[Path, list[int]]:
        from safetensors.torch import load_file, save_file

        spec = SCHEDULES["s3"]
        cfg = dataclasses.replace(spec["cfg"], seed=run)
        every = cfg.steps // SNAPSHOTS
        out = self.root / family / "select" / method / f"run{run}"
        steps = [every * (k + 1) for k in range(SNAPSHOTS)]
        if not out.exists():
            ckpt = out.parent / f"{out.name}.ckpt"
            snaps = out.parent / f"{out.name}.snapshots"
            snaps.mkdir(parents=True, exist_ok=True)

            def grab(step: int, total: int, info: Any) -> None:  # the checkpoint of step − 1 is on disk now
                if (step - 1) % every == 0 and step > 1 and (ckpt / "state.safetensors").exists():
                    t = load_file(str(ckpt / "state.safetensors"))
                    save_file({k[len("model."):]: v for k, v in t.items() if k.startswith("model.")}, str(snaps / f"step{step - 1}.safetensors"))

            replay = concat_demos([self.demos(t) for t in PRETRAIN_TASKS]) if METHODS[method].needs_replay else None
            t0 = time.perf_counter()
            finetune(self.pretrained(family), self.demos(NEW_TASK), task=NEW_TASK, out=out, method=method, method_params=METHOD_PARAMS[method],
                     config=dataclasses.replace(cfg, checkpoint_every=every), replay=replay, progress=grab)
            log(f"select {family} {method} run {run}: trained with snapshots in {time.perf_counter() - t0:.0f} s")
        return out, steps

    def snapshot(self, out: Path, step: int, final: Bundle) -> Bundle:
        from safetensors.torch import load_file

        if step == SCHEDULES["s3"]["cfg"].steps:
            return final
        w = load_file(str(out.parent / f"{out.name}.snapshots" / f"step{step}.safetensors"))
        return Bundle.create({k: w[k] for k in final.weights}, policy=final.policy, importance=final.importance.to_dict(), tasks=final.tasks,
                             task_count=final.task_count, provenance=final.manifest.importance_provenance)

    def select(self, families: list[str], runs: list[int]) -> None:
        rows_path = DOCS / "select.jsonl"
        done = {(r["family"], r["method"], r["run"]) for r in map(json.loads, rows_path.read_text().splitlines())} if rows_path.exists() else set()
        for run in runs:
            for family in families:
                for method in ("sft", "sambar", "cotrain"):
                    if (family, method, run) in done:
                        continue
                    out, steps = self.snap_stage(family, method, run)
                    final = Bundle.load(out)
                    phase1 = Bundle.load(self.root / family / "s3" / method / f"run{run}")
                    same = all(torch_equal(final.weights[k], phase1.weights[k]) for k in phase1.weights)
                    val = {}
                    for step in steps:
                        where = out.parent / f"{out.name}.eval" / f"step{step}"
                        cache = where / "validation.json"
                        if not cache.exists():
                            where.mkdir(parents=True, exist_ok=True)
                            rec = evaluate_bundle(self.snapshot(out, step, final), tasks=TASKS, episodes=rp.VALIDATION_EPISODES, seeds=rp.VALIDATION_SEEDS,
                                                  finetune_tasks=[NEW_TASK])
                            cache.write_text(json.dumps(rec["metrics"]["weighted_avg_sr"]))
                        val[step] = json.loads(cache.read_text())["mean"]
                    best = max(reversed(steps), key=lambda s: val[s])  # a tie: the later
                    report = out.parent / f"{out.name}.eval" / f"step{best}" / "report.json"
                    if not report.exists():
                        rec = evaluate_bundle(self.snapshot(out, best, final), tasks=TASKS, episodes=EPISODES, seeds=[run], finetune_tasks=[NEW_TASK])
                        report.write_text(json.dumps({t: v["sr"] for t, v in rec["per_task"].items()} | {"_metrics": {k: rec["metrics"][k]["mean"] for k in ("pretrain_sr", "finetune_sr", "weighted_avg_sr")}}))
                    rep = json.loads(report.read_text())
                    row = {"family": family, "schedule": "s3", "method": method, "run": run, "snapshots": steps, "validation_weighted_avg_sr": val,
                           "selected": best, "rerun_equals_phase1": same, **rep["_metrics"], "per_task": {k: v for k, v in rep.items() if k != "_metrics"},
                           "machine": machine.record(), "time": time.strftime("%Y-%m-%d %H:%M:%S")}
                    with rows_path.open("a") as f:
                        f.write(json.dumps(row) + "\n")
                    log(f"select {family} {method} run {run}: validation {val} -> step {best}: weighted {100 * row['weighted_avg_sr']:.1f} (rerun = phase 1: {same})")


def torch_equal(a: Any, b: Any) -> bool:
    import torch

    return bool(torch.equal(a, b))


def _plot_seq_mechanism(res: dict[str, Any], path: Path, family: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not res:
        return
    fig = Figure(figsize=(13, 3.6))
    FigureCanvasAgg(fig)
    ax1, ax2, ax3, ax4 = fig.subplots(1, 4)
    for name, a in res.items():
        offset = 0
        for i, st in enumerate(a["stages"]):  # stages end to end on one step axis
            c = st["curve"]
            steps = [offset + x for x in c["step"]]
            ax1.plot(steps, c["violation"], color=f"C{ord(name) % 10}", label=name if i == 0 else None)
            ax2.plot(steps, c["u_norm"], color=f"C{ord(name) % 10}", label=name if i == 0 else None)
            offset = steps[-1] if steps else offset
        ax3.plot(range(1, len(a["stages"]) + 1), [s["mass_ratio"] for s in a["stages"]], "o-", label=name)
        for method, style in (("sambar", "-"), ("sft", "--")):
            if method in a["drift_by_w_decile"]:
                ax4.plot(range(1, 11), a["drift_by_w_decile"][method], style, label=f"{name} {method}")
    for ax, title in ((ax1, "‖θ − z‖ over the SAMBAR stages"), (ax2, "‖u‖ over the SAMBAR stages"),
                      (ax3, "ΣΩᵢ / ΣΩ̄ᵢ₋₁ by stage"), (ax4, "|θ − θ*₀| after the sequence by decile of w")):
        ax.set_title(title, fontsize=9)
        ax.set_yscale("log")
        ax.legend(fontsize=6)
    ax3.set_xlabel("stage")
    ax4.set_xlabel("decile of w (1: lowest)")
    fig.suptitle(f"round 4 phase 2, {family}, run 0", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def seq_summary() -> None:
    """Phase 2 across families: Weighted Avg SR per family × sequence × method, the paired differences
    and the registered verdicts (docs/results/round4/seq.{md,json,png})."""
    out: dict[str, Any] = {}
    for family in FAMILIES:
        d = SEQ_DOCS / f"seq-{family}"
        if not (d / "report.json").exists():
            continue
        rep, verdicts = json.loads((d / "report.json").read_text()), json.loads((d / "verdicts.json").read_text())
        seqs = json.loads((d / "sequences.json").read_text())["sequences"]
        for name, r in sorted(rep.items()):
            diffs = (r.get("paired") or {}).get("differences", {})
            out[f"{family}/{name}"] = {
                "family": family, "sequence": name, "tasks": seqs[name],
                "methods": {m: {"runs": len(v["runs"]), "weighted_avg_sr": v["weighted_avg_sr"], "pretrain_sr": v["pretrain_sr"]}
                            for m, v in r["table"].items()},
                "sambar_minus": {m: {k: dd[k] for k in ("mean", "ci", "per_run")} for m, dd in diffs.items()},
                "verdict": verdicts.get(name),
            }
    passes: dict[str, str] = {}
    for f in dict.fromkeys(a["family"] for a in out.values()):
        decided = [a["verdict"] for a in out.values() if a["family"] == f and not a["verdict"].startswith("descriptive")]
        complete = len(decided) == sum(a["family"] == f for a in out.values())
        passes[f] = ("passes" if complete and all(v.startswith("passes") for v in decided)
                     else "does not pass" if any(not v.startswith("passes") for v in decided) else "undecided (runs missing)")
    lines = ["| family / sequence | tasks | runs | pretrained | sft | sambar | cotrain | sambar Pretrain SR | sft Pretrain SR | "
             "**sambar − sft** (paired) | **sambar − cotrain** (paired) | verdict |", "| --- | --- | ---: |" + " ---: |" * 8 + " --- |"]
    for key, a in out.items():
        m = a["methods"]
        cell = lambda x: _fmt(x) if x else "–"  # noqa: E731
        dif = lambda o: f"{100 * a['sambar_minus'][o]['mean']:+.1f} ± {100 * (a['sambar_minus'][o]['ci'] or 0):.1f}" if o in a["sambar_minus"] else "–"  # noqa: E731
        lines.append(f"| {key} | {' → '.join(t.removesuffix('-v3') for t in a['tasks'])} | {m.get('sambar', {}).get('runs', 0)} | "
                     + " | ".join(cell(m.get(x, {}).get("weighted_avg_sr")) for x in ("pretrained", "sft", "sambar", "cotrain"))
                     + f" | {cell(m.get('sambar', {}).get('pretrain_sr'))} | {cell(m.get('sft', {}).get('pretrain_sr'))} | {dif('sft')} | {dif('cotrain')} | {a['verdict']} |")
    lines += ["", "Family verdict (passes on every report sequence with all runs): "
              + ", ".join(f"`{f}` {v}" for f, v in passes.items())]
    (SEQ_DOCS / "seq.json").write_text(json.dumps({"arms": out, "family_passes": passes}, indent=1) + "\n")
    (SEQ_DOCS / "seq.md").write_text("\n".join(lines) + "\n")
    _plot_seq_summary(out, SEQ_DOCS / "seq.png")
    print("\n".join(lines))


def _plot_seq_summary(res: dict[str, Any], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not res:
        return
    methods = ("pretrained", "sft", "sambar", "cotrain")
    fig = Figure(figsize=(max(6, 1.6 * len(res)), 3.8))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    width = 0.8 / len(methods)
    for j, m in enumerate(methods):
        xs = [i + (j - 1.5) * width for i in range(len(res))]
        vals = [100 * a["methods"].get(m, {}).get("weighted_avg_sr", {}).get("mean", float("nan")) for a in res.values()]
        errs = [100 * (a["methods"].get(m, {}).get("weighted_avg_sr", {}).get("ci") or 0) for a in res.values()]
        ax.bar(xs, vals, width, yerr=errs, capsize=2, label=m)
    ax.set_xticks(range(len(res)), [k.replace("/", "\n") for k in res], fontsize=7)
    ax.set_ylabel("Weighted Avg SR (%)")
    ax.set_ylim(0, 105)
    ax.set_title("round 4 phase 2: screened sequences, after the last stage (mean ± 95% CI over runs)", fontsize=9)
    ax.legend(fontsize=7, ncol=4, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def fifth_summary() -> None:
    """The fifth note's three parts in one table each (docs/results/round4/fifth.{md,json,png}):
    (iii) sambar-ramp on D, E; (ii) the m = 30 narrow regime; (iv) checkpoint selection on phase 1."""
    out: dict[str, Any] = {"ramp": {}, "narrow30": {}, "select": {}}
    pct = lambda d: f"{100 * d['mean']:.1f} ± {100 * (d['ci'] or 0):.1f}" if d else "–"  # noqa: E731
    dif = lambda d: f"{100 * d['mean']:+.1f} ± {100 * (d['ci'] or 0):.1f}" if d else "–"  # noqa: E731
    lines = ["### (iii) `sambar-ramp`, tuned on A, reported on D and E", "",
             "| family / sequence | selected (A validation: it / `sambar`) | runs | sft | sambar | **sambar-ramp** | cotrain | ramp Pretrain SR | "
             "ramp − sft | ramp − sambar | ramp − cotrain | verdict |", "| --- | --- | ---: |" + " ---: |" * 8 + " --- |"]
    for family in FAMILIES:
        d = SEQ_DOCS / f"seq-{family}"
        if not (d / "report-ramp.json").exists():
            continue
        sel = json.loads((d / "selection.json").read_text())
        rep, ver = json.loads((d / "report-ramp.json").read_text()), json.loads((d / "verdicts-ramp.json").read_text())
        for name, r in sorted(rep.items()):
            t, label = r["table"], sel["selected"]
            if label not in t:
                continue
            diffs = (r.get("paired") or {}).get("differences", {})
            out["ramp"][f"{family}/{name}"] = {"selected": label, "table": {m: t[m]["weighted_avg_sr"] for m in t}, "differences": diffs, "verdict": ver["verdicts"].get(name)}
            lines.append(f"| {family}/{name} | {label.split()[-1]} ({100 * sel['validation_weighted_avg_sr']:.1f} / {100 * sel['sambar_validation_weighted_avg_sr']:.1f}) | "
                         f"{len(t[label]['runs'])} | " + " | ".join(pct(t.get(m, {}).get("weighted_avg_sr")) for m in ("sft", "sambar", label, "cotrain"))
                         + f" | {pct(t[label]['pretrain_sr'])} | {dif(diffs.get('sft'))} | {dif(diffs.get('sambar'))} | {dif(diffs.get('cotrain'))} | {ver['verdicts'].get(name)} |")
    lines += ["", "### (ii) the narrow regime with m = 30 pretraining tasks, one new task", "",
              "| family | new task | runs | pretrained | sft | sambar | cotrain | sambar Pretrain SR (30) | sft Pretrain SR (30) | new task: sambar / sft | "
              "sambar − sft | sambar − cotrain | verdict |", "| --- | --- | ---: |" + " ---: |" * 9 + " --- |"]
    for family in FAMILIES:
        d = SEQ_DOCS / f"seq-{family}"
        if not (d / "narrow30.json").exists():
            continue
        r = json.loads((d / "narrow30.json").read_text())["N30"]
        ver = json.loads((d / "narrow30-verdict.json").read_text()).get("N30") if (d / "narrow30-verdict.json").exists() else None
        t, (task,) = r["table"], r["sequence"]
        diffs = (r.get("paired") or {}).get("differences", {})
        out["narrow30"][family] = {"task": task, "table": {m: {k: t[m][k] for k in ("weighted_avg_sr", "pretrain_sr")} | {"new": t[m]["tasks"][task]} for m in t},
                                   "differences": diffs, "verdict": ver}
        g = lambda m, k: t.get(m, {}).get(k)  # noqa: E731
        lines.append(f"| {family} | {task} | {len(t.get('sambar', {}).get('runs', []))} | " + " | ".join(pct(g(m, "weighted_avg_sr")) for m in ("pretrained", "sft", "sambar", "cotrain"))
                     + f" | {pct(g('sambar', 'pretrain_sr'))} | {pct(g('sft', 'pretrain_sr'))} | "
                     + f"{pct(t.get('sambar', {}).get('tasks', {}).get(task))} / {pct(t.get('sft', {}).get('tasks', {}).get(task))} | {dif(diffs.get('sft'))} | {dif(diffs.get('cotrain'))} | {ver} |")
    lines += ["", "### (iv) checkpoint selection on phase 1's arm (schedule s3; 5 snapshots per stage, best on validation seeds 100, 101 × 5)", "",
              "| family | method | runs | last checkpoint | selected checkpoint | steps selected (per run) |", "| --- | --- | ---: | ---: | ---: | --- |"]
    sel_path, narrow_rows = DOCS / "select.jsonl", {r["key"]: r for r in Narrow(Path("out/round4")).rows()} if (DOCS / "narrow.jsonl").exists() else {}
    rows = [json.loads(x) for x in sel_path.read_text().splitlines() if x.strip()] if sel_path.exists() else []
    for family in FAMILIES:
        fam = {m: sorted((r for r in rows if r["family"] == family and r["method"] == m), key=lambda r: r["run"]) for m in ("sft", "sambar", "cotrain")}
        if not any(fam.values()):
            continue
        arm: dict[str, Any] = {}
        for m, rs in fam.items():
            if not rs:
                continue
            last = [narrow_rows[f"{family}/s3/{m}/run{r['run']}"]["weighted_avg_sr"] for r in rs]
            best = [r["weighted_avg_sr"] for r in rs]
            arm[m] = {"runs": [r["run"] for r in rs], "last": mean_ci(last).as_dict(), "selected": mean_ci(best).as_dict(), "per_run_selected": best,
                      "per_run_last": last, "steps": [r["selected"] for r in rs], "rerun_equals_phase1": all(r["rerun_equals_phase1"] for r in rs)}
            lines.append(f"| {family} | {m} | {len(rs)} | {pct(arm[m]['last'])} | {pct(arm[m]['selected'])} | {', '.join(map(str, arm[m]['steps']))} |")
        if all(m in arm and len(arm[m]["runs"]) == len(RUNS) for m in ("sft", "sambar", "cotrain")):
            diffs = {o: {**mean_ci([a - b for a, b in zip(arm["sambar"]["per_run_selected"], arm[o]["per_run_selected"])]).as_dict(),
                         "per_run": [a - b for a, b in zip(arm["sambar"]["per_run_selected"], arm[o]["per_run_selected"])]} for o in ("sft", "cotrain")}
            arm["differences_selected"] = diffs
            arm["verdict_selected"] = _verdict({o: {**d, "n": len(d["per_run"])} for o, d in diffs.items()}, len(RUNS))
            lines.append(f"| {family} | sambar − sft / − cotrain (selected, paired) | {len(RUNS)} | | {dif(diffs['sft'])} / {dif(diffs['cotrain'])} | {arm['verdict_selected']} |")
        out["select"][family] = arm
    lines += ["", "### (sixth note) phase 1 for `sambar-ramp`: the quickstart's regime, schedule s3, 3 runs × 10 episodes", "",
              "| family | ρ_max | runs | sft | sambar | **sambar-ramp** | cotrain | ramp Pretrain SR | ramp − sft | ramp − cotrain | verdict |",
              "| --- | ---: | ---: |" + " ---: |" * 7 + " --- |"]
    out["phase1_ramp"] = {}
    for family in FAMILIES:
        by = {(r["method"], r["run"]): r for k, r in narrow_rows.items() if r["family"] == family and r["schedule"] == "s3"}
        ramp = [by[("sambar-ramp", k)] for k in RUNS if ("sambar-ramp", k) in by]
        if not ramp:
            continue
        runs = [r["run"] for r in ramp]
        col = {m: [by[(m, k)]["weighted_avg_sr"] for k in runs] for m in ("sft", "sambar", "sambar-ramp", "cotrain")}
        diffs = {o: {**mean_ci([a - b for a, b in zip(col["sambar-ramp"], col[o])]).as_dict(), "per_run": [a - b for a, b in zip(col["sambar-ramp"], col[o])]}
                 for o in ("sft", "cotrain")}
        verdict = _verdict({o: {**d, "n": len(d["per_run"])} for o, d in diffs.items()}, len(RUNS))
        rho_max = ramp[0].get("rho_max") or method_params(family, "sambar-ramp").get("rho_max")
        out["phase1_ramp"][family] = {"rho_max": rho_max, "runs": runs, "weighted_avg_sr": {m: mean_ci(v).as_dict() for m, v in col.items()},
                                      "differences": diffs, "verdict": verdict}
        lines.append(f"| {family} | {rho_max} | {len(runs)} | " + " | ".join(pct(mean_ci(col[m]).as_dict()) for m in ("sft", "sambar", "sambar-ramp", "cotrain"))
                     + f" | {pct(mean_ci([r['pretrain_sr'] for r in ramp]).as_dict())} | {dif(diffs['sft'])} | {dif(diffs['cotrain'])} | {verdict} |")
    (DOCS / "fifth.json").write_text(json.dumps(out, indent=1) + "\n")
    (DOCS / "fifth.md").write_text("\n".join(lines) + "\n")
    _plot_fifth(out, DOCS / "fifth.png")
    print("\n".join(lines))


def _plot_fifth(res: dict[str, Any], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(14, 3.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)

    def bars(ax: Any, groups: dict[str, dict[str, Any]], title: str) -> None:
        methods = list(dict.fromkeys(m for g in groups.values() for m in g))
        width = 0.8 / max(1, len(methods))
        for j, m in enumerate(methods):
            xs = [i + (j - (len(methods) - 1) / 2) * width for i in range(len(groups))]
            vals = [100 * g[m]["mean"] if m in g else float("nan") for g in groups.values()]
            errs = [100 * (g[m].get("ci") or 0) if m in g else 0 for g in groups.values()]
            ax.bar(xs, vals, width, yerr=errs, capsize=2, label=m)
        ax.set_xticks(range(len(groups)), [k.replace("/", "\n") for k in groups], fontsize=7)
        ax.set_ylim(0, 105)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=6, loc="lower right")

    bars(axes[0], {k: {("sambar-ramp" if m.startswith("sambar-ramp") else m): v for m, v in a["table"].items() if m != "pretrained"} for k, a in res["ramp"].items()},
         "(iii) sambar-ramp on D, E: Weighted Avg SR (%)")
    bars(axes[1], {k: {m: v["weighted_avg_sr"] for m, v in a["table"].items()} for k, a in res["narrow30"].items()}, "(ii) m = 30, one new task: Weighted Avg SR (%)")
    bars(axes[2], {f"{f}/{m}": {"last": a[m]["last"], "selected": a[m]["selected"]} for f, a in res["select"].items() for m in ("sft", "sambar", "cotrain") if m in a},
         "(iv) phase 1 s3: last vs selected checkpoint (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("step", choices=["narrow", "table", "mechanism", "screen", "seq", "seq-table", "seq-mechanism", "seq-summary", "ramp", "ramp-table",
                                         "narrow30", "narrow30-table", "select", "fifth"])
    ap.add_argument("--family", default="mlp-flow", help="screen / seq / seq-table: the family (phase 2)")
    ap.add_argument("--shard", default="0/1", help="screen: i/n, this process screens every n-th candidate")
    ap.add_argument("--sequences", default="D,E", help="seq: report sequences")
    ap.add_argument("--root", type=Path, default=Path("out/round4"))
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--schedules", default=",".join(SCHEDULES))
    ap.add_argument("--methods", default="pretrained,sft,sambar,cotrain")
    ap.add_argument("--runs", default=",".join(map(str, RUNS)))
    a = ap.parse_args(argv)
    a.methods_given = "--methods" in (argv if argv is not None else sys.argv)
    if a.step == "seq-summary":
        seq_summary()
        return
    if a.step == "fifth":
        fifth_summary()
        return
    if a.step == "ramp-table":
        ramp_table(a.family, a.root)
        return
    if a.step in ("narrow30", "narrow30-table"):
        n30 = Narrow30(a.family, a.root)
        if a.step == "narrow30":
            n30.run(["sft", "sambar", "cotrain"], [int(r) for r in a.runs.split(",")])
        else:
            n30.narrow30_table()
        return
    if a.step == "select":
        Selection(a.root).select(a.families.split(","), [int(r) for r in a.runs.split(",")])
        return
    if a.step in ("screen", "seq", "seq-table", "seq-mechanism", "ramp"):
        sq = Sequences(a.family, a.root)
        if a.step == "ramp":  # (iii), fifth note: tune ρ_max on A, then report the selected setting on D, E
            sq.tune(["sambar", *RAMP_LABELS])
            sq.report([sq.select()], a.sequences.split(","), [int(r) for r in a.runs.split(",")])
        elif a.step == "screen":
            i, k = (int(x) for x in a.shard.split("/"))
            sq.screen(i, k)
        elif a.step == "seq":
            methods = [m for m in a.methods.split(",") if m != "pretrained"] if a.methods_given else ["sft", "sambar", "cotrain"]
            sq.report(methods, a.sequences.split(","), [int(r) for r in a.runs.split(",")])
        elif a.step == "seq-table":
            sq.seq_table()
        else:
            sq.seq_mechanism(a.sequences.split(","))
        return
    n = Narrow(a.root)
    if a.step == "narrow":
        n.run(a.families.split(","), a.schedules.split(","), a.methods.split(","), [int(r) for r in a.runs.split(",")])
    elif a.step == "table":
        n.table()
    else:
        mechanism(a.root)


if __name__ == "__main__":
    main()
