"""Simulator suites, looked up by name (``get_suite("metaworld")``).

Suites are imported lazily: their simulator dependencies (MuJoCo, Meta-World) are the optional
``sim`` extra, and importing this package must not require them.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from ..errors import SambarError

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
