"""Writing a demo set as a LeRobotDataset v3 directory, atomically.

The steps: check the target, gather the episodes into a validated :class:`DemoSet`, build
``info.json``, the stats, the episodes table and the data table, then write all files into a
temporary sibling and swap it into place.
"""

from __future__ import annotations

import json
import numbers
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..atomic import atomic_dir
from ..errors import DemoError
from .demoset import DemoSet, Episode
from .images import IMAGE_STRUCT, image_column
from .layout import (
    CODEBASE_VERSION,
    DATA_PATH,
    DATA_PATH_TEMPLATE,
    EPISODES_PATH,
    EXTRA_KEY,
    INDEX_FEATURES,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
)
from .stats import dataset_stats


def _looks_like_dataset(path: Path) -> bool:
    return (path / INFO_PATH).is_file() or (path.is_dir() and not any(path.iterdir()))


def _check_target(path: Path, overwrite: bool) -> None:
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise DemoError(f"{path}: already exists (pass overwrite=True to replace it)")
        if not path.is_dir() or not _looks_like_dataset(path):
            raise DemoError(f"{path}: exists and is not a demo dataset directory; not replacing it")


def _task_table(episodes: Sequence[Episode], where: str) -> tuple[list[str], list[str]]:
    """Unique instructions in order of first appearance, with their task names."""
    instr_to_name: dict[str, str] = {}
    for i, e in enumerate(episodes):
        if not isinstance(e.instruction, str) or not e.instruction:
            raise DemoError(f"{where}: episode {i} has an empty instruction")
        if not isinstance(e.task, str) or not e.task:
            raise DemoError(f"{where}: episode {i} has an empty task name")
        prev = instr_to_name.setdefault(e.instruction, e.task)
        if prev != e.task:
            raise DemoError(
                f"{where}: instruction {e.instruction!r} is used by two task names "
                f"({prev!r} and {e.task!r}); LeRobot keys tasks by instruction"
            )
    return list(instr_to_name), list(instr_to_name.values())


def _check_episode(i: int, e: Episode, first: Episode | None, where: str) -> None:
    o, a = np.asarray(e.observations), np.asarray(e.actions)
    if o.ndim != 2 or a.ndim != 2 or o.shape[0] != a.shape[0] or o.shape[0] == 0:
        raise DemoError(f"{where}: episode {i} has observations {o.shape} and actions {a.shape}; need (T, obs_dim) and (T, act_dim) with T >= 1")
    for key, v in e.features.items():
        if len(v) != len(o):
            raise DemoError(f"{where}: episode {i} feature {key!r} has {len(v)} frames, observations {len(o)}")
    if first is None:
        return
    f_o, f_a = np.asarray(first.observations), np.asarray(first.actions)
    if o.shape[1] != f_o.shape[1] or a.shape[1] != f_a.shape[1]:
        raise DemoError(f"{where}: episode {i} has obs/act dims {o.shape[1]}/{a.shape[1]}, episode 0 has {f_o.shape[1]}/{f_a.shape[1]}")
    if sorted(e.features) != sorted(first.features):
        raise DemoError(f"{where}: episode {i} has features {sorted(e.features)}, episode 0 has {sorted(first.features)}")
    for key, v in e.features.items():
        if np.asarray(v).shape[1:] != np.asarray(first.features[key]).shape[1:]:
            raise DemoError(f"{where}: episode {i} feature {key!r} has shape {np.asarray(v).shape[1:]}, episode 0 has {np.asarray(first.features[key]).shape[1:]}")


