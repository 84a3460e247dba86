"""Compatibility module: the retention evaluation moved to :mod:`sambar_artifacts.experiments.retention`; import from there."""

from __future__ import annotations

from .experiments.retention import *  # noqa: F401,F403
from .experiments.retention import __all__  # noqa: F401
