"""Paired differences of Weighted Avg SR between methods of one `sambar bench` results.json.

Run s of every method shares its minibatch seed and its evaluation seed (goal layouts), so the
per-run difference A(s) − B(s) removes the layout noise the two share; its Student-t 95% CI is
over runs (``sambar_artifacts.experiments.paper.paired_differences``, which the bench also writes into
results.md against ``sambar``). Prints a markdown table against any reference.

Usage: python benchmarks/paired_diff.py RESULTS_JSON BASE OTHER [OTHER ...]
"""

from __future__ import annotations

import json
import sys

from sambar_artifacts.experiments.paper import paired_differences


def main() -> None:
    path, base, *others = sys.argv[1:]
    results = json.load(open(path))
    table = {m: results["table"][m] for m in [base, *others]}
    paired = paired_differences(table, [*results["pretrain_tasks"], *results["sequence"]], reference=base)
    print(f"| {base} − … | mean ± 95% CI (points) | per run |")
    print("| --- | ---: | --- |")
    for m, d in paired["differences"].items():
        print(f"| {m} | {100 * d['mean']:+.1f} ± {100 * d['ci']:.1f} | {', '.join(f'{100 * x:+.1f}' for x in d['per_run'])} |")


if __name__ == "__main__":
    main()