def gather(episodes: Sequence[Episode], fps: int, where: str) -> DemoSet:
    """The episodes as one validated in-memory set (nothing touches the disk before this passes)."""
    episodes = list(episodes)
    for i, e in enumerate(episodes):
        _check_episode(i, e, episodes[0] if i else None, where)
    instructions, task_names = _task_table(episodes, where)
    task_of = {s: i for i, s in enumerate(instructions)}
    lengths = np.array([len(e.observations) for e in episodes], dtype=np.int64)
    keys = list(episodes[0].features)
    return DemoSet(
        np.concatenate([np.asarray(e.observations, dtype=np.float32) for e in episodes]),
        np.concatenate([np.asarray(e.actions, dtype=np.float32) for e in episodes]),
        np.repeat(np.arange(len(episodes), dtype=np.int64), lengths),
        np.repeat(np.array([task_of[e.instruction] for e in episodes], dtype=np.int64), lengths),
        instructions,
        task_names,
        fps=fps,
        columns={k: np.concatenate([np.asarray(e.features[k]) for e in episodes]) for k in keys},
    )


def _info(demo: DemoSet, robot_type: str, extra: dict, where: str) -> str:
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": demo.num_episodes,
        "total_frames": demo.num_frames,
        "total_tasks": len(demo.instructions),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": demo.fps,
        "splits": {"train": f"0:{demo.num_episodes}"},
        "data_path": DATA_PATH_TEMPLATE,
        "video_path": None,
        "features": demo.features,
        EXTRA_KEY: {"task_names": demo.task_names, **extra},
    }
    try:
        return json.dumps(info, indent=4, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise DemoError(f"{where}: extra_info is not JSON-serialisable ({exc})") from None


def _episodes_table(demo: DemoSet, per_ep: list[dict[str, dict[str, list]]]) -> pa.Table:
    """``meta/episodes/...parquet``: one row per episode with its frame range and stats."""
    bounds = demo.episode_bounds
    n = demo.num_episodes
    ep_cols: dict[str, list] = {
        "episode_index": list(range(n)),
        "tasks": [[demo.instructions[demo.task_index[a]]] for a, _ in bounds],
        "length": (bounds[:, 1] - bounds[:, 0]).tolist(),
        "data/chunk_index": [0] * n,
        "data/file_index": [0] * n,
        "dataset_from_index": bounds[:, 0].tolist(),
        "dataset_to_index": bounds[:, 1].tolist(),
    }
    for k in per_ep[0]:
        for stat in per_ep[0][k]:
            ep_cols[f"stats/{k}/{stat}"] = [s[k][stat] for s in per_ep]
    ep_cols["meta/episodes/chunk_index"] = [0] * n
    ep_cols["meta/episodes/file_index"] = [0] * n

    def col_type(c: str) -> pa.DataType:
        if c == "tasks":
            return pa.list_(pa.string())
        if c.endswith("/count"):
            return pa.list_(pa.int64())
        if c.startswith("stats/"):  # images' stats are (C, 1, 1), as LeRobot writes them
            depth = np.ndim(ep_cols[c][0])
            return pa.list_(pa.list_(pa.list_(pa.float64()))) if depth == 3 else pa.list_(pa.float64())
        return pa.int64()

    return pa.table({c: pa.array(v, type=col_type(c)) for c, v in ep_cols.items()})


def _data_schema(demo: DemoSet) -> pa.Schema:
    fields = []
    for key in demo.feature_keys:
        info = demo.features[key]
        if info["dtype"] == "image":
            fields.append(pa.field(key, IMAGE_STRUCT))
        else:
            fields.append(pa.field(key, pa.list_(pa.float32(), int(np.prod(info["shape"])))))
    fields.append(pa.field("timestamp", pa.float32()))
    fields += [pa.field(k, pa.int64()) for k in INDEX_FEATURES]
    return pa.schema(fields)


def _frames_table(schema: pa.Schema, columns: dict[str, np.ndarray], a: int, b: int) -> pa.Table:
    arrays = []
    for f in schema:
        col = columns[f.name][a:b]
        if f.type == IMAGE_STRUCT:
            arrays.append(image_column(col))
        elif pa.types.is_fixed_size_list(f.type):
            flat = np.ascontiguousarray(col, dtype=np.float32).reshape(len(col), -1)
            arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1), type=pa.float32()), flat.shape[1]))
        else:
            arrays.append(pa.array(col, type=f.type))
    return pa.Table.from_arrays(arrays, schema=schema)


