"""Compatibility module: demo sets moved to :mod:`sambar_artifacts.data`; import from there."""

from __future__ import annotations

from .data import *  # noqa: F401,F403
from .data import __all__  # noqa: F401
