"""The stand-alone importance file: Ω as float32 safetensors with its provenance in the metadata.

What `sambar fisher` writes and `sambar init --importance` reads (``importance.safetensors`` of a
bundle is the same format; the provenance there lives in the manifest instead).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .constants import PROVENANCE_METADATA_KEY
from .errors import BundleError
from .bounded import json_loads_bounded
from .tensor_read import LazyTensors, info_of, open_checkpoint

if TYPE_CHECKING:
    import torch


def save_importance(path: str | Path, importance: Mapping[str, "torch.Tensor"], provenance: Mapping[str, Any]) -> Path:
    """Write Ω (float32) and its provenance to ``path`` atomically.

    Streamed tensor by tensor from the tensors' own memory (``tensor_write.write_safetensors``),
    not serialised into one bytes object first; the bytes are those ``safetensors`` writes.
    """
    import torch

    tensors = {k: v.detach().to(torch.float32) for k, v in importance.items()}
    from .atomic import atomic_file  # only a save needs the writers
    from .tensor_write import write_safetensors

    with atomic_file(path) as tmp:
        write_safetensors(tmp, {k: info_of(v) for k, v in tensors.items()}, tensors.__getitem__,
                          {PROVENANCE_METADATA_KEY: json.dumps(dict(provenance))}, hold_source=True)
    return Path(path)


def load_importance(path: str | Path) -> tuple[LazyTensors, dict[str, Any] | None]:
    """Ω from a safetensors file (or a sharded directory), lazily, and the provenance it carries.

    Raises:
        BundleError: Unreadable file, or provenance metadata that is not a JSON object.
    """
    path = Path(path)
    tensors = open_checkpoint(path) if path.is_dir() else LazyTensors([path])
    meta = next(iter(tensors.metadata.values()), {}) or {}
    raw = meta.get(PROVENANCE_METADATA_KEY)
    if raw is None:
        return tensors, None
    try:
        prov = json_loads_bounded(raw)
    except ValueError as exc:
        raise BundleError(f"{path}: the {PROVENANCE_METADATA_KEY} metadata is not JSON ({exc})") from None
    if not isinstance(prov, dict):
        raise BundleError(f"{path}: the {PROVENANCE_METADATA_KEY} metadata must be a JSON object")
    return tensors, prov
