"""Simulator suites, looked up by name (``get_suite("metaworld")``).

Suites are imported lazily: their simulator dependencies (MuJoCo, Meta-World) are the optional
``sim`` extra, and importing this package must not require them.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

from ..errors import SambarError

if TYPE_CHECKING:
    from ..demos import DemoSet

# Suite name -> module. A suite module exposes OBS_DIM, ACT_DIM, INSTRUCTIONS, resolve_tasks,
# check_policy_dims, generate_demos and evaluate (see sambar_artifacts.sim.metaworld).
SUITES: dict[str, str] = {
    "metaworld": "sambar_artifacts.sim.metaworld",
}


def list_suites() -> list[str]:
    """Names accepted by :func:`get_suite`."""
    return list(SUITES)


def get_suite(name: str) -> ModuleType:
    """Return the suite module registered under ``name``.

    Raises:
        SambarError: Unknown suite (listing the known ones).
    """
    key = name.strip().lower().replace("_", "").replace("-", "")
    if key not in SUITES:
        raise SambarError(f"unknown simulator suite {name!r}; available: {', '.join(SUITES)}")
    return importlib.import_module(SUITES[key])


def demo_generation(path: str | Path) -> dict | None:
    """How a demo set was generated (``info.json`` → ``sambar.generation``), or ``None``."""
    info = Path(path) / "meta" / "info.json"
    try:
        gen = json.loads(info.read_text()).get("sambar", {}).get("generation")
    except (OSError, ValueError):
        return None
    return gen if isinstance(gen, dict) else None


def cached_demos(
    suite: str | ModuleType,
    task: str,
    path: str | Path,
    episodes: int,
    seed: int,
    make_progress: Callable[[], Callable[[int, int], None]] | None = None,
) -> DemoSet:
    """A task's scripted-expert demos at ``path``, generated once and reused while task,
    episode count and seed match what the set records.

    ``make_progress`` is called only when demos are generated (so no empty progress bar shows
    for a reused set) and returns the ``progress(kept, episodes)`` callback.

    Raises:
        SambarError: The scripted expert succeeded in no attempt.
    """
    from ..demos import load_demos, write_demos

    path = Path(path)
    gen = demo_generation(path)
    if gen is not None and (gen.get("task"), gen.get("requested"), gen.get("seed")) == (task, episodes, seed):
        return load_demos(path)
    s = get_suite(suite) if isinstance(suite, str) else suite
    eps, stats = s.generate_demos(task, episodes, seed, progress=make_progress() if make_progress else None)
    if not eps:
        raise SambarError(f"{task}: the scripted expert succeeded in none of {stats['attempted']} attempts")
    write_demos(path, eps, overwrite=path.exists(), extra_info={"generation": {k: v for k, v in stats.items() if k != "goals"}})
    return load_demos(path)
