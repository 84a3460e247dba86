"""Image features: uint8 ``(H, W, C)`` frames as PNG bytes in a parquet struct column.

The column type is Hugging Face ``datasets.Image``'s storage, ``struct<bytes: binary, path:
string>``, which LeRobot uses for its ``image`` dtype. PNG coding goes through Pillow (a
dependency of matplotlib); PNG is lossless, so a round trip returns the same pixels.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa

from ..errors import DemoError

# Budgets checked before any pixel is decoded: a frame (8192 x 8192) and a whole image column
# in memory. A PNG's header states its size, so a decompression bomb is refused from its header.
MAX_FRAME_PIXELS = 1 << 26
MAX_COLUMN_BYTES = 16 << 30

IMAGE_STRUCT = pa.struct([pa.field("bytes", pa.binary()), pa.field("path", pa.string())])
_MODES = {1: "L", 3: "RGB", 4: "RGBA"}


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of one uint8 ``(H, W, C)`` image, C in 1, 3, 4."""
    from PIL import Image

    img = np.ascontiguousarray(image)
    mode = _MODES[img.shape[2]]
    buf = io.BytesIO()
    Image.fromarray(img[:, :, 0] if mode == "L" else img, mode=mode).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def decode_png(data: bytes, shape: tuple[int, int, int], where: str) -> np.ndarray:
    """One PNG (or other Pillow-readable image) as uint8 ``shape``.

    Raises:
        DemoError: Undecodable bytes or a size other than ``shape``.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings(), Image.open(io.BytesIO(data)) as img:  # reads the header only
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # refused below, by size
            width, height = img.size
            if (height, width) != tuple(shape[:2]):  # refused before decoding: no bomb is expanded
                raise DemoError(f"{where}: image is {[height, width, len(img.getbands())]} but info.json says shape {list(shape)}")
            img = img.convert(_MODES[shape[2]])
            arr = np.asarray(img, dtype=np.uint8)
    except (UnidentifiedImageError, OSError, KeyError, ValueError, Image.DecompressionBombError) as exc:
        raise DemoError(f"{where}: not a decodable image ({exc})") from None
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.shape != tuple(shape):
        raise DemoError(f"{where}: image is {list(arr.shape)} but info.json says shape {list(shape)}")
    return arr


def image_column(images: np.ndarray) -> pa.StructArray:
    """``(N, H, W, C)`` uint8 → a ``struct<bytes, path>`` column of PNGs."""
    data = [encode_png(img) for img in images]
    return pa.StructArray.from_arrays([pa.array(data, pa.binary()), pa.array([None] * len(data), pa.string())], fields=list(IMAGE_STRUCT))


def read_image_column(table: pa.Table, name: str, shape: tuple[int, int, int], file: Path) -> np.ndarray:
    """A ``struct<bytes, path>`` image column as uint8 ``(N, H, W, C)``.

    Only embedded bytes are read; a row that only names a ``path`` is refused rather than opened.

    Raises:
        DemoError: Missing column, wrong type, missing bytes, bad image.
    """
    if name not in table.column_names:
        raise DemoError(f"{file}: no column {name!r}")
    col = table.column(name).combine_chunks()
    if not (pa.types.is_struct(col.type) and col.type.get_field_index("bytes") >= 0):
        raise DemoError(f"{file}: column {name!r} has type {col.type}, expected struct<bytes: binary, path: string> (an image)")
    need = len(col) * int(np.prod(shape))
    if need > MAX_COLUMN_BYTES:
        raise DemoError(f"{file}: column {name!r} would take {need} bytes decoded ({len(col)} frames of {list(shape)}), "
                        f"over the budget of {MAX_COLUMN_BYTES}")
    raw = col.field("bytes").to_pylist()
    out = np.empty((len(raw), *shape), dtype=np.uint8)
    for i, data in enumerate(raw):
        if data is None:
            raise DemoError(f"{file}: column {name!r} row {i} has no embedded image bytes")
        out[i] = decode_png(data, shape, f"{file}: column {name!r} row {i}")
    return out
