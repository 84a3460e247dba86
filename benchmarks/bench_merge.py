"""Merge benchmark: peak RSS and throughput of ``sambar merge`` on multi-GB bundles.

Builds a three-bundle lineage of synthetic float32 bundles (P pretrained on 2 tasks; A and B
derived from P with ``Bundle.derive``, each with one new task and Ω̄ by eq. 11), each holding
``--size-gb`` of tensor files (default 2 GB: weights and an importance for every weight, half
each). One weight (and its importance) is much larger than the others, so the memory bound
"peak RSS ≤ 2 × the largest tensor + a constant" is tested where it is tight.

Each measurement runs in a fresh child process, which resets its peak-RSS counter after its
imports (``/proc/self/clear_refs`` = 5) and reports ``VmHWM`` from ``/proc/self/status`` when
done, so the figure is the merge's own peak over the interpreter + torch baseline:

- copy   -- ``shutil.copyfile`` of every file of A (weights + importance + manifest + card) into a
            new directory, then ``fsync`` of each file (a merge's output is fsynced as well).
- METHOD -- ``merge(A, B)`` with METHOD (``--ancestor P``; ``--base P`` for the methods that need
            one; retain merges A alone onto P). The output has the same size as A.

Throughput is the output's bytes per second; the ratio is merge time / copy time. All inputs
were just written, so they are read from the page cache in both cases (the machine has far more
RAM than the 6 GB of inputs); neither number includes a cold disk read.

    python benchmarks/bench_merge.py                    # 2 GB bundles, all methods
    python benchmarks/bench_merge.py --quick            # 256 MB bundles
    python benchmarks/bench_merge.py --write-docs       # also write docs/benchmarks-merge.md
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from _common import cpu_model  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

DOC_PATH = ROOT / "docs" / "benchmarks-merge.md"
MB = 1 << 20
COLS = 1024  # float32 columns per row (4 KiB rows)
N_LAYERS = 24
METHOD_ORDER = ("linear", "fisher", "task-arithmetic", "ties", "retain")


# ---------------------------------------------------------------------------- child side
def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return -1


def child(spec: dict) -> None:
    """Run one measurement and print a JSON line (peak RSS counted from after the imports)."""
    import torch  # noqa: F401  (part of the baseline)

    from sambar_artifacts.merge import MergeConfig, merge

    baseline = _status_kb("VmRSS")
    try:
        Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
        reset = True
    except OSError:
        reset = False
    ru = resource.getrusage(resource.RUSAGE_SELF)
    cpu0 = ru.ru_utime + ru.ru_stime
    t0 = time.perf_counter()
    if spec["kind"] == "copy":
        out = Path(spec["out"])
        out.mkdir()
        for f in sorted(Path(spec["src"]).iterdir()):
            shutil.copyfile(f, out / f.name)
            fd = os.open(out / f.name, os.O_RDONLY)
            os.fsync(fd)
            os.close(fd)
    else:
        cfg = MergeConfig.from_dict(spec["config"])
        merge(cfg, spec["out"])
    seconds = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_SELF)
    cpu = ru.ru_utime + ru.ru_stime - cpu0
    print(json.dumps({"seconds": seconds, "cpu_seconds": cpu, "peak_kb": _status_kb("VmHWM"), "baseline_kb": baseline, "hwm_reset": reset}))


def run_child(spec: dict) -> dict:
    r = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"child {spec['kind']} failed:\n{r.stderr}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------- building bundles
def build_lineage(root: Path, size_gb: float) -> dict:
    """P, A, B of ``size_gb`` each; returns the layout."""
    import torch

    from sambar_artifacts.bundle import Bundle, task_entry
    from sambar_artifacts.tensorio import TensorInfo, TensorSet

    total = int(size_gb * (1 << 30))
    per_set = total // 2  # weights, then an importance of the same size
    big_rows = (per_set // 4) // (COLS * 4)  # the largest tensor: a quarter of the weights
    layer_rows = (per_set - big_rows * COLS * 4) // N_LAYERS // (COLS * 4)
    shapes = {"embed.weight": (big_rows, COLS), "head.bias": (COLS,)}
    shapes.update({f"layers.{i:02d}.weight": (layer_rows, COLS) for i in range(N_LAYERS)})

    class _Shaped(TensorSet):
        """F32 tensors of ``shapes``, each made on demand (never all in memory)."""

        def __iter__(self):
            return iter(sorted(shapes))

        def __len__(self):
            return len(shapes)

        def info(self, name):
            return TensorInfo("F32", shapes[name])

    class Synthetic(_Shaped):
        """Deterministic pseudo-random tensors."""

        def __init__(self, seed: int, positive: bool):
            self.seed, self.positive = seed, positive

        def __getitem__(self, name):
            g = torch.Generator().manual_seed(self.seed * 1000 + sorted(shapes).index(name))
            t = torch.rand(shapes[name], generator=g)
            return t if self.positive else t.sub_(0.5)

    class Eq11(_Shaped):
        """Ω̄ after one more task, eq. (11): (c Ω̄_prior + Ω_new) / (c + 1)."""

        def __init__(self, prior: TensorSet, count: int, new: TensorSet):
            self.prior, self.count, self.new = prior, count, new

        def __getitem__(self, name):
            return self.prior[name].mul_(self.count).add_(self.new[name]).div_(self.count + 1)

    policy = {"family": "generic", "config": {"bench": True}}
    prov = {"granularity": "batch", "batch_size": 32, "num_batches": 8, "loss": "gaussian-nll", "seed": 0}
    t0 = time.perf_counter()
    p = Bundle.create(
        Synthetic(1, False), policy=policy, importance=Synthetic(2, True), provenance=prov,
        tasks=[task_entry("reach", "reach", "pretrain"), task_entry("push", "push", "pretrain")],
    )
    p.save(root / "P")
    for name, seed in (("A", 10), ("B", 20)):
        p.derive(
            operation={"kind": "finetune", "method": "sambar"}, weights=Synthetic(seed, False),
            importance=Eq11(Synthetic(2, True), 2, Synthetic(seed + 1, True)),
            new_tasks=[task_entry(f"task-{name}", name)],
        ).save(root / name)
    largest = max(TensorInfo("F32", s).nbytes for s in shapes.values())
    files = sum(f.stat().st_size for f in (root / "A").iterdir())
    return {"largest": largest, "bundle_bytes": files, "tensors": len(shapes), "build_s": time.perf_counter() - t0}


def configs(root: Path) -> dict[str, dict]:
    a, b, p = str(root / "A"), str(root / "B"), str(root / "P")
    return {
        "linear": {"method": "linear", "inputs": [a, b], "ancestors": [p]},
        "fisher": {"method": "fisher", "inputs": [a, b], "ancestors": [p]},
        "task-arithmetic": {"method": "task-arithmetic", "inputs": [a, b], "base": p, "parameters": {"lambda": 0.5}},
        "ties": {"method": "ties", "inputs": [a, b], "base": p, "parameters": {"density": 0.2}},
        "retain": {"method": "retain", "inputs": [a], "base": p},
    }


# ---------------------------------------------------------------------------- report
def machine() -> str:
    cpu = cpu_model()
    import torch

    return f"{cpu}, {os.cpu_count()} cores, Linux {platform.release()}, Python {platform.python_version()}, torch {torch.__version__}"


def render(results: dict, layout: dict, args: argparse.Namespace) -> str:
    gb = lambda n: n / 1e9  # noqa: E731
    largest = layout["largest"]
    copy = results["copy"]
    lines = [
        "# Merge benchmark",
        "",
        f"Measured with `python benchmarks/bench_merge.py{' --quick' if args.quick else ''}` on "
        f"{_dt.date.today().isoformat()}: {machine()}.",
        "",
        f"Bundles: P, A, B (A and B derived from P), each {gb(layout['bundle_bytes']):.2f} GB of files "
        f"({layout['tensors']} float32 weights and as many float32 importance tensors; the largest tensor is "
        f"{largest / MB:.0f} MiB). A merge of A and B counts P's tasks once, so it reads A's, B's and P's importance "
        "(and, for task-arithmetic, ties and retain, P's weights as the base).",
        "",
        "Peak RSS is the child process's `VmHWM` after resetting it following its imports (interpreter + torch "
        f"baseline ≈ {copy['baseline_kb'] / 1024:.0f} MiB, not included). Throughput is the output's bytes per second; "
        "inputs come from the page cache.",
        "",
        f"The machine is shared: load average {results['load'][0]} at the start and {results['load'][1]} at the end "
        "on 2 cores, so wall times are inflated by other work; CPU time (user + sys of the child) is less affected.",
        "",
        "| run | wall (s) | CPU (s) | throughput (MB/s) | × copy time | peak RSS over baseline (MiB) | peak / largest tensor |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name in ("copy", *[m for m in METHOD_ORDER if m in results]):
        r = results[name]
        peak = r["peak_kb"] * 1024 - r["baseline_kb"] * 1024
        thr = layout["bundle_bytes"] / r["seconds"] / 1e6
        label = "plain copy (`shutil.copyfile` + fsync)" if name == "copy" else f"merge `{name}`"
        lines.append(
            f"| {label} | {r['seconds']:.1f} | {r['cpu_seconds']:.1f} | {thr:.0f} | {r['seconds'] / copy['seconds']:.1f} | {peak / MB:.0f} | {peak / largest:.2f} |"
        )
    worst = max((results[m]["peak_kb"] - results[m]["baseline_kb"]) * 1024 for m in METHOD_ORDER if m in results)
    if not copy["hwm_reset"]:
        lines += ["", "(/proc/self/clear_refs was not writable: the peaks include the baseline.)"]
    lines += [
        "",
        f"Bound: peak RSS ≤ 2 × largest tensor + a constant. Worst merge: {worst / MB:.0f} MiB = "
        f"{worst / largest:.2f} × the largest tensor ({largest / MB:.0f} MiB; 2 × largest = {2 * largest / MB:.0f} MiB)"
        + (
            ", inside the bound with no constant needed."
            if worst <= 2 * largest
            else f", so the constant part is {(worst - 2 * largest) / MB:.0f} MiB."
        ),
        "",
        "Where the memory goes: the output tensor being computed (float32 here), the previous tensor that "
        "`Bundle.save` is still writing and hashing when it asks for the next one, and a few row chunks per input "
        "(2 Mi elements, 8 MiB per buffer; TIES holds about ten). Freed chunk buffers are handed back to the OS "
        "after each tensor (`malloc_trim`): glibc otherwise keeps them on its heap once it has seen blocks of that "
        "size freed, which added 100-250 MiB with 16 MiB chunks. `Bundle.create` checks the merged Ω̄ values one "
        "tensor at a time (`aminmax`, no temporaries), so it stays under the same bound.",
        "",
        "Inputs are read through `safe_open`, opened for each chunk: a kept-open `safe_open` maps the file, and "
        "every page a read touched stays in the process's RSS until the handle closes (a 2 GB input read through "
        "one handle shows as 2 GB of RSS).",
        "",
        "Why a merge is slower than a copy: it reads 2–3 inputs per output byte, computes in float32, and "
        "the merged Ω̄ is computed once, its values (NaN, negative) checked tensor by tensor as `Bundle.save` writes them. "
        "`ties` makes two counting passes over "
        "each task vector to find its exact top-k threshold; `fisher` one pass over the importances for their scale.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size-gb", type=float, default=2.0, help="tensor bytes per bundle (weights + importance)")
    ap.add_argument("--quick", action="store_true", help="256 MB bundles")
    ap.add_argument("--methods", default=",".join(METHOD_ORDER))
    ap.add_argument("--tmp", default=None, help="parent directory for the bundles (default: system temp)")
    ap.add_argument("--write-docs", action="store_true", help=f"write {DOC_PATH.relative_to(ROOT)}")
    ap.add_argument("--from-results", help="re-render the report from the JSON line a run printed last")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(json.loads(args.child))
        return
    if args.from_results:
        saved = json.loads(Path(args.from_results).read_text())
        args.quick = saved.get("quick", False)
        text = render(saved["results"], saved["layout"], args)
        print(text)
        if args.write_docs:
            DOC_PATH.write_text(text)
            print(f"wrote {DOC_PATH}")
        return
    size = 0.25 if args.quick else args.size_gb
    methods = [m for m in args.methods.split(",") if m]
    with tempfile.TemporaryDirectory(prefix="sambar-bench-merge-", dir=args.tmp) as tmp:
        root = Path(tmp)
        print(f"building P, A, B of {size:g} GB each under {root} ...", flush=True)
        layout = build_lineage(root, size)
        print(f"  built in {layout['build_s']:.0f} s; largest tensor {layout['largest'] / MB:.0f} MiB", flush=True)
        results: dict = {}
        load0 = " ".join(f"{x:.1f}" for x in os.getloadavg())
        results["copy"] = run_child({"kind": "copy", "src": str(root / "A"), "out": str(root / "copy")})
        shutil.rmtree(root / "copy")
        print(f"  copy: {results['copy']['seconds']:.1f} s", flush=True)
        cfgs = configs(root)
        for m in methods:
            out = root / f"merged-{m}"
            results[m] = run_child({"kind": "merge", "config": cfgs[m], "out": str(out)})
            r = results[m]
            print(f"  {m}: {r['seconds']:.1f} s, peak {(r['peak_kb'] - r['baseline_kb']) / 1024:.0f} MiB over baseline", flush=True)
            shutil.rmtree(out)
        results["load"] = (load0, " ".join(f"{x:.1f}" for x in os.getloadavg()))
    text = render(results, layout, args)
    print()
    print(text)
    if args.write_docs:
        DOC_PATH.parent.mkdir(exist_ok=True)
        DOC_PATH.write_text(text)
        print(f"wrote {DOC_PATH}")
    print(json.dumps({"layout": layout, "results": results, "quick": args.quick}))


if __name__ == "__main__":
    main()
