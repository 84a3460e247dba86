"""The pre-registered retention protocol of docs/protocol.md, one subcommand per step.

    draw      pretrain on MT10 and walk the shuffled pool until 9 tasks qualify (sequences A, B, C)
    tune      train candidate settings through sequence A; evaluate on the validation seeds
    report    train methods through sequences B and C for the report runs; evaluate on report seeds
    table     the per-sequence tables and paired differences (markdown + JSON)
    regime    issue 16 point 4 (amendment 4): pretrain on MT10 + K more MT50 tasks and/or a wider MLP,
              then train methods through one report sequence; ``regime-table`` tabulates and plots it

Everything is cached under ROOT (default ``out/protocol``): a stage whose bundle exists is not
retrained and an evaluation whose record exists is not rerun, so an interrupted step resumes.
Small outputs (sequences.json, tune.jsonl, report.jsonl, tables) are copied to ``--docs``.

Usage: python benchmarks/retention_protocol.py STEP [--root out/protocol] [--only LABELS] [--sequences B,C] [--runs 0,1,2]
       python benchmarks/retention_protocol.py regime --pretrain-extra K --hidden W [--sequences B] [--only sambar,sft,cotrain]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import random
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from sambar_artifacts.experiments.paper import paired_differences
from sambar_artifacts.bundle import Bundle
from sambar_artifacts.data import DemoSet, concat_demos
from sambar_artifacts.evaluate import mean_ci
from sambar_artifacts.finetune import TrainConfig, finetune, pretrain
from sambar_artifacts.experiments.retention import evaluate_bundle
from sambar_artifacts.sim import cached_demos, demo_generation, get_suite
from sambar_artifacts.sim.metaworld.catalogue import MT10, TASKS as MT50

SUITE = get_suite("metaworld")
PRETRAIN_TASKS = list(MT10)
# Tasks earlier sessions tuned on (docs/results.md): never drawn again.
PREVIOUSLY_TUNED = {"faucet-open-v3", "handle-press-v3", "door-unlock-v3", "plate-slide-v3", "lever-pull-v3", "dial-turn-v3"}
DRAW_SEED = 16
DEMOS, DEMO_SEED = 50, 0
PRE_CFG = TrainConfig(steps=6000, lr=1e-3, batch_size=128, fisher_batches=50, fisher_batch_size=64)
FT_CFG = TrainConfig(steps=3000, lr=1e-4, batch_size=64, fisher_batches=50)
SOLVED_MAX, SCREEN_SEED, SCREEN_EPISODES = 0.3, 100, 10
EXPERT_MIN = 0.95
VALIDATION_SEEDS, VALIDATION_EPISODES = [100, 101], 5
REPORT_RUNS, REPORT_EPISODES = [0, 1, 2], 5
# Amendment 4 (point 4): pretraining steps per pretraining task (PRE_CFG's 6000 over MT10's 10),
# so every arm takes the same number of passes over each task's demos.
REGIME_STEPS_PER_TASK = 600

# label -> (method, method params, TrainConfig overrides). The estimator follows the method
# (sambar-xf: expected); everything else is FT_CFG.
SETTINGS: dict[str, tuple[str, dict[str, Any], dict[str, Any]]] = {
    "sft": ("sft", {}, {}),
    "sambar": ("sambar", {"rho": 0.02}, {}),
    "cotrain": ("cotrain", {}, {}),
    "srw": ("srw", {}, {}),  # Simple Recipe Works (issue 24 item 3): its declared defaults
    "sambar-post": ("sambar-post", {"rho": 0.2}, {}),
    # amendment 5 (iii): the increasing-ρ variant, tuned on A (fifth note)
    "sambar-ramp rho_max=0.2": ("sambar-ramp", {"rho": 0.02, "rho_max": 0.2}, {}),
    "sambar-ramp rho_max=1": ("sambar-ramp", {"rho": 0.02, "rho_max": 1.0}, {}),
    "sambar-xf rho=0.02": ("sambar-xf", {"rho": 0.02}, {}),
    "sambar-xf rho=0.2": ("sambar-xf", {"rho": 0.2}, {}),
    "sambar-xf rho=1": ("sambar-xf", {"rho": 1.0}, {}),
    "sambar-xf rho=5": ("sambar-xf", {"rho": 5.0}, {}),
    "sambar-xf rho=0.02 lr=3e-4": ("sambar-xf", {"rho": 0.02}, {"lr": 3e-4}),
    "sambar-xf rho=0.2 lr=3e-4": ("sambar-xf", {"rho": 0.2}, {"lr": 3e-4}),
    "sambar-xf rho=1 lr=3e-4": ("sambar-xf", {"rho": 1.0}, {"lr": 3e-4}),
    "sambar-xf rho=1 2x": ("sambar-xf", {"rho": 1.0}, {"steps": 6000}),
}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


class Protocol:
    def __init__(self, root: Path, docs: Path):
        self.root, self.docs = root, docs
        root.mkdir(parents=True, exist_ok=True)
        docs.mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ pieces
    def demos(self, task: str) -> DemoSet:
        return cached_demos(SUITE, task, self.root / "demos" / task, DEMOS, DEMO_SEED)

    def pretrained(self, estimator: str = "empirical") -> Bundle:
        """One pretrained bundle per estimator: the same weights (deterministic), Ω̄₀ from that estimator."""
        path = self.root / f"pretrained-{estimator}"
        if not path.exists():
            t0 = time.perf_counter()
            demos = concat_demos([self.demos(t) for t in PRETRAIN_TASKS])
            pretrain(demos, out=path, config=dataclasses.replace(PRE_CFG, estimator=estimator))
            log(f"pretrained ({estimator}) in {time.perf_counter() - t0:.0f} s")
        return Bundle.load(path)

    def evaluate(self, bundle: Bundle, where: Path, tasks: list[str], seeds: list[int], episodes: int, finetune_tasks: list[str],
                 progress: Any = None) -> dict[str, Any]:
        where.mkdir(parents=True, exist_ok=True)
        path = where / f"eval-{'-'.join(map(str, seeds))}x{episodes}-{len(tasks)}tasks.json"
        if path.exists():
            return json.loads(path.read_text())
        t0 = time.perf_counter()
        rec = evaluate_bundle(bundle, tasks=tasks, episodes=episodes, seeds=seeds, record=False, finetune_tasks=finetune_tasks, progress=progress)
        rec["seconds"] = round(time.perf_counter() - t0, 1)
        path.write_text(json.dumps(rec))
        return rec

    def draw_record(self) -> dict[str, Any]:
        """sequences.json of the draw: the cache's, else the committed copy (the draw is deterministic)."""
        path = self.root / "sequences.json"
        if not path.exists() and (self.docs / "sequences.json").exists():
            shutil.copyfile(self.docs / "sequences.json", path)
        return json.loads(path.read_text())

    def sequences(self) -> dict[str, list[str]]:
        return self.draw_record()["sequences"]

    def train(self, label: str, seq_name: str, sequence: list[str], seed: int, *, pretrained: Bundle | None = None,
              pretrain_tasks: list[str] | None = None, root: Path | None = None, bar: Any = None) -> list[Path]:
        """Train a setting through a sequence (stages cached); the stage bundle paths.

        ``pretrained`` / ``pretrain_tasks`` / ``root`` replace the MT10 pretrained bundle, its tasks (what
        co-training replays) and the cache root (the regime arms); ``bar`` is a tqdm bar advanced per stage.
        """
        method, params, overrides = SETTINGS[label]
        from sambar_artifacts.methods import METHODS

        estimator = getattr(METHODS[method], "estimator", None) or "empirical"
        if pretrained is not None and estimator != "empirical":
            raise SystemExit(f"{label}: the regime arms are pretrained with the empirical estimator only")
        parent = pretrained if pretrained is not None else self.pretrained(estimator)
        pre_tasks = pretrain_tasks or PRETRAIN_TASKS
        cfg = dataclasses.replace(FT_CFG, seed=seed, estimator=estimator, **overrides)
        base = (root or self.root) / "runs" / seq_name / label.replace(" ", "_").replace("=", "") / f"seed{seed}"
        paths = []
        for i, task in enumerate(sequence):
            out = base / f"{i + 1}-{task}"
            if not out.exists():
                replay = None
                if METHODS[method].needs_replay:
                    replay = concat_demos([self.demos(t) for t in [*pre_tasks, *sequence[:i]]])
                t0 = time.perf_counter()
                finetune(parent, self.demos(task), task=task, out=out, method=method, method_params=params, config=cfg, replay=replay)
                log(f"{seq_name} {label} seed {seed} stage {i + 1} ({task}) trained in {time.perf_counter() - t0:.0f} s")
            parent = Bundle.load(out)
            paths.append(out)
            if bar is not None:
                bar.update(1)
        return paths

    def copy(self, name: str) -> None:
        src = self.root / name
        if src.exists():
            shutil.copyfile(src, self.docs / name)

    # ------------------------------------------------------------------ steps
    def draw(self) -> None:
        """Walk the shuffled pool (docs/protocol.md §2) until 9 tasks qualify."""
        pre = self.pretrained("empirical")
        pool = sorted(set(MT50) - set(PRETRAIN_TASKS) - PREVIOUSLY_TUNED)
        order = list(pool)
        random.Random(DRAW_SEED).shuffle(order)
        screened, qualified = [], []
        for task in order:
            if len(qualified) == 9:
                break
            rec = self.evaluate(pre, self.root / "screen" / task, [task], [SCREEN_SEED], SCREEN_EPISODES, [task])
            sr = rec["per_task"][task]["sr"]
            row: dict[str, Any] = {"task": task, "pretrained_sr_seed100": sr}
            if sr > SOLVED_MAX:
                row["verdict"] = f"passed over: the pretrained policy solves it ({sr:.0%} > {SOLVED_MAX:.0%})"
            else:
                try:
                    self.demos(task)
                    gen = demo_generation(self.root / "demos" / task) or {}
                except Exception as exc:  # noqa: BLE001 - an expert that never succeeds is a screening outcome
                    gen = {"success_rate": 0.0, "error": str(exc)}
                row["expert_success"] = gen.get("success_rate")
                row["expert_attempted"] = gen.get("attempted")
                if (gen.get("success_rate") or 0.0) >= EXPERT_MIN:
                    row["verdict"] = "qualifies"
                    qualified.append(task)
                else:
                    row["verdict"] = f"passed over: scripted expert {gen.get('success_rate', 0):.0%} < {EXPERT_MIN:.0%}"
            screened.append(row)
            log(f"screen {task}: {row['verdict']}")
            (self.root / "sequences.json").write_text(json.dumps({"rule": "docs/protocol.md §2", "order": order, "screened": screened,
                                                                   "sequences": {"A": qualified[0:3], "B": qualified[3:6], "C": qualified[6:9]}}, indent=2))
        self.copy("sequences.json")

    def tune(self, labels: list[str]) -> None:
        seq = self.sequences()["A"]
        tasks = [*PRETRAIN_TASKS, *seq]
        done = self._done("tune.jsonl")
        for label in labels:
            if label in done:
                continue
            t0 = time.perf_counter()
            paths = self.train(label, "A", seq, 0)
            t1 = time.perf_counter()
            rec = self.evaluate(Bundle.load(paths[-1]), paths[-1].parent / "validation", tasks, VALIDATION_SEEDS, VALIDATION_EPISODES, seq)
            m = rec["metrics"]
            row = {"label": label, "setting": SETTINGS[label], "sequence": seq, "seeds": VALIDATION_SEEDS, "episodes": VALIDATION_EPISODES,
                   "pretrain_sr": m["pretrain_sr"]["mean"], "new": {t: rec["per_task"][t]["sr"] for t in seq},
                   "weighted_avg_sr": m["weighted_avg_sr"]["mean"], "train_s": round(t1 - t0, 1), "eval_s": rec.get("seconds")}
            self._append("tune.jsonl", row)
            log(f"tune {label}: pre {row['pretrain_sr']:.2f} new {row['new']} wavg {row['weighted_avg_sr']:.3f}")

    def select(self) -> str:
        """The variant with the highest validation Weighted Avg SR (docs/protocol.md §7; ties: first tuned)."""
        rows = [r for r in self._rows("tune.jsonl") if SETTINGS[r["label"]][0] not in ("sft", "sambar", "cotrain")]
        best = max(rows, key=lambda r: r["weighted_avg_sr"])
        ref = next((r for r in self._rows("tune.jsonl") if r["label"] == "sambar"), None)
        verdict = {"selected": best["label"], "validation_weighted_avg_sr": best["weighted_avg_sr"],
                   "sambar_validation_weighted_avg_sr": ref["weighted_avg_sr"] if ref else None,
                   "wins": bool(ref and best["weighted_avg_sr"] >= ref["weighted_avg_sr"] + 0.05), "candidates": [r["label"] for r in rows]}
        (self.root / "selection.json").write_text(json.dumps(verdict, indent=2))
        self.copy("selection.json")
        return best["label"]

    def report(self, labels: list[str], seq_names: list[str], runs: list[int]) -> None:
        seqs = self.sequences()
        done = {(r["sequence_name"], r["label"], r["run"]) for r in self._rows("report.jsonl")}
        for seq_name in seq_names:
            seq = seqs[seq_name]
            tasks = [*PRETRAIN_TASKS, *seq]
            for run in runs:
                if (seq_name, "pretrained", run) not in done:
                    rec = self.evaluate(self.pretrained("empirical"), self.root / "runs" / seq_name / "pretrained" / f"seed{run}", tasks, [run], REPORT_EPISODES, seq)
                    self._append("report.jsonl", self._report_row(seq_name, "pretrained", run, seq, rec, 0.0))
                for label in labels:
                    if (seq_name, label, run) in done:
                        continue
                    t0 = time.perf_counter()
                    paths = self.train(label, seq_name, seq, run)
                    rec = self.evaluate(Bundle.load(paths[-1]), paths[-1].parent / "report", tasks, [run], REPORT_EPISODES, seq)
                    row = self._report_row(seq_name, label, run, seq, rec, time.perf_counter() - t0)
                    self._append("report.jsonl", row)
                    log(f"report {seq_name} {label} run {run}: pre {row['pretrain_sr']:.2f} new {row['new']} wavg {row['weighted_avg_sr']:.3f}")

    # ------------------------------------------------------------------ regime (amendment 4)
    def regime_tasks(self, extra: int) -> list[str]:
        """MT10 + the first ``extra`` tasks (``extra`` < 0: all) of the draw's shuffled pool, minus the nine drawn
        tasks, whose scripted expert keeps ≥ 95 % of its demos (the §2 criterion; PREVIOUSLY_TUNED are not in the pool)."""
        draw = self.draw_record()
        drawn = {t for seq in draw["sequences"].values() for t in seq}
        walk, kept = [], []
        for task in draw["order"]:
            if len(kept) == extra:
                break
            if task in drawn:
                continue
            self.demos(task)
            gen = demo_generation(self.root / "demos" / task) or {}
            ok = (gen.get("success_rate") or 0.0) >= EXPERT_MIN
            walk.append({"task": task, "expert_success": gen.get("success_rate"), "expert_attempted": gen.get("attempted"),
                         "verdict": "pretraining task" if ok else f"passed over: scripted expert {gen.get('success_rate', 0):.0%} < {EXPERT_MIN:.0%}"})
            if ok:
                kept.append(task)
            log(f"regime pool {task}: {walk[-1]['verdict']}")
        if 0 <= extra and len(kept) < extra:
            raise SystemExit(f"--pretrain-extra {extra}: only {len(kept)} tasks of the pool qualify")
        (self.root / "regime-tasks.json").write_text(json.dumps({"rule": "docs/protocol.md amendment 4", "extra": extra, "walk": walk,
                                                                 "pretrain_tasks": [*PRETRAIN_TASKS, *kept]}, indent=2))
        self.copy("regime-tasks.json")
        return [*PRETRAIN_TASKS, *kept]

    def regime(self, extra: int, hidden: int, labels: list[str], seq_name: str, runs: list[int]) -> None:
        """Pretrain one arm (MT10 + ``extra`` tasks, MLP width ``hidden``), then train ``labels`` through ``seq_name``."""
        from tqdm import tqdm

        pre_tasks = self.regime_tasks(extra)
        extra = len(pre_tasks) - len(PRETRAIN_TASKS)
        arm = f"k{extra}-h{hidden}"
        root = self.root / "regime" / arm
        seq = self.sequences()[seq_name]
        tasks = [*pre_tasks, *seq]
        done = {(r["arm"], r["label"], r["run"]) for r in self._rows("regime.jsonl")}
        todo = [(run, lab) for run in runs for lab in ["pretrained", *labels] if (arm, lab, run) not in done]
        bar = tqdm(total=1 + len(todo) * 2, desc=f"regime {arm}", unit="unit", mininterval=10, file=sys.stderr)
        path = root / "pretrained-empirical"
        t0 = time.perf_counter()
        if not path.exists():
            for t in seq:
                self.demos(t)
            cfg = dataclasses.replace(PRE_CFG, steps=REGIME_STEPS_PER_TASK * len(pre_tasks))
            pretrain(concat_demos([self.demos(t) for t in pre_tasks]), out=path, policy_config={"hidden": [hidden, hidden]}, config=cfg)
            log(f"regime {arm}: pretrained on {len(pre_tasks)} tasks, {cfg.steps} steps, in {time.perf_counter() - t0:.0f} s")
        pre = Bundle.load(path)
        bar.update(1)
        for run, label in todo:
            t0 = time.perf_counter()
            if label == "pretrained":
                bundle, where = pre, root / "runs" / seq_name / "pretrained" / f"seed{run}"
                bar.update(1)
            else:
                paths = self.train(label, seq_name, seq, run, pretrained=pre, pretrain_tasks=pre_tasks, root=root)
                bundle, where = Bundle.load(paths[-1]), paths[-1].parent / "report"
                bar.update(1)
            rec = self.evaluate(bundle, where, tasks, [run], REPORT_EPISODES, seq)
            bar.update(1)
            row = self._report_row(seq_name, label, run, seq, rec, time.perf_counter() - t0)
            row.update(arm=arm, pretrain_extra=extra, hidden=hidden, pretrain_tasks=pre_tasks, eval_seconds=rec.get("seconds"),
                       mt10_sr=sum(row["per_task"][t] for t in PRETRAIN_TASKS) / len(PRETRAIN_TASKS))
            self._append("regime.jsonl", row)
            log(f"regime {arm} {seq_name} {label} run {run}: pre {row['pretrain_sr']:.2f} mt10 {row['mt10_sr']:.2f} new {row['new']} "
                f"wavg {row['weighted_avg_sr']:.3f} ({row['seconds']:.0f} s, eval {rec.get('seconds')} s)")
        bar.close()

    def _report_row(self, seq_name, label, run, seq, rec, seconds) -> dict[str, Any]:
        return {"sequence_name": seq_name, "sequence": seq, "label": label, "setting": SETTINGS.get(label), "run": run,
                "eval_seed": run, "episodes": REPORT_EPISODES, "pretrain_sr": rec["metrics"]["pretrain_sr"]["mean"],
                "new": {t: rec["per_task"][t]["sr"] for t in seq}, "weighted_avg_sr": rec["metrics"]["weighted_avg_sr"]["mean"],
                "per_task": {t: v["sr"] for t, v in rec["per_task"].items()}, "seconds": round(seconds, 1)}

    def table(self, runs: list[int] | None = None, name: str = "report", rows_name: str = "report.jsonl", reference: str = "sambar") -> None:
        """Per sequence: every label's table and ``reference`` minus each other label, paired by run.
        The tasks are those every row was evaluated on (the report's: MT10 + the sequence)."""
        rows = [r for r in self._rows(rows_name) if runs is None or r["run"] in runs]
        out_md, out_json = [], {}
        for seq_name in sorted({r["sequence_name"] for r in rows}):
            rs = [r for r in rows if r["sequence_name"] == seq_name]
            seq = rs[0]["sequence"]
            labels = list(dict.fromkeys(r["label"] for r in rs))
            table: dict[str, Any] = {}
            for label in labels:
                by_run = {r["run"]: r for r in rs if r["label"] == label}
                table[label] = {
                    "runs": sorted(by_run),
                    "pretrain_sr": mean_ci([by_run[k]["pretrain_sr"] for k in sorted(by_run)]).as_dict(),
                    "tasks": {t: mean_ci([by_run[k]["new"][t] for k in sorted(by_run)]).as_dict() for t in seq},
                    "weighted_avg_sr": mean_ci([by_run[k]["weighted_avg_sr"] for k in sorted(by_run)]).as_dict(),
                    "per_seed": {t: {str(k): by_run[k]["per_task"][t] for k in sorted(by_run)} for t in by_run[next(iter(by_run))]["per_task"]},
                }
            tasks = list(rs[0]["per_task"])
            complete = {m: v for m, v in table.items() if len(v["runs"]) == len(table.get(reference, v)["runs"])}
            paired = paired_differences({m: v for m, v in complete.items() if m != "pretrained"}, tasks, reference=reference) if reference in complete else None
            out_json[seq_name] = {"sequence": seq, "table": table, "paired": paired}
            n = max(len(v["runs"]) for v in table.values())
            out_md += [f"### Sequence {seq_name}: {' → '.join(seq)}", "",
                       f"Success rate in %, mean ± 95% CI over runs (run s: finetuning seed s, evaluation seed s, {REPORT_EPISODES} episodes per task); "
                       f"up to {n} runs; a row with fewer runs says so.", "",
                       "| Method | runs | Pretrain SR | " + " | ".join(seq) + " | Weighted Avg SR |",
                       "| --- | ---: | ---: | " + " | ".join("---:" for _ in seq) + " | ---: |"]
            for label, v in table.items():
                cells = [label, str(len(v["runs"])), _fmt(v["pretrain_sr"]), *[_fmt(v["tasks"][t]) for t in seq], _fmt(v["weighted_avg_sr"])]
                out_md.append("| " + " | ".join(cells) + " |")
            if paired:
                out_md += ["", f"Weighted Avg SR, `{reference}` minus each method, paired by run (points, mean ± 95% CI):", "",
                           f"| {reference} − … | difference | per run |", "| --- | ---: | --- |"]
                for m, d in paired["differences"].items():
                    out_md.append(f"| {m} | {100 * d['mean']:+.1f} ± {100 * d['ci']:.1f} | {', '.join(f'{100 * x:+.1f}' for x in d['per_run'])} |")
            out_md.append("")
        (self.docs / f"{name}.md").write_text("\n".join(out_md))
        (self.docs / f"{name}.json").write_text(json.dumps(out_json, indent=2))
        print("\n".join(out_md))

    def regime_table(self, seq_name: str, runs: list[int], name: str = "regime") -> None:
        """Per-arm tables (round 3's MT10 / width-256 rows of ``seq_name`` as the reference arm), paired
        differences against ``sambar`` on both Weighted Avg SRs, markdown + JSON + PNG."""
        base = [dict(r, arm="k0-h256 (round 3)", mt10_sr=sum(r["per_task"][t] for t in PRETRAIN_TASKS) / len(PRETRAIN_TASKS))
                for r in self._committed_rows("report.jsonl")
                if r["sequence_name"] == seq_name and r["run"] in runs and r["label"] in ("pretrained", "sambar", "sft", "cotrain")]
        rows = base + [r for r in self._rows("regime.jsonl") if r["sequence_name"] == seq_name and r["run"] in runs]
        out_md, out_json = [], {}
        for arm in dict.fromkeys(r["arm"] for r in rows):
            rs = [r for r in rows if r["arm"] == arm]
            seq = rs[0]["sequence"]
            all_tasks = list(rs[0]["per_task"])
            pre_tasks = [t for t in all_tasks if t not in seq]
            table: dict[str, Any] = {}
            for label in dict.fromkeys(r["label"] for r in rs):
                by_run = {r["run"]: r for r in rs if r["label"] == label}
                ks = sorted(by_run)
                w13 = [(10 * by_run[k]["mt10_sr"] + sum(by_run[k]["new"].values())) / 13 for k in ks]
                table[label] = {"runs": ks,
                                "pretrain_sr": mean_ci([by_run[k]["pretrain_sr"] for k in ks]).as_dict(),
                                "mt10_sr": mean_ci([by_run[k]["mt10_sr"] for k in ks]).as_dict(),
                                "tasks": {t: mean_ci([by_run[k]["new"][t] for k in ks]).as_dict() for t in seq},
                                "weighted_avg_sr": mean_ci([by_run[k]["weighted_avg_sr"] for k in ks]).as_dict(),
                                "weighted_avg_sr_13": mean_ci(w13).as_dict(),
                                "per_seed": {t: {str(k): by_run[k]["per_task"][t] for k in ks} for t in all_tasks},
                                "per_run": {"pretrain_sr": [by_run[k]["pretrain_sr"] for k in ks],
                                            "weighted_avg_sr": [by_run[k]["weighted_avg_sr"] for k in ks], "weighted_avg_sr_13": w13},
                                "seconds": [by_run[k].get("seconds") for k in ks]}
            ref_runs = table.get("sambar", {}).get("runs")
            complete = {m: v for m, v in table.items() if m != "pretrained" and v["runs"] == ref_runs}
            paired = paired_differences(complete, all_tasks, reference="sambar") if ref_runs and len(complete) > 1 else None
            paired13 = paired_differences(complete, [*PRETRAIN_TASKS] * 1 + seq, reference="sambar") if paired else None
            out_json[arm] = {"sequence": seq, "pretrain_tasks": pre_tasks, "table": table, "paired": paired, "paired_13": paired13}
            m = len(pre_tasks)
            out_md += [f"#### Arm {arm}: {m} pretraining tasks, sequence {seq_name} ({' → '.join(seq)})", "",
                       "| Method | runs | Pretrain SR (all {m}) | MT10 SR | ".format(m=m) + " | ".join(seq) + f" | Weighted Avg SR ({m + 3} tasks) | Weighted Avg SR (MT10 + 3) |",
                       "| --- | ---: | ---: | ---: | " + " | ".join("---:" for _ in seq) + " | ---: | ---: |"]
            for label, v in table.items():
                cells = [label, str(len(v["runs"])), _fmt(v["pretrain_sr"]), _fmt(v["mt10_sr"]), *[_fmt(v["tasks"][t]) for t in seq],
                         _fmt(v["weighted_avg_sr"]), _fmt(v["weighted_avg_sr_13"])]
                out_md.append("| " + " | ".join(cells) + " |")
            if paired:
                out_md += ["", "`sambar` minus each method, paired by run (points, mean ± 95% CI; per run):", "",
                           f"| sambar − … | Weighted Avg SR ({m + 3} tasks) | per run | Weighted Avg SR (MT10 + 3) | per run |", "| --- | ---: | --- | ---: | --- |"]
                for meth, d in paired["differences"].items():
                    d13 = paired13["differences"][meth]
                    out_md.append(f"| {meth} | {100 * d['mean']:+.1f} ± {100 * d['ci']:.1f} | {', '.join(f'{100 * x:+.1f}' for x in d['per_run'])} | "
                                  f"{100 * d13['mean']:+.1f} ± {100 * d13['ci']:.1f} | {', '.join(f'{100 * x:+.1f}' for x in d13['per_run'])} |")
            out_md.append("")
        (self.docs / f"{name}.md").write_text("\n".join(out_md))
        (self.docs / f"{name}.json").write_text(json.dumps(out_json, indent=2))
        _plot_regime(out_json, self.docs / f"{name}.png")
        print("\n".join(out_md))

    def regime_mass(self, seq_name: str, runs: list[int], label: str = "sambar") -> None:
        """Per arm and stage of ``label``'s runs: the new task's Fisher mass over the mean pretraining task's,
        the pretraining tasks' share of Ω̄ after the stage, and the fraction of entries with w > 0.5
        (w = Ω̄ᵢ₋₁ / (Ω̄ᵢ₋₁ + Ωᵢ + ε), Algorithm 1's anchor weight). Ωᵢ is recovered from the running mean:
        Ωᵢ = (m + i) Ω̄ᵢ − (m + i − 1) Ω̄ᵢ₋₁ (in float64)."""
        import torch

        def omega(b: Bundle) -> torch.Tensor:
            imp = b.importance
            return torch.cat([imp[k].flatten().double() for k in sorted(imp.keys())])

        seq = self.sequences()[seq_name]
        arms = {"k0-h256 (round 3)": self.root}
        arms.update({d.name: d for d in sorted((self.root / "regime").glob("k*-h*")) if d.is_dir()})
        out: dict[str, Any] = {}
        for arm, root in arms.items():
            pre_path = root / "pretrained-empirical"
            if not pre_path.exists():
                continue
            pre = Bundle.load(pre_path)
            m = pre.task_count.pretrain
            bar0 = omega(pre)
            rows = []
            for run in runs:
                base = root / "runs" / seq_name / label / f"seed{run}"
                prev, stages = bar0, []
                for i, task in enumerate(seq):
                    path = base / f"{i + 1}-{task}"
                    if not path.exists():
                        break
                    cur = omega(Bundle.load(path))
                    new = (m + i + 1) * cur - (m + i) * prev
                    w = prev / (prev + new.clamp_min(0) + 1e-8)  # ε = 1e-8, §3
                    stages.append({"stage": i + 1, "task": task, "new_over_mean_pretrain_mass": float(new.sum() / bar0.sum()),
                                   "pretrain_share_of_omega_bar": float(m * bar0.sum() / ((m + i + 1) * cur.sum())),
                                   "fraction_w_above_0.5": float((w > 0.5).double().mean())})
                    prev = cur
                rows.append({"run": run, "stages": stages})
            out[arm] = {"m": m, "params": int(bar0.numel()), "runs": rows}
            log(f"mass {arm}: " + "; ".join(f"run {r['run']}: " + ", ".join(f"{s['new_over_mean_pretrain_mass']:.3g}x/{100 * s['pretrain_share_of_omega_bar']:.2f}%/{100 * s['fraction_w_above_0.5']:.0f}%" for s in r["stages"]) for r in rows))
        (self.docs / "regime-mass.json").write_text(json.dumps(out, indent=2))

    # ------------------------------------------------------------------ jsonl
    def _rows(self, name: str) -> list[dict[str, Any]]:
        p = self.root / name
        return [json.loads(line) for line in p.read_text().splitlines()] if p.exists() else []

    def _committed_rows(self, name: str) -> list[dict[str, Any]]:
        """The rows of the copy under ``docs`` (the committed record), else of the cache's."""
        p = self.docs / name
        return [json.loads(line) for line in p.read_text().splitlines()] if p.exists() else self._rows(name)

    def _done(self, name: str) -> set[str]:
        return {r["label"] for r in self._rows(name)}

    def _append(self, name: str, row: dict[str, Any]) -> None:
        with open(self.root / name, "a") as f:
            f.write(json.dumps(row) + "\n")
        self.copy(name)


