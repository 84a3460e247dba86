"""The LeRobotDataset v3 layout: file paths, feature keys and the tolerances readers apply.

The on-disk layout is the one LeRobot 0.6.x writes and reads (see ``shared/notes/lerobot-v3.md``)::

    meta/info.json                           codebase_version "v3.0", features, totals, fps
    meta/stats.json                          per-feature min/max/mean/std/count/q01..q99
    meta/tasks.parquet                       indexed by the task string (pandas metadata)
    meta/episodes/chunk-000/file-000.parquet one row per episode, with per-episode stats
    data/chunk-000/file-000.parquet          one row per frame, one row group per episode

Images (LeRobot's dtype ``image``) are stored in the data parquet as PNG bytes in a
``struct<bytes: binary, path: string>`` column, as Hugging Face ``datasets.Image`` stores them;
features of dtype ``video`` live in mp4 files that only lerobot decodes.
"""

from __future__ import annotations

CODEBASE_VERSION = "v3.0"
FORMAT = "lerobot-v3"
STATE_KEY = "observation.state"
ACTION_KEY = "action"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
DATA_PATH = "data/chunk-000/file-000.parquet"
DATA_PATH_TEMPLATE = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EXTRA_KEY = "sambar"  # our own section of info.json; LeRobot ignores unknown keys
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# LeRobot's default tolerance when it checks timestamps against 1/fps.
TIMESTAMP_TOLERANCE_S = 1e-4
INDEX_FEATURES = ("frame_index", "episode_index", "index", "task_index")
BOOKKEEPING_FEATURES = ("timestamp", *INDEX_FEATURES)
IMAGE_DTYPES = ("image", "video")
IMAGE_NAMES = ["height", "width", "channels"]
VIDEO_HINT = "reading video features needs lerobot (in a sambar-artifacts checkout: pip install -e '.[lerobot]', Python >= 3.12); or store the images in parquet (dtype 'image')"
