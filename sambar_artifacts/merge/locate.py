"""Find a bundle by content id near the merge inputs or in the Hugging Face cache.

A merge must count a shared ancestor's tasks once, and the inputs name that ancestor only by its
content id; this finds where it is, so the error can say ``--ancestor ./pretrained``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

from ..constants import MANIFEST_NAME

_MAX_MANIFEST_BYTES = 16 * 2**20


def _hub_cache() -> Path:
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"])
    home = Path(os.environ.get("HF_HOME") or Path.home() / ".cache" / "huggingface")
    return home / "hub"


def _candidates(near: Sequence[str | Path]) -> Iterator[Path]:
    seen: set[Path] = set()
    for p in near:
        folder = Path(p).resolve().parent
        if folder in seen or not folder.is_dir():
            continue
        seen.add(folder)
        try:
            yield from sorted(c for c in folder.iterdir() if c.is_dir())
        except OSError:
            continue
    cache = _hub_cache()
    if cache.is_dir():
        yield from sorted(cache.glob("models--*/snapshots/*"))


def _content_id(folder: Path) -> str | None:
    m = folder / MANIFEST_NAME
    try:
        if not m.is_file() or m.stat().st_size > _MAX_MANIFEST_BYTES:
            return None
        return json.loads(m.read_text()).get("content_id")
    except (OSError, ValueError, AttributeError):
        return None


def find_bundles(content_ids: Iterable[str], near: Sequence[str | Path]) -> dict[str, Path]:
    """Content id → a bundle directory holding it: siblings of ``near`` first, then the Hub cache."""
    wanted = set(content_ids)
    found: dict[str, Path] = {}
    for folder in _candidates(near):
        if not wanted - set(found):
            break
        cid = _content_id(folder)
        if cid in wanted and cid not in found:
            found[cid] = folder
    return found