def _pandas_tasks_table(instructions: list[str]) -> pa.Table:
    """meta/tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=Index(tasks, name="task"))``.

    pandas is not a dependency, so its metadata is written by hand: ``index_columns: ["task"]``
    makes ``pd.read_parquet`` restore the strings as the index, which is what LeRobot's
    ``meta.tasks.iloc[task_index].name`` returns. Without it the "task string" is the integer
    index (the silent pitfall in the notes).
    """
    table = pa.table({"task_index": pa.array(range(len(instructions)), type=pa.int64()), "task": pa.array(instructions, type=pa.string())})
    column = {"metadata": None}
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", **column},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", **column},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode("utf-8")})


def write_demos(
    path: str | Path,
    episodes: Sequence[Episode],
    fps: int = 80,
    robot_type: str = "sawyer",
    overwrite: bool = False,
    extra_info: dict | None = None,
) -> Path:
    """Write episodes as a LeRobotDataset v3 directory, atomically.

    Everything is written into a temporary sibling directory, fsynced and renamed into place;
    with ``overwrite`` an existing dataset is swapped out in one ``renameat2(RENAME_EXCHANGE)``
    on Linux (two renames elsewhere), so readers see the old set or the new one, never a mix.
    Episode ``features`` are written too: uint8 ``(T, H, W, C)`` as PNG images (dtype
    ``image``), float arrays as vectors.

    Args:
        path: Target directory.
        episodes: The episodes, in order; each becomes one row group of the data file.
        fps: Recording rate; timestamps are ``frame_index / fps``.
        robot_type: ``info.json`` robot_type.
        overwrite: Replace an existing dataset at ``path``.
        extra_info: JSON-able extras stored in ``info.json`` under ``"sambar"`` (beside
            ``task_names``), e.g. how the demos were generated.

    Returns:
        The dataset directory.

    Raises:
        DemoError: No episodes, inconsistent shapes, NaN, a target that exists (without
            ``overwrite``) or is not a dataset directory.
    """
    path = Path(path)
    where = str(path)
    episodes = list(episodes)
    if not episodes:
        raise DemoError(f"{where}: refusing to write an empty demo set (0 episodes)")
    if not isinstance(fps, numbers.Integral) or isinstance(fps, bool) or fps <= 0:
        raise DemoError(f"{where}: fps must be a positive integer, got {fps!r}")
    extra = dict(extra_info or {})
    if "task_names" in extra:
        raise DemoError(f"{where}: extra_info may not set 'task_names' (it is derived from the episodes)")
    _check_target(path, overwrite)
    demo = gather(episodes, int(fps), where)
    info_text = _info(demo, robot_type, extra, where)
    per_ep, stats = dataset_stats(demo)
    ep_table = _episodes_table(demo, per_ep)
    columns = {k: demo.column(k) for k in [*demo.feature_keys, "timestamp", *INDEX_FEATURES]}
    schema = _data_schema(demo)

    # The existence/overwrite checks above already ran; atomic_dir swaps the old set out whole.
    with atomic_dir(path, overwrite=True, what="dataset") as tmp:
        (tmp / "meta/episodes/chunk-000").mkdir(parents=True)
        (tmp / "data/chunk-000").mkdir(parents=True)
        (tmp / INFO_PATH).write_text(info_text + "\n", encoding="utf-8")
        (tmp / STATS_PATH).write_text(json.dumps(stats, indent=4) + "\n", encoding="utf-8")
        pq.write_table(_pandas_tasks_table(demo.instructions), tmp / TASKS_PATH)
        pq.write_table(ep_table, tmp / EPISODES_PATH)
        # One row group per episode, as LeRobot writes it (readers can fetch one episode).
        with pq.ParquetWriter(tmp / DATA_PATH, schema, compression="snappy") as w:
            for a, b in demo.episode_bounds.tolist():
                w.write_table(_frames_table(schema, columns, a, b), row_group_size=max(1, b - a))
    return path
