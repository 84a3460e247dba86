"""Demonstration sets in the LeRobotDataset v3 layout: every feature (state, action, images).

* :mod:`.layout` — file paths and feature keys of the layout;
* :mod:`.demoset` — :class:`Episode`, :class:`DemoSet` (columns, episode-aware ``window``), ``concat_demos``;
* :mod:`.write` / :mod:`.read` — ``write_demos`` / ``load_demos`` (atomic, validated);
* :mod:`.images` — PNG-in-parquet image columns; :mod:`.stats` — LeRobot's feature stats;
* :mod:`.video` — ``video`` features decoded on access by LeRobot's decoder (needs lerobot);
* :mod:`.hashing` — the content hash over every feature.
"""

from __future__ import annotations

from .demoset import DemoSet, Episode, concat_demos, feature_info
from .hashing import demo_hash
from .layout import (
    ACTION_KEY,
    CODEBASE_VERSION,
    DATA_PATH,
    DATA_PATH_TEMPLATE,
    EPISODES_PATH,
    EXTRA_KEY,
    FORMAT,
    INFO_PATH,
    QUANTILES,
    STATE_KEY,
    STATS_PATH,
    TASKS_PATH,
    TIMESTAMP_TOLERANCE_S,
)
from .read import load_demos, read_task_table
from .stats import demo_stats, feature_stats
from .write import write_demos

__all__ = [
    "ACTION_KEY", "CODEBASE_VERSION", "DATA_PATH", "DATA_PATH_TEMPLATE", "EPISODES_PATH", "EXTRA_KEY", "FORMAT",
    "INFO_PATH", "QUANTILES", "STATE_KEY", "STATS_PATH", "TASKS_PATH", "TIMESTAMP_TOLERANCE_S",
    "DemoSet", "Episode", "concat_demos", "demo_hash", "demo_stats", "feature_info", "feature_stats",
    "load_demos", "read_task_table", "write_demos",
]
