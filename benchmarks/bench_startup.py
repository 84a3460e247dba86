"""CLI start-up: `sambar --version` and `sambar inspect` against importing safetensors, typer and rich.

Target (issue 11): each at most 2x the time of `python -c "import safetensors, typer, rich"`
(issue 28: `inspect` at most 1.5x),
the floor any Typer CLI that reads safetensors headers pays. The three commands run interleaved,
round after round, in fresh processes, so machine noise hits them alike; each figure is the
ratio of two timings of the same round, reported as min and median over rounds.

    python benchmarks/bench_startup.py                 # 15 rounds
    python benchmarks/bench_startup.py --write-docs    # also update docs/benchmarks-startup.md
    python benchmarks/bench_startup.py --before out/before   # also `inspect` of an older tree, same rounds

``--before DIR``: DIR holds an older checkout's packages under their import names
(``sambar_artifacts/``, ``sambar_cli/`` = ``cli/``, ``sambar_spec/`` = ``spec/``), put first on
PYTHONPATH; its ``inspect`` runs in the same rounds, so before and after share the load.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import cpu_model  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "benchmarks-startup.md"


def _bundle(where: Path) -> Path:
    code = (
        "import torch, sys; from sambar_artifacts.bundle import Bundle, TaskCount, task_entry\n"
        "sd = {f'l{i}.weight': torch.randn(256, 256) for i in range(8)}\n"
        "Bundle.create(sd, policy={'family': 'mlp-gaussian', 'config': {}}, importance={k: v.abs() for k, v in sd.items()},"
        " provenance={'granularity': 'batch', 'batch_size': 8, 'num_batches': 2, 'loss': 'nll', 'seed': 0},"
        " tasks=[task_entry('reach', 'reach', 'pretrain')], task_count=TaskCount(1, 0)).save(sys.argv[1])\n"
    )
    path = where / "bundle"
    subprocess.run([sys.executable, "-c", code, str(path)], check=True)
    return path


CPU: dict[str, list[float]] = {}  # user + system seconds of each run, by command


def _time(cmd: list[str], env: dict | None = None, key: str | None = None) -> float:
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    wall = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    if key is not None:  # CPU time: what a busy machine's scheduler does not stretch
        CPU.setdefault(key, []).append(ru.ru_utime - ru0.ru_utime + ru.ru_stime - ru0.ru_stime)
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--write-docs", action="store_true")
    ap.add_argument("--before", type=Path, default=None, help="an older tree's packages (see above): its inspect is timed too")
    args = ap.parse_args()
    sambar = [sys.executable, "-m", "sambar_cli"]
    with tempfile.TemporaryDirectory() as tmp:
        bundle = _bundle(Path(tmp))
        cmds = {
            "floor": [sys.executable, "-c", "import safetensors, typer, rich"],
            "version": [*sambar, "--version"],
            "inspect": [*sambar, "inspect", str(bundle)],
        }
        envs: dict[str, dict | None] = {k: None for k in cmds}
        if args.before is not None:
            cmds["inspect-before"] = cmds["inspect"]
            envs["inspect-before"] = {**os.environ, "PYTHONPATH": os.pathsep.join([str(args.before.resolve()), os.environ.get("PYTHONPATH", "")])}
        # Byte-compile the trees timed, as pip does when it installs a wheel: with
        # PYTHONDONTWRITEBYTECODE set (as on this project's CI machine) a checkout would otherwise
        # compile every module from source on every run (bundle.py alone: 19 ms).
        import compileall

        for tree in [ROOT / "sambar_artifacts", ROOT / "cli", ROOT / "spec", *([args.before] if args.before else [])]:
            compileall.compile_dir(str(tree), quiet=1)
        for k, cmd in cmds.items():  # warm the page cache
            _time(cmd, envs[k])
        rows: dict[str, list[float]] = {k: [] for k in cmds}
        for _ in range(args.rounds):
            for k, cmd in cmds.items():
                rows[k].append(_time(cmd, envs[k], k))
    load = os.getloadavg()
    lines = [
        f"{args.rounds} interleaved rounds, fresh processes; CPU: {cpu_model()}; load average {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f}.",
        "",
        "| command | median s | ratio to floor (min / median over rounds) | median CPU s | CPU ratio to floor (median) | target |",
        "| --- | --- | --- | --- | --- | --- |",
        f"| `python -c \"import safetensors, typer, rich\"` (floor) | {statistics.median(rows['floor']):.3f} | 1 | {statistics.median(CPU['floor']):.3f} | 1 | |",
    ]
    labels = {"version": "`sambar --version`", "inspect": "`sambar inspect BUNDLE`", "inspect-before": f"`sambar inspect BUNDLE`, the tree in {args.before}"}
    targets = {"version": "≤ 2", "inspect": "≤ 1.5 (issue 28)", "inspect-before": "≤ 1.5 (issue 28)"}
    for k in (k for k in labels if k in rows):
        ratios = [a / b for a, b in zip(rows[k], rows["floor"])]
        cpu = statistics.median(a / b for a, b in zip(CPU[k], CPU["floor"]))
        lines.append(f"| {labels[k]} | {statistics.median(rows[k]):.3f} | {min(ratios):.2f} / {statistics.median(ratios):.2f} | {statistics.median(CPU[k]):.3f} | {cpu:.2f} | {targets[k]} |")
    text = "\n".join(lines)
    print(text)
    if args.write_docs:
        DOC.write_text("# CLI start-up\n\nMeasured by `benchmarks/bench_startup.py` (see its docstring for the method).\n\n" + text + "\n")


if __name__ == "__main__":
    main()
