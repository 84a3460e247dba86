"""How much of Ω̄ the pretraining tasks still hold after each stage (docs/results.md).

Ω̄ᵢ = ((m+i−1) Ω̄ᵢ₋₁ + Ωᵢ)/(m+i) (eq. 11), so the pretraining tasks' share of Ω̄ᵢ's total mass is
m·ΣΩ̄₀ / ((m+i)·ΣΩ̄ᵢ). Reads the stage bundles of a `sambar bench` folder (and, with
``--sweep LABEL``, those of a `bench_sweep.py --sequential` setting) and prints JSON.

Usage: python benchmarks/importance_mass.py BENCH_DIR [--method sambar [sambar-post ...]] [--seed 0] [--sweep LABEL ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sambar_artifacts.bench import Bench, BenchConfig
from sambar_artifacts.bundle import Bundle


def total(bundle: Bundle) -> float:
    return sum(bundle.importance[k].double().sum().item() for k in bundle.importance)


def shares(pre: Bundle, stages: list[Bundle]) -> list[dict[str, float]]:
    m, t0 = pre.task_count.total, total(pre)
    out = []
    for b in stages:
        ti = total(b)
        out.append({"stage_task": b.tasks[-1]["name"], "mass_vs_pretrained": ti / t0,
                    "pretrain_share": m * t0 / (b.task_count.total * ti)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--method", nargs="+", default=["sambar"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sweep", nargs="*", default=[])
    args = ap.parse_args()
    bench = Bench(args.out, BenchConfig(methods=tuple(args.method)))
    pre = bench.pretrained()
    res = {f"{m} (bench, seed {args.seed})": shares(pre, [Bundle.load(bench.stage_dir(m, i, args.seed) / "bundle")
                                                        for i in range(len(bench.sequence))]) for m in args.method}
    for label in args.sweep:
        root = args.out / "sweep-sequential" / label.replace(" ", "_").replace("=", "")
        res[label] = shares(pre, [Bundle.load(root / f"{i + 1}-{t}") for i, t in enumerate(bench.sequence)])
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
