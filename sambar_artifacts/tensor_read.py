"""Reading safetensors: validated header reads, dtype tables, lazy tensor sets, checkpoints, hashes.

The bundle, merge and hub modules all read through here so that a file is parsed and checked the
same way everywhere (writing: :mod:`.tensor_write`).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import struct
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from safetensors import safe_open

from .bounded import CONFIG_MAX_BYTES, json_loads_bounded, open_regular, read_limited
from .constants import SAFETENSORS_MAX_HEADER_BYTES
from .errors import BundleError

# torch is imported only where tensors are made or read: `sambar inspect` / `verify` read headers
# and hashes, and must not pay torch's import.
if TYPE_CHECKING:
    import torch

# safetensors dtype name -> torch's name for it (torch.<name>) and its size in bytes.
DTYPE_TORCH_NAMES = {
    "F64": "float64", "F32": "float32", "F16": "float16", "BF16": "bfloat16",
    "I64": "int64", "I32": "int32", "I16": "int16", "I8": "int8",
    "U8": "uint8", "BOOL": "bool",
    "F8_E4M3": "float8_e4m3fn", "F8_E5M2": "float8_e5m2",
}
ITEMSIZE = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1, "U8": 1, "BOOL": 1, "F8_E4M3": 1, "F8_E5M2": 1}
DTYPES = DTYPE_TORCH_NAMES  # the safetensors dtype names accepted (keys)
FLOAT_DTYPES = frozenset({"F64", "F32", "F16", "BF16", "F8_E4M3", "F8_E5M2"})
# float8 has no Inf in e4m3fn and NaN only as S.1111.111; e5m2's NaN and Inf have exponent 11111:
# a value is not finite when ``byte & mask == mask`` (the save's check and verify's alike).
F8_NONFINITE_MASK = {"F8_E4M3": 0x7F, "F8_E5M2": 0x7C}


def torch_dtype(name: str) -> "torch.dtype":
    import torch

    return getattr(torch, DTYPE_TORCH_NAMES[name])


def dtype_name_of(dtype: "torch.dtype") -> str:
    """The safetensors name of a torch dtype (KeyError when safetensors has none)."""
    names = {v: k for k, v in DTYPE_TORCH_NAMES.items()}
    return names[str(dtype).removeprefix("torch.")]


@dataclass(frozen=True)
class TensorInfo:
    """What a header says about one tensor, without reading its data."""

    dtype: str  # safetensors dtype name, e.g. "F32"
    shape: tuple[int, ...]

    @property
    def numel(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n

    @property
    def nbytes(self) -> int:
        return self.numel * ITEMSIZE[self.dtype]

    @property
    def torch_dtype(self) -> "torch.dtype":
        return torch_dtype(self.dtype)

    @property
    def dtype_name(self) -> str:
        """torch's name of the dtype (``float32``), without importing torch."""
        return DTYPE_TORCH_NAMES[self.dtype]


def info_of(t: torch.Tensor) -> TensorInfo:
    """The :class:`TensorInfo` of an in-memory tensor."""
    try:
        name = dtype_name_of(t.dtype)
    except KeyError:
        raise BundleError(f"tensor dtype {t.dtype} cannot be stored in safetensors") from None
    return TensorInfo(name, tuple(t.shape))


