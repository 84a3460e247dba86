"""Simulator suites: the contract (:mod:`.base`), the env process pool (:mod:`.pool`), evaluation
(:mod:`.evaluation`) and demo recording (:mod:`.recording`) written once, and the built-in
Meta-World suite (:mod:`.metaworld`).

Suites are imported lazily: their simulator dependencies (MuJoCo, Meta-World) are the optional
``sim`` extra, and importing this package must not require them.
"""

from __future__ import annotations

from .base import SUITES, Env, Suite, get_suite, list_suites
from .evaluation import Rollouts, default_workers, evaluate
from .recording import cached_demos, demo_generation, record_demos

__all__ = [
    "SUITES", "Env", "Rollouts", "Suite", "cached_demos", "default_workers", "demo_generation", "evaluate",
    "get_suite", "list_suites", "record_demos",
]
