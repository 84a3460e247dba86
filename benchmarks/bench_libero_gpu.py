"""GPU check: evaluate a LIBERO-finetuned LeRobot checkpoint in the LIBERO suite; env-steps/s and SR.

Needs, on the machine that runs it:

* a bundle whose policy reads LIBERO's features (``observation.images.image``,
  ``observation.images.image2``, ``observation.state`` 8-D, ``action`` 7-D) **with weights present**,
  e.g. ``lerobot/pi05_libero_finetuned`` wrapped by the ``lerobot`` policy family
  (``sambar import lerobot/pi05_libero_finetuned --family lerobot`` where the Hub is reachable,
  then copy the bundle over) — pass it as ``--bundle`` or ``$SAMBAR_LIBERO_BUNDLE``;
* a LIBERO backend (the ``libero`` extra, offline; or hf-libero with its assets);
* rendering: ``MUJOCO_GL=egl`` (set here unless already set).

Whatever is missing, it prints ``SKIP: <why>`` and exits 0, so it can run anywhere.

    python benchmarks/bench_libero_gpu.py --bundle B --tasks libero_goal --seeds 5 --episodes 10
    python benchmarks/bench_libero_gpu.py --bundle B --tasks libero_goal:9 --seeds 1 --episodes 2 --out r.json

It reports per-task SR, the Weighted Avg SR ± 95% CI, env-steps/s of the whole rollout loop,
the time spent in the policy vs. in the env workers, the backend that ran, and the GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def skip(why: str) -> None:
    print(f"SKIP: {why}")
    sys.exit(0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path, default=os.environ.get("SAMBAR_LIBERO_BUNDLE"), help="bundle with weights")
    ap.add_argument("--tasks", default="libero_goal", help="LIBERO task spec (suite, names, SUITE:INDEX)")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--workers", type=int, default=None, help="env worker processes (default: all cores)")
    ap.add_argument("--out", type=Path, default=None, help="write the record as JSON here")
    args = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")

    if args.bundle is None:
        skip("no bundle given (--bundle or $SAMBAR_LIBERO_BUNDLE): a LIBERO-finetuned LeRobot checkpoint cannot be downloaded here")
    from sambar_artifacts.bundle import Bundle
    from sambar_artifacts.errors import SambarError
    from sambar_artifacts.retention import evaluate_bundle
    from sambar_artifacts.sim import get_suite

    try:
        bundle = Bundle.load(args.bundle)
    except SambarError as exc:
        skip(f"cannot load the bundle: {exc}")
    if not bundle.has_weights:
        skip(f"{args.bundle}: the bundle's weights are not present (importance-only or pinned to a base that is not attached)")
    try:
        get_suite("libero").available(render=True)
    except SambarError as exc:
        skip(str(exc))
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    if gpu is None:
        print("note: no CUDA device; the policy runs on the CPU", file=sys.stderr)
    t0 = time.perf_counter()
    rec = evaluate_bundle(bundle, suite="libero", tasks=args.tasks, episodes=args.episodes, seeds=args.seeds,
                          workers=args.workers, record=False)
    wall = time.perf_counter() - t0
    roll = rec.get("rollout", {})
    m = rec["metrics"]
    print(f"{'task':<70} SR %")
    for name, v in rec["per_task"].items():
        print(f"{name:<70} {100 * v['sr']:5.1f}")
    wavg = m.get("weighted_avg_sr") or {}
    print(f"Weighted Avg SR {100 * wavg.get('mean', 0):.1f} ± {100 * (wavg.get('ci') or 0):.1f}")
    print(f"env steps {roll.get('steps')} in {roll.get('seconds')} s: {roll.get('steps_per_second')} env-steps/s "
          f"(policy {roll.get('policy_seconds')} s; workers {roll.get('worker_seconds')}); wall {wall:.1f} s")
    print(f"backend {rec['extra'].get('suite_info')}; gpu {gpu}")
    if args.out is not None:
        args.out.write_text(json.dumps({"evaluation": rec, "gpu": gpu, "wall_seconds": round(wall, 1)}, indent=2))


if __name__ == "__main__":
    main()
