"""The pre-registered retention protocol of docs/protocol.md, one subcommand per step.

    draw      pretrain on MT10 and walk the shuffled pool until 9 tasks qualify (sequences A, B, C)
    tune      train candidate settings through sequence A; evaluate on the validation seeds
    report    train methods through sequences B and C for the report runs; evaluate on report seeds
    table     the per-sequence tables and paired differences (markdown + JSON)

Everything is cached under ROOT (default ``out/protocol``): a stage whose bundle exists is not
retrained and an evaluation whose record exists is not rerun, so an interrupted step resumes.
Small outputs (sequences.json, tune.jsonl, report.jsonl, tables) are copied to ``--docs``.

Usage: python benchmarks/retention_protocol.py STEP [--root out/protocol] [--only LABELS] [--sequences B,C] [--runs 0,1,2]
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
from sambar_artifacts.demos import DemoSet, concat_demos
from sambar_artifacts.evaluate import mean_ci
from sambar_artifacts.finetune import TrainConfig, finetune, pretrain
from sambar_artifacts.retention import evaluate_bundle
from sambar_artifacts.sim import cached_demos, demo_generation, get_suite

SUITE = get_suite("metaworld")
PRETRAIN_TASKS = list(SUITE.MT10)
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

# label -> (method, method params, TrainConfig overrides). The estimator follows the method
# (sambar-xf: expected); everything else is FT_CFG.
SETTINGS: dict[str, tuple[str, dict[str, Any], dict[str, Any]]] = {
    "sft": ("sft", {}, {}),
    "sambar": ("sambar", {"rho": 0.02}, {}),
    "cotrain": ("cotrain", {}, {}),
    "sambar-post": ("sambar-post", {"rho": 0.2}, {}),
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

    def evaluate(self, bundle: Bundle, where: Path, tasks: list[str], seeds: list[int], episodes: int, finetune_tasks: list[str]) -> dict[str, Any]:
        where.mkdir(parents=True, exist_ok=True)
        path = where / f"eval-{'-'.join(map(str, seeds))}x{episodes}-{len(tasks)}tasks.json"
        if path.exists():
            return json.loads(path.read_text())
        t0 = time.perf_counter()
        rec = evaluate_bundle(bundle, tasks=tasks, episodes=episodes, seeds=seeds, record=False, finetune_tasks=finetune_tasks)
        rec["seconds"] = round(time.perf_counter() - t0, 1)
        path.write_text(json.dumps(rec))
        return rec

    def sequences(self) -> dict[str, list[str]]:
        return json.loads((self.root / "sequences.json").read_text())["sequences"]

    def train(self, label: str, seq_name: str, sequence: list[str], seed: int) -> list[Path]:
        """Train a setting through a sequence (stages cached); the stage bundle paths."""
        method, params, overrides = SETTINGS[label]
        from sambar_artifacts.methods import METHODS

        estimator = getattr(METHODS[method], "estimator", None) or "empirical"
        parent = self.pretrained(estimator)
        cfg = dataclasses.replace(FT_CFG, seed=seed, estimator=estimator, **overrides)
        base = self.root / "runs" / seq_name / label.replace(" ", "_").replace("=", "") / f"seed{seed}"
        paths = []
        for i, task in enumerate(sequence):
            out = base / f"{i + 1}-{task}"
            if not out.exists():
                replay = None
                if METHODS[method].needs_replay:
                    replay = concat_demos([self.demos(t) for t in [*PRETRAIN_TASKS, *sequence[:i]]])
                t0 = time.perf_counter()
                finetune(parent, self.demos(task), task=task, out=out, method=method, method_params=params, config=cfg, replay=replay)
                log(f"{seq_name} {label} seed {seed} stage {i + 1} ({task}) trained in {time.perf_counter() - t0:.0f} s")
            parent = Bundle.load(out)
            paths.append(out)
        return paths

    def copy(self, name: str) -> None:
        src = self.root / name
        if src.exists():
            shutil.copyfile(src, self.docs / name)

    # ------------------------------------------------------------------ steps
    def draw(self) -> None:
        """Walk the shuffled pool (docs/protocol.md §2) until 9 tasks qualify."""
        pre = self.pretrained("empirical")
        pool = sorted(set(SUITE.TASKS) - set(PRETRAIN_TASKS) - PREVIOUSLY_TUNED)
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

    def _report_row(self, seq_name, label, run, seq, rec, seconds) -> dict[str, Any]:
        return {"sequence_name": seq_name, "sequence": seq, "label": label, "setting": SETTINGS.get(label), "run": run,
                "eval_seed": run, "episodes": REPORT_EPISODES, "pretrain_sr": rec["metrics"]["pretrain_sr"]["mean"],
                "new": {t: rec["per_task"][t]["sr"] for t in seq}, "weighted_avg_sr": rec["metrics"]["weighted_avg_sr"]["mean"],
                "per_task": {t: v["sr"] for t, v in rec["per_task"].items()}, "seconds": round(seconds, 1)}

    def table(self, runs: list[int] | None = None, name: str = "report") -> None:
        rows = [r for r in self._rows("report.jsonl") if runs is None or r["run"] in runs]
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
            tasks = [*PRETRAIN_TASKS, *seq]
            complete = {m: v for m, v in table.items() if len(v["runs"]) == len(table.get("sambar", v)["runs"])}
            paired = paired_differences({m: v for m, v in complete.items() if m != "pretrained"}, tasks, reference="sambar") if "sambar" in complete else None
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
                out_md += ["", "Weighted Avg SR, `sambar` minus each method, paired by run (points, mean ± 95% CI):", "",
                           "| sambar − … | difference | per run |", "| --- | ---: | --- |"]
                for m, d in paired["differences"].items():
                    out_md.append(f"| {m} | {100 * d['mean']:+.1f} ± {100 * d['ci']:.1f} | {', '.join(f'{100 * x:+.1f}' for x in d['per_run'])} |")
            out_md.append("")
        (self.docs / f"{name}.md").write_text("\n".join(out_md))
        (self.docs / f"{name}.json").write_text(json.dumps(out_json, indent=2))
        print("\n".join(out_md))

    # ------------------------------------------------------------------ jsonl
    def _rows(self, name: str) -> list[dict[str, Any]]:
        p = self.root / name
        return [json.loads(line) for line in p.read_text().splitlines()] if p.exists() else []

    def _done(self, name: str) -> set[str]:
        return {r["label"] for r in self._rows(name)}

    def _append(self, name: str, row: dict[str, Any]) -> None:
        with open(self.root / name, "a") as f:
            f.write(json.dumps(row) + "\n")
        self.copy(name)


def _fmt(m: dict[str, Any]) -> str:
    ci = f" ± {100 * m['ci']:.1f}" if m.get("ci") is not None else ""
    return f"{100 * m['mean']:.1f}{ci}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("step", choices=["draw", "tune", "select", "report", "table"])
    ap.add_argument("--root", type=Path, default=Path("out/protocol"))
    ap.add_argument("--docs", type=Path, default=Path("docs/results/protocol"))
    ap.add_argument("--only", default="", help="comma-separated setting labels")
    ap.add_argument("--sequences", default="B,C")
    ap.add_argument("--runs", default=",".join(map(str, REPORT_RUNS)))
    ap.add_argument("--name", default="report", help="table: output name (report.md / .json)")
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
    elif args.step == "report":
        p.report(labels, [s.strip() for s in args.sequences.split(",")], [int(r) for r in args.runs.split(",")])
    else:
        runs = [int(r) for r in args.runs.split(",")] if args.runs_given else None
        p.table(runs, args.name)


if __name__ == "__main__":
    main()
