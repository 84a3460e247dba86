"""How the bundle checks scale with the ledger: load (the cheap checks) and verify of a bundle
whose ledger holds m tasks, and init's task-list read, for m and 4m tasks.

Linear checks take about 4x as long for 4x the tasks; a quadratic one (``names.count`` per name,
issue 27) takes 16x. Run: ``python benchmarks/bench_ledger.py [m]`` (default 10000).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sambar_artifacts.bundle import Bundle, TaskCount, read_task_list, task_entry  # noqa: E402
from tests.factories import tiny_importance, tiny_state_dict  # noqa: E402


def _bundle(root: Path, m: int) -> Path:
    sd = tiny_state_dict()
    tasks = [task_entry(f"task-{i}", f"do task {i}", "pretrain", added_at="2026-01-01T00:00:00Z") for i in range(m)]
    b = Bundle.create(sd, policy={"family": "generic", "config": {}}, importance=tiny_importance(sd), tasks=tasks,
                      task_count=TaskCount(m, 0))
    return b.save(root / f"b{m}")


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(m: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        rows = {}
        for n in (m, 4 * m):
            path = _bundle(root, n)
            tl = root / f"tasks{n}.json"
            tl.write_text(json.dumps([f"task-{i}" for i in range(n)]))
            rows[n] = {
                "load": _time(lambda: Bundle.load(path)),
                "verify": _time(lambda: Bundle.load(path, check=False).verify()),
                "task list": _time(lambda: read_task_list(tl)),
            }
        print(f"ledger checks, {m} vs {4 * m} tasks (linear: ~4x, quadratic: ~16x)")
        for key in rows[m]:
            a, b = rows[m][key], rows[4 * m][key]
            print(f"  {key:10s} {a:7.2f} s  {b:7.2f} s  ratio {b / a:5.1f}x")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 10000)