def _fmt(m: dict[str, Any]) -> str:
    ci = f" ± {100 * m['ci']:.1f}" if m.get("ci") is not None else ""
    return f"{100 * m['mean']:.1f}{ci}"


def _plot_regime(res: dict[str, Any], out: Path) -> None:
    """Pretrain SR and Weighted Avg SR per method, one group per arm: mean, 95% CI as error bars, runs as dots."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    arms = list(res)
    methods = list(dict.fromkeys(m for a in arms for m in res[a]["table"]))
    fig = Figure(figsize=(11, 3.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 3)
    width = 0.8 / max(1, len(methods))
    for ax, key, title in zip(axes, ("pretrain_sr", "weighted_avg_sr", "weighted_avg_sr_13"),
                              ("Pretrain SR (all pretraining tasks)", "Weighted Avg SR (all tasks)", "Weighted Avg SR (MT10 + 3 new)")):
        for j, meth in enumerate(methods):
            xs, ys, es = [], [], []
            for i, a in enumerate(arms):
                v = res[a]["table"].get(meth)
                if v:
                    xs.append(i + (j - (len(methods) - 1) / 2) * width)
                    ys.append(100 * v[key]["mean"])
                    es.append(100 * (v[key].get("ci") or 0.0))
            bars = ax.bar(xs, ys, width, yerr=es, capsize=2, label=meth, alpha=0.8)
            for x, a in zip(xs, [a for a in arms if meth in res[a]["table"]]):
                pts = res[a]["table"][meth]["per_run"][key]
                ax.scatter([x] * len(pts), [100 * p for p in pts], s=8, color="black", zorder=3)
            del bars
        ax.set_xticks(range(len(arms)), [a.replace(" ", "\n") for a in arms], fontsize=7)
        ax.set_ylim(0, 105)
        ax.set_title(title, fontsize=9)
        ax.set_ylabel("%")
    axes[0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("step", choices=["draw", "tune", "select", "report", "table", "regime", "regime-table", "regime-mass"])
    ap.add_argument("--root", type=Path, default=Path("out/protocol"))
    ap.add_argument("--docs", type=Path, default=Path("docs/results/protocol"))
    ap.add_argument("--only", default="", help="comma-separated setting labels")
    ap.add_argument("--sequences", default="B,C")
    ap.add_argument("--runs", default=",".join(map(str, REPORT_RUNS)))
    ap.add_argument("--name", default=None, help="table / regime-table: output name (default report / regime)")
    ap.add_argument("--pretrain-extra", type=int, default=-1, help="regime: MT50 tasks added to MT10 for pretraining (amendment 4 rule; -1: all that qualify)")
    ap.add_argument("--hidden", type=int, default=256, help="regime: width of both hidden layers of the mlp-gaussian policy")
    args = ap.parse_args(argv)
    args.runs_given = "--runs" in (argv if argv is not None else sys.argv)
    p = Protocol(args.root, args.docs)
    labels = [s.strip() for s in args.only.split(",") if s.strip()] or list(SETTINGS)
    unknown = [lab for lab in labels if lab not in SETTINGS]
    if unknown:
        sys.exit(f"--only: unknown settings {unknown}; known: {list(SETTINGS)}")
    if args.step == "draw":
        p.draw()
    elif args.step == "tune":
        p.tune(labels)
    elif args.step == "select":
        print(p.select())
    elif args.step == "regime":
        if args.only.strip() == "":
            labels = ["sambar", "sft", "cotrain"]
        (seq_name,) = [x.strip() for x in args.sequences.split(",")][:1]
        p.regime(args.pretrain_extra, args.hidden, labels, seq_name, [int(r) for r in args.runs.split(",")])
    elif args.step == "regime-mass":
        p.regime_mass([x.strip() for x in args.sequences.split(",")][0], [int(r) for r in args.runs.split(",")])
    elif args.step == "regime-table":
        p.regime_table([x.strip() for x in args.sequences.split(",")][0], [int(r) for r in args.runs.split(",")], args.name or "regime")
    elif args.step == "report":
        p.report(labels, [s.strip() for s in args.sequences.split(",")], [int(r) for r in args.runs.split(",")])
    else:
        runs = [int(r) for r in args.runs.split(",")] if args.runs_given else None
        p.table(runs, args.name or "report")


if __name__ == "__main__":
    main()
