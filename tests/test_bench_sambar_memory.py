"""benchmarks/bench_sambar_memory.py runs end to end at a small size, so it cannot rot (figures: docs/benchmarks-sambar.md)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_sambar_memory as bench  # noqa: E402


def test_a_small_run_measures_what_sambar_adds(tmp_path):
    out = tmp_path / "mem.json"
    # 2 layers of 2048² (8.4M parameters): SAMBAR's fp32 state is 100 MB, bf16 67 MB, well above the
    # RSS noise of a step (±20 MB measured; at 2M parameters the noise hid bf16's 8 MB saving).
    n = 1e7
    r = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_sambar_memory.py"), "--sizes", str(n), "--width", "2048",
         "--drift-steps", "20", "--drift-width", "128", "--drift-layers", "2", "--json", str(out)],
        capture_output=True, text=True, timeout=2400,  # three fresh processes importing torch: seconds each when idle, minutes at load 14
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads(out.read_text())
    rows = {row["case"]: row for row in res["rows"]}
    assert set(rows) == set(bench.CASES)
    params = rows["adamw"]["n_params"]
    peak = {c: rows[c]["step_peak_bytes"] for c in bench.CASES}
    assert all(rows[c]["hwm_reset"] for c in bench.CASES)
    assert peak["adamw"] > 16 * params * 0.9, (params, peak)  # θ, grad, m and v are resident during the step
    assert peak["sambar-fp32"] > peak["adamw"] + 0.5 * 12 * params, (params, peak)  # u, θ*, q: 12 B per parameter
    # bf16's saving (4 B per parameter, 34 MB here) is within a step's RSS noise of ±20 MB, so the
    # RSS peaks only bound it loosely; the state's own bytes say it exactly (below).
    assert peak["sambar-bf16"] < peak["sambar-fp32"] + 20e6, (params, peak)
    z = res["z"]
    assert 0.2 * z["lr"] < z["step_abs_mean"] < 2 * z["lr"], z  # Adam's step is about lr per coordinate
    fp32, exact, bound = z["fp32 θ*"], z["bf16-representable θ*"], z["w = 1 (no importance, z = θ*)"]
    # Round to nearest bf16 (8 significant bits) is off by at most 2⁻⁸ of the value; z = θ* shows all of it.
    assert 0 < bound["max"] <= 2**-8 * z["theta_abs_max"] * (1 + 1e-6), z
    assert fp32["max"] <= 2**-8 * (z["theta_abs_max"] + z["drift_abs_max"]), z
    assert exact["max"] < fp32["max"], z  # θ* already bf16: only q's rounding is left
    text = bench.render(res)
    assert all(f"| {c} |" in text for c in bench.CASES) and "Extrapolated" in text


def test_bf16_state_holds_theta_star_and_q_in_half_the_bytes():
    import torch

    from sambar_artifacts.sambar import Sambar

    model = torch.nn.Linear(300, 200)
    anchor = {k: p.detach().clone() for k, p in model.named_parameters()}
    imp = {k: torch.rand_like(p) for k, p in model.named_parameters()}
    n = sum(p.numel() for p in model.parameters())

    def state_bytes(dtype: torch.dtype) -> int:
        s = Sambar(model, anchor, imp, imp, state_dtype=dtype)
        return sum(t.numel() * t.element_size() for t in s.state_dict()["tensors"].values())

    assert state_bytes(torch.float32) == 12 * n  # u, θ*, q
    assert state_bytes(torch.bfloat16) == 8 * n  # u fp32; θ* and q bf16
