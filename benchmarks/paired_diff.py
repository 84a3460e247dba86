"""Paired differences of Weighted Avg SR between methods of one `sambar bench` results.json.

Run s of every method shares its minibatch seed and its evaluation seed (goal layouts), so the
per-run difference A(s) − B(s) removes the layout noise the two share; its Student-t 95% CI is
over runs. Prints a markdown table (docs/results.md).

Usage: python benchmarks/paired_diff.py RESULTS_JSON BASE OTHER [OTHER ...]
"""

from __future__ import annotations

import json
import sys

from sambar_artifacts.evaluate import mean_ci


def weighted(results: dict, method: str) -> dict[str, float]:
    tasks = [*results["pretrain_tasks"], *results["sequence"]]
    per_seed = results["table"][method]["per_seed"]
    return {s: sum(per_seed[t][s] for t in tasks) / len(tasks) for s in per_seed[tasks[0]]}


def main() -> None:
    path, base, *others = sys.argv[1:]
    results = json.load(open(path))
    a = weighted(results, base)
    print(f"| {base} − … | mean ± 95% CI (points) | per run |")
    print("| --- | ---: | --- |")
    for m in others:
        b = weighted(results, m)
        d = [a[s] - b[s] for s in a]
        c = mean_ci(d)
        print(f"| {m} | {100 * c.mean:+.1f} ± {100 * c.ci:.1f} | {', '.join(f'{100 * x:+.1f}' for x in d)} |")


if __name__ == "__main__":
    main()
