"""benchmarks/bench_scale.py runs end to end at a tiny size, so it cannot rot (the figures are in docs/benchmarks-scale.md)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_scale  # noqa: E402


def test_shapes_are_pi05_like_at_the_asked_size():
    for params in (1e8, 1e9, 3.6e9):
        shapes = bench_scale.pi05_shapes(params)
        total = sum(math.prod(s) for s in shapes.values())
        assert abs(total - params) / params < 0.02
        largest = max(shapes, key=lambda k: math.prod(shapes[k]))
        assert largest.endswith("language_model.embed_tokens.weight")  # the 257k-token embedding, as in pi0.5
        assert sum(".layers." in k for k in shapes) > 500  # 18 + 27 + 18 blocks


def test_quick_run_measures_every_command(tmp_path):
    out = tmp_path / "scale.json"
    res = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_scale.py"), "--quick", "--tmp", str(tmp_path), "--json", str(out)],
        capture_output=True, text=True, timeout=2400,  # a busy machine: minutes; idle, about a minute
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    saved = json.loads(out.read_text())
    assert list(saved["rows"]) == list(bench_scale.COMMANDS)
    for name, r in bench_scale.ratios(saved).items():
        assert all(math.isfinite(v) and v >= 0 for v in r.values()), (name, r)
        assert r["x_copy"] > 0 and r["peak_anon_mib"] > 0, name
    # The pull was killed in the middle of a file (part of it on disk); the rerun resumed it with
    # a ranged request, completed and verified (its rows above), and left no partial file.
    rs = saved["resume"]
    assert rs["partial_bytes_left"] > 0
    assert rs["range_requests"] == 1 and rs["orphan_bytes_after_rerun"] == 0, rs
    assert saved["shards"] == 3
    table = bench_scale.render(saved)
    assert all(f"| {name} |" in table for name in bench_scale.COMMANDS)
    assert not list(tmp_path.glob("sambar-bench-scale-*"))  # the work directory is removed


def test_skip_leaves_out_the_merges_and_the_hub_and_the_disk_it_needs(tmp_path):
    w, o = 14_400_000_000, 14_400_000_000  # pi0.5: float32 weights and Ω̄
    full, local = bench_scale.disk_needed(w, o), bench_scale.disk_needed(w, o, frozenset(bench_scale.SKIPPABLE))
    assert full == 3 * (w + o) + w and local == 2 * (w + o)  # the merges: A, B, P's weights, M; init: the source and A
    assert bench_scale.disk_needed(w, o, frozenset({"merges"})) == 3 * (w + o)  # the Hub: A, the server's, the cache
    out = tmp_path / "scale.json"
    res = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_scale.py"), "--quick", "--skip", "merges,hub", "--tmp", str(tmp_path), "--json", str(out)],
        capture_output=True, text=True, timeout=1200,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    saved = json.loads(out.read_text())
    assert list(saved["rows"]) == ["init", "inspect", "verify", "export"] and saved["skipped"] == ["hub", "merges"]
    assert "Not run (`--skip hub,merges`): push" in bench_scale.render(saved)
    bigger = {**saved, "params": 2 * saved["params"], "bundle_bytes": 2 * saved["bundle_bytes"],
              "rows": {k: {**r, "seconds": 3 * r["seconds"]} for k, r in saved["rows"].items() if k != "export"}}
    growth = bench_scale.render_growth([bigger, saved])  # sorted by size; a command one run left out shows –
    assert "(2.0× the bytes of the first)" in growth and "| merge linear |" not in growth
    assert "| init |" in growth and "| 3.0× |" in growth and "| export |" in growth and " → –" in growth
    bad = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_scale.py"), "--quick", "--skip", "hubs"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--skip: unknown group(s) hubs" in bad.stderr
