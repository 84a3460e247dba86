"""LIBERO (the paper's benchmark) as a suite: task catalogue (:mod:`.catalogue`), the backend that
provides ``libero.libero`` (:mod:`.backend`), the env observed in LeRobot's feature names
(:mod:`.env`), the suite (:mod:`.suite`) and the paper's task presets (:mod:`.presets`).

Importing this package needs no simulator; the backend (the ``libero`` extra) is imported when an
env is built or :meth:`LiberoSuite.available` is called.
"""

from __future__ import annotations

from . import catalogue
from .suite import LiberoSuite

__all__ = ["LiberoSuite", "catalogue"]