def read_header(path: str | Path) -> tuple[dict[str, TensorInfo], dict[str, str]]:
    """Parse and check a safetensors header without reading tensor data.

    Checks what ``safe_open`` would otherwise report as an opaque error or a crash: the header
    size limit, truncation, offsets that overlap or leave holes, and sizes that disagree with
    dtype and shape.

    Returns:
        The tensors by name, and the ``__metadata__`` dict (empty when absent).

    Raises:
        BundleError: With the file name and what is wrong.
    """
    path = Path(path)
    try:
        with open(open_regular(path), "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            head = fh.read(8)
            if len(head) < 8:
                raise BundleError(f"{path}: truncated safetensors file ({size} bytes, no header length)")
            (n,) = struct.unpack("<Q", head)
            if n > SAFETENSORS_MAX_HEADER_BYTES:
                raise BundleError(f"{path}: safetensors header of {n} bytes is over the limit of {SAFETENSORS_MAX_HEADER_BYTES}")
            if 8 + n > size:
                raise BundleError(f"{path}: truncated safetensors file (header says {n} bytes, file has {size - 8})")
            raw = fh.read(n)
    except FileNotFoundError:
        raise BundleError(f"{path}: file is missing") from None
    except IsADirectoryError:
        raise BundleError(f"{path}: is a directory, expected a safetensors file") from None
    except OSError as exc:
        raise BundleError(f"{path}: cannot read the file ({os_reason(exc)})") from None
    infos, meta, _spans = parse_header(path, raw, n, size)
    return infos, meta


def parse_header(path: Path | str, raw: bytes, n: int, size: int) -> tuple[dict[str, TensorInfo], dict[str, str], list[tuple[int, int, str]]]:
    """Check a safetensors header's JSON (``raw``, ``n`` bytes, of a file of ``size`` bytes).

    Returns the tensors by name, the ``__metadata__`` and the tensors' data spans, sorted:
    ``(begin, end, name)`` counted from the first byte after the header."""
    try:
        header = json_loads_bounded(raw.decode("utf-8"))
        if not isinstance(header, dict):
            raise ValueError("not an object")
    except (UnicodeDecodeError, ValueError) as exc:
        raise BundleError(f"{path}: corrupted safetensors header ({exc})") from None
    meta = header.pop("__metadata__", None) or {}
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise BundleError(f"{path}: corrupted safetensors header (__metadata__ must map strings to strings)")
    infos: dict[str, TensorInfo] = {}
    spans = []
    for name, entry in header.items():
        try:
            dtype, shape, (begin, end) = entry["dtype"], entry["shape"], entry["data_offsets"]
            if dtype not in DTYPES or not isinstance(shape, list) or not all(_is_count(s) for s in shape):
                raise ValueError
            if not (_is_count(begin) and _is_count(end)):
                raise ValueError
        except (KeyError, TypeError, ValueError):
            raise BundleError(f"{path}: corrupted safetensors header (bad entry for tensor {name!r})") from None
        info = TensorInfo(dtype, tuple(shape))
        if end - begin != info.nbytes or begin < 0:
            raise BundleError(f"{path}: corrupted safetensors header (tensor {name!r} spans {end - begin} bytes, dtype and shape need {info.nbytes})")
        infos[name] = info
        spans.append((begin, end, name))
    spans.sort()
    pos = 0
    for begin, end, name in spans:
        if begin != pos:
            raise BundleError(f"{path}: corrupted safetensors header (tensor {name!r} starts at {begin}, expected {pos})")
        pos = end
    if 8 + n + pos != size:
        if 8 + n + pos > size:
            raise BundleError(f"{path}: truncated safetensors file (tensors need {pos} data bytes, file has {size - 8 - n})")
        raise BundleError(f"{path}: corrupted safetensors file ({size - 8 - n - pos} trailing bytes after the tensors)")
    return infos, meta, spans


def _is_count(x: Any) -> bool:
    # bool is an int subclass; a JSON true is not an offset or a dimension
    return isinstance(x, int) and not isinstance(x, bool) and x >= 0


def load_tensors(path: str | Path) -> dict[str, "torch.Tensor"]:
    """safetensors' ``load_file`` for an input file, after :func:`read_header` checked it: a
    FIFO or a device (which the loader's open would block on or read forever), a header over
    the limit or a truncated file are refused first, as one :class:`BundleError`."""
    from safetensors.torch import load_file

    read_header(path)
    return load_file(str(path))


def os_reason(exc: OSError) -> str:
    """An OS error's reason in a few words (``permission denied``, ``is a directory``...)."""
    if isinstance(exc, PermissionError):
        return "permission denied"
    return (exc.strerror or type(exc).__name__).lower()


class TensorSet(Mapping[str, "torch.Tensor"]):
    """A read-only mapping of tensor names to tensors that can describe a tensor without loading it."""

    def info(self, name: str) -> TensorInfo:  # pragma: no cover - overridden
        raise NotImplementedError

    def infos(self) -> dict[str, TensorInfo]:
        """Every tensor's dtype and shape, in sorted name order."""
        return {k: self.info(k) for k in sorted(self)}

    @property
    def nbytes(self) -> int:
        return sum(self.info(k).nbytes for k in self)

    def to_dict(self) -> dict[str, torch.Tensor]:
        """Load every tensor into memory."""
        return {k: self[k] for k in self}


class MemoryTensors(TensorSet):
    """A :class:`TensorSet` over tensors already in memory (a state dict)."""

    def __init__(self, tensors: Mapping[str, torch.Tensor]):
        self._t = {}
        for k, v in tensors.items():
            import torch

            if not isinstance(v, torch.Tensor):
                raise BundleError(f"tensor {k!r}: expected a torch.Tensor, got {type(v).__name__}")
            self._t[k] = v.detach()

    def __getitem__(self, name: str) -> torch.Tensor:
        return self._t[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._t)

    def __len__(self) -> int:
        return len(self._t)

    def info(self, name: str) -> TensorInfo:
        return info_of(self._t[name])


class LazyTensors(TensorSet):
    """Tensors in one or more safetensors files, read on access through ``safe_open`` (mmap).

    A returned tensor may share memory with the file mapping (private, so the file never
    changes): clone it before modifying it in place, or later reads see the change.
    """

    def __init__(self, files: Iterable[str | Path], check: Callable[[str, torch.Tensor], None] | None = None):
        """Open ``files`` (headers only). ``check(name, tensor)`` runs on each tensor the first
        time it is read (e.g. importance values), and raises to refuse it."""
        self._check = check
        self._checked: set[str] = set()
        self._files = [Path(f) for f in files]
        self._where: dict[str, Path] = {}
        self._info: dict[str, TensorInfo] = {}
        self.metadata: dict[Path, dict[str, str]] = {}
        for f in self._files:
            infos, meta = read_header(f)
            self.metadata[f] = meta
            for name, info in infos.items():
                if name in self._where:
                    raise BundleError(f"{f}: tensor {name!r} is also in {self._where[name]}")
                self._where[name] = f
                self._info[name] = info
        # Pinned now, not on first read: the tensors read later are those of the files opened
        # here, even if the directory is replaced meanwhile (an --overwrite swaps it whole). A
        # descriptor pins the inode; safe_open (which imports torch, seconds that `sambar
        # inspect` never needs) maps it through /proc/self/fd on the first read.
        self._handles: dict[Path, Any] = {}
        self._fds: dict[Path, int] = {}
        for f in self._files:
            try:
                self._fds[f] = os.open(f, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
            except OSError as exc:
                self.close()
                raise BundleError(f"{f}: cannot open the safetensors file ({os_reason(exc)})") from None

    def close(self) -> None:
        """Close the pinned descriptors (handles already mapped keep their mapping)."""
        fds = getattr(self, "_fds", {})  # absent when __init__ refused a header
        for fd in fds.values():
            with _suppress_os():
                os.close(fd)
        fds.clear()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 -- at interpreter exit the module's globals may be gone
            pass

    @property
    def files(self) -> list[Path]:
        return list(self._files)

    def _handle(self, f: Path) -> Any:
        h = self._handles.get(f)
        if h is None:
            fd = self._fds.get(f)
            where = f"/proc/self/fd/{fd}" if fd is not None and os.path.exists(f"/proc/self/fd/{fd}") else str(f)
            try:
                h = self._handles[f] = safe_open(where, framework="pt", device="cpu")
            except Exception as exc:  # noqa: BLE001 -- SafetensorError on a file read_header accepted
                raise BundleError(f"{f}: cannot open the safetensors file ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
            if fd is not None:  # the mapping pins the inode from here on
                with _suppress_os():
                    os.close(self._fds.pop(f))
        return h

    def __getitem__(self, name: str) -> torch.Tensor:
        f = self._where[name]
        try:
            t = self._handle(f).get_tensor(name)
        except OSError as exc:
            raise BundleError(f"{f}: cannot read tensor {name!r} ({os_reason(exc)})") from None
        if self._check is not None and name not in self._checked:
            self._check(name, t)
            self._checked.add(name)
        return t

    def __iter__(self) -> Iterator[str]:
        return iter(self._where)

    def __len__(self) -> int:
        return len(self._where)

    def info(self, name: str) -> TensorInfo:
        return self._info[name]

    def file_of(self, name: str) -> Path:
        return self._where[name]


def _suppress_os() -> contextlib.AbstractContextManager[None]:
    return contextlib.suppress(OSError)


def files_from_index(index_path: Path) -> list[Path]:
    """The shard files named by a Hugging Face ``*.safetensors.index.json``."""
    try:
        index = json_loads_bounded(read_limited(index_path, CONFIG_MAX_BYTES))
        shards = sorted(set(index["weight_map"].values()))
    except FileNotFoundError:
        raise BundleError(f"{index_path}: file is missing") from None
    except OSError as exc:
        raise BundleError(f"{index_path}: cannot read the file ({os_reason(exc)})") from None
    except (ValueError, KeyError, TypeError, AttributeError):
        raise BundleError(f"{index_path}: not a valid safetensors index (needs a 'weight_map' object)") from None
    for s in shards:
        if not isinstance(s, str) or "/" in s or s.startswith("."):
            raise BundleError(f"{index_path}: shard name {s!r} points outside the directory")
    return [index_path.parent / s for s in shards]


def check_index(index_path: Path, tensors: LazyTensors) -> list[str]:
    """Problems with an index whose weight map disagrees with the shards' headers."""
    try:
        wmap = json_loads_bounded(read_limited(index_path, CONFIG_MAX_BYTES))["weight_map"]
        if not isinstance(wmap, dict):
            raise TypeError
    except (OSError, ValueError, KeyError, TypeError):
        return [f"{index_path.name}: not a valid safetensors index"]
    problems = []
    for name in sorted(set(wmap) ^ set(tensors)):
        side = "index" if name in wmap else "shards"
        problems.append(f"{index_path.name}: tensor {name!r} is only in the {side}")
    for name in sorted(set(wmap) & set(tensors)):
        if tensors.file_of(name).name != wmap[name]:
            problems.append(f"{index_path.name}: tensor {name!r} is in {tensors.file_of(name).name}, index says {wmap[name]}")
    return problems


def sha256_file(path: Path, chunk: int = 16 << 20) -> str:
    """The sha256 hex digest of a file, read in chunks."""
    h = hashlib.sha256()
    with open(open_regular(path), "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()



def open_checkpoint(path: str | Path) -> LazyTensors:
    """Open a safetensors checkpoint lazily: a ``.safetensors`` file, or a directory holding
    ``model.safetensors`` or a sharded ``model.safetensors.index.json`` (a Hugging Face or
    LeRobot checkpoint). Pickle formats are refused without being opened.

    Raises:
        BundleError: Nothing loadable, or a pickle checkpoint.
    """
    from .constants import PICKLE_SUFFIXES, WEIGHTS_INDEX_NAME, WEIGHTS_NAME

    path = Path(path)
    if path.suffix.lower() in PICKLE_SUFFIXES:
        raise BundleError(f"{path}: is a pickle file, which is never loaded; convert it to safetensors first")
    if path.is_dir():
        if (path / WEIGHTS_INDEX_NAME).is_file():
            return LazyTensors(files_from_index(path / WEIGHTS_INDEX_NAME))
        if (path / WEIGHTS_NAME).is_file():
            return LazyTensors([path / WEIGHTS_NAME])
        pickles = sorted(p.name for p in path.iterdir() if p.suffix.lower() in PICKLE_SUFFIXES)
        if pickles:
            raise BundleError(f"{path}: holds only pickle checkpoints {pickles}, which are never loaded; convert to safetensors first")
        raise BundleError(f"{path}: no {WEIGHTS_NAME} or {WEIGHTS_INDEX_NAME} in this directory")
    if not path.exists():
        raise BundleError(f"{path}: no such file")
    if path.suffix != ".safetensors":
        raise BundleError(f"{path}: expected a .safetensors file")
    return LazyTensors([path])
