"""What a result was computed on, and the setting that makes CPU results travel between x86 machines.

Numbers move with the CPU: torch picks vectorized kernels (AVX2 or AVX-512) and MKL its code
path at run time, and a different path rounds differently, which a rollout of 500 steps turns
into different successes. :data:`PORTABLE_CPU_ENV` pins both to the AVX2 path (torch's
``ATEN_CPU_CAPABILITY``, MKL's conditional numerical reproducibility ``MKL_CBWR``, oneDNN's ISA
cap), so any x86 machine with AVX2 runs the same kernels; it must be in the environment before
torch is imported. Measured on an AVX2-only machine: a no-op there (the same bits, the same
speed within noise; docs/results.md, round 4). :func:`record` is written into every result file.
"""

from __future__ import annotations

import os
import platform
import re
from typing import Any

PORTABLE_CPU_ENV = {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AVX2,STRICT", "ONEDNN_MAX_CPU_ISA": "AVX2"}
_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _cpu() -> tuple[str, list[str]]:
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            text = fh.read(1 << 20)
    except OSError:
        return platform.processor() or platform.machine(), []
    model = re.search(r"^model name\s*:\s*(.+)$", text, re.M)
    flags = re.search(r"^flags\s*:\s*(.+)$", text, re.M)
    have = set(flags.group(1).split()) if flags else set()
    isa = [f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "amx_tile") if f in have]
    return (model.group(1).strip() if model else platform.machine()), isa


def record() -> dict[str, Any]:
    """CPU model and ISA, torch version and the kernels it dispatches to, BLAS, threads, the pinning env."""
    import torch

    model, isa = _cpu()
    config = torch.__config__.show()
    blas = re.search(r"BLAS_INFO=(\w+)", config)
    mkl = re.search(r"Math Kernel Library Version ([\w.\-]+)", config)
    return {
        "cpu": model,
        "isa": isa,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "blas": (blas.group(1) if blas else "unknown") + (f" {mkl.group(1)}" if mkl else ""),
        "torch_threads": torch.get_num_threads(),
        "env": {k: os.environ[k] for k in (*PORTABLE_CPU_ENV, *_THREAD_VARS) if k in os.environ},
        "portable_cpu_env": all(os.environ.get(k) == v for k, v in PORTABLE_CPU_ENV.items()),
        "python": platform.python_version(),
    }


__all__ = ["PORTABLE_CPU_ENV", "record"]
