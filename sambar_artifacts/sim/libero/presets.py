"""The paper's LIBERO settings (Section VI) and user-supplied demos per task.

The presets are task sets of :mod:`.catalogue` (so they work wherever a task spec does):
``paper-sequential`` (pot-on-stove → bowl-in-drawer → bottle-on-rack, Table III),
``paper-broad-finetune`` / ``paper-narrow-finetune`` (the single-task tables' targets), and the
pretraining sets ``paper-broad`` / ``paper-narrow`` (see :data:`PRETRAIN_NOTE`).

LIBERO has no scripted experts, so nothing generates LIBERO demos: ``sambar bench --suite libero``
reads them from ``--demos DIR``, one LeRobot v3 dataset per task at ``DIR/<task name>`` (a split
of LeRobot's ``lerobot/libero`` by task).
"""

from __future__ import annotations

from pathlib import Path

from ...errors import SambarError
from . import catalogue

PRESETS = catalogue.PRESETS
PRETRAIN_NOTE = (
    "the paper does not list its 117 (broad) or 32 (narrow) pretraining tasks; paper-broad / paper-narrow take every "
    f"task of those suites except the finetuning ones ({len(PRESETS['paper-broad'])} and {len(PRESETS['paper-narrow'])} tasks)"
)


def demos_for(demos_dir: str | Path | None, task: str) -> Path:
    """Where the user's demos of ``task`` are: ``demos_dir/<task name>`` (a LeRobot v3 dataset).

    Raises:
        SambarError: No directory given, or no dataset for the task (LIBERO has no scripted
            expert, so none can be generated).
    """
    name = catalogue.resolve_tasks([task])[0]
    if demos_dir is None:
        raise SambarError(f"LIBERO has no scripted expert to generate demos of {name}; pass demos_dir (--demos DIR) with DIR/{name}/ a LeRobot v3 dataset")
    path = Path(demos_dir) / name
    if not (path / "meta" / "info.json").is_file():
        raise SambarError(
            f"{path}: no LeRobot v3 dataset (meta/info.json) for task {name}; LIBERO has no scripted expert to generate "
            "demos: split a LeRobot LIBERO dataset per task into DIR/<task name>/"
        )
    return path
