"""verify, push and pull read each file of a bundle once (issue 28 item 2): counted, not assumed.

The counts are the process's own: ``rchar`` / ``wchar`` of ``/proc/self/io`` (bytes passed to
read/write system calls, page cache or not; the Hub server of the tests runs in this process, and
its socket traffic does not count, only its reads of the files it serves). Mapped reads do not
show there, so verify is also watched for mapping a tensor file.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from tests.hub_fixtures import hub, hub_repo_id, hub_server, hub_token  # noqa: F401  (fixtures)

from sambar_artifacts import file_check, hub as sambar_hub, tensor_read  # noqa: E402
from sambar_artifacts.bundle import Bundle, TaskCount, check_importance_values, task_entry, weight_value_problems  # noqa: E402
from sambar_artifacts.errors import BundleError, HubError  # noqa: E402
from sambar_artifacts.hub import pull, push_to_hub  # noqa: E402
from sambar_artifacts.tensor_read import LazyTensors  # noqa: E402

pytestmark = [
    pytest.mark.filterwarnings("ignore:Use 'content=<...>':DeprecationWarning"),
    pytest.mark.skipif(not os.path.exists("/proc/self/io"), reason="needs /proc/self/io (Linux)"),
]


def io_counts() -> tuple[int, int]:
    fields = dict(line.split(": ") for line in Path("/proc/self/io").read_text().splitlines())
    return int(fields["rchar"]), int(fields["wchar"])


@contextlib.contextmanager
def counted():
    """Bytes read and written by this process inside the block: ``out["read"]``, ``out["written"]``."""
    out: dict[str, int] = {}
    r0, w0 = io_counts()
    yield out
    r1, w1 = io_counts()
    out["read"], out["written"] = r1 - r0, w1 - w0


def big_bundle(path: Path, seed: int = 0, elements: int = 1 << 20) -> int:
    """A bundle of about 8.4 MB (a 4 MiB tensor in the weights and in Ω̄), so its bytes dwarf
    whatever else a command reads (the card, the manifest, the client's small requests); returns
    the bytes of its two safetensors files."""
    g = torch.Generator().manual_seed(seed)
    sd = {"enc.weight": torch.randn(elements, generator=g), "enc.bias": torch.randn(1000, generator=g), "step": torch.tensor([3])}
    imp = {k: torch.rand(v.shape, generator=g) for k, v in sd.items() if v.is_floating_point()}
    Bundle.create(
        sd, policy={"family": "generic", "config": {"hidden": 8}}, importance=imp,
        provenance={"granularity": "batch", "batch_size": 4, "num_batches": 2, "loss": "nll", "seed": 0},
        tasks=[task_entry("reach", "reach the goal", "pretrain")], task_count=TaskCount(1, 0),
    ).save(path)
    return sum(p.stat().st_size for p in path.glob("*.safetensors"))


def kw(hub, tmp_path: Path, cache: Path | None = None) -> dict:
    return {"endpoint": hub.url, "token": hub.token, "cache_dir": cache or tmp_path / "hf-cache"}


# ----------------------------------------------------------------------------- one read of a file


def _tamper(bundle: Path, group: str, values: dict[str, float]) -> None:
    """Put ``values`` (tensor -> value at index 1) into a bundle's file, and fix its size and sha256 in the manifest."""
    f = bundle / f"{group}.safetensors"
    tensors = load_file(str(f))
    for name, v in values.items():
        tensors[name][1] = v
    save_file(tensors, str(f), metadata={"format": "pt"})
    data = json.loads((bundle / "sambar.json").read_text())
    entry = next(e for e in data["files"] if e["path"] == f.name)
    entry["size"], entry["sha256"] = f.stat().st_size, hashlib.sha256(f.read_bytes()).hexdigest()
    (bundle / "sambar.json").write_text(json.dumps(data))


@pytest.mark.parametrize("chunk", [3, 4093, 16 << 20])
def test_one_read_finds_what_the_tensor_checks_find_at_any_chunk_size(tmp_path, monkeypatch, chunk):
    """Hashing and value checks in the same chunks: an element split between two reads, a
    tensor spanning many, zero-size and integer tensors, every value problem the tensor-by-tensor
    checks report, in their order."""
    big_bundle(tmp_path / "b", elements=3001)
    _tamper(tmp_path / "b", "model", {"enc.weight": float("nan"), "enc.bias": float("-inf")})
    _tamper(tmp_path / "b", "importance", {"enc.weight": -0.25, "enc.bias": float("inf")})
    monkeypatch.setattr(file_check, "CHECK_CHUNK_BYTES", chunk)
    b = Bundle.load(tmp_path / "b", check=False)
    problems = b.verify()
    expected = weight_value_problems(LazyTensors([tmp_path / "b" / "model.safetensors"])) + check_importance_values(
        LazyTensors([tmp_path / "b" / "importance.safetensors"]))
    assert len(expected) == 4
    assert [p for p in problems if "values" in p] == expected
    assert any("content_id is" in p for p in problems)  # the fixed-up hashes change the content id
    for name in ("model.safetensors", "importance.safetensors"):
        got = file_check.check_path(tmp_path / "b" / name, "weights")
        assert got.sha256 == hashlib.sha256((tmp_path / "b" / name).read_bytes()).hexdigest()
        assert got.infos == tensor_read.read_header(tmp_path / "b" / name)[0]


def test_float8_weights_are_checked_by_their_bits(tmp_path):
    """torch has no isfinite for float8_e4m3fn: the one read checks float8 by their bits (e4m3fn: NaN is S.1111.111; e5m2: exponent 11111)."""
    e4 = torch.randn(64).to(torch.float8_e4m3fn)
    e5 = torch.randn(64).to(torch.float8_e5m2)
    save_file({"a": e4, "b": e5}, str(tmp_path / "ok.safetensors"))
    assert file_check.check_path(tmp_path / "ok.safetensors", "weights").problems == {}
    e4.view(torch.uint8)[5] = 0xFF
    e5[7] = float("inf")
    save_file({"a": e4, "b": e5}, str(tmp_path / "bad.safetensors"))
    assert sorted(file_check.check_path(tmp_path / "bad.safetensors", "weights").problems) == ["a", "b"]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.float16, torch.bfloat16])
def test_every_float_dtype_is_checked_without_torch_and_finite_extremes_pass(tmp_path, dtype):
    """The checks are numpy's (bfloat16 by its exponent bits): NaN, +Inf, -Inf are found in any
    tensor of the dtype, the dtype's largest finite values and -0.0 are not, and negative Ω̄ is."""
    big = torch.finfo(dtype).max
    ok = torch.tensor([big, -big, -0.0, torch.finfo(dtype).tiny, 1.0] * 5, dtype=dtype)
    save_file({"w": ok}, str(tmp_path / "ok.safetensors"))
    assert file_check.check_path(tmp_path / "ok.safetensors", "weights").problems == {}
    for bad in (float("nan"), float("inf"), float("-inf")):
        t = ok.clone()
        t[13] = bad
        save_file({"w": t, "fine": ok}, str(tmp_path / "bad.safetensors"))
        assert list(file_check.check_path(tmp_path / "bad.safetensors", "weights").problems) == ["w"], bad
    if dtype == torch.float32:
        save_file({"omega": torch.tensor([0.0, -0.0, 1.0, -1e-30])}, str(tmp_path / "imp.safetensors"))
        assert "negative" in file_check.check_path(tmp_path / "imp.safetensors", "importance").problems["omega"]


def test_verify_does_not_import_torch(tmp_path):
    """verify (like push and pull, which check through it) starts without torch: ~3.5 s of CPU here."""
    import subprocess
    import sys

    big_bundle(tmp_path / "b")
    code = ("import sys; from sambar_artifacts.bundle import Bundle; "
            f"assert Bundle.load({str(tmp_path / 'b')!r}).verify() == []; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parent.parent)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stdout + out.stderr


def test_a_file_that_is_no_safetensors_is_hashed_and_left_to_the_header_check(tmp_path):
    (tmp_path / "x.safetensors").write_bytes(b"\xff" * 100)
    got = file_check.check_path(tmp_path / "x.safetensors", "weights")
    assert got.sha256 == hashlib.sha256(b"\xff" * 100).hexdigest() and got.infos is None and got.problems == {}


def test_verify_reads_every_byte_once_and_maps_no_file(tmp_path, monkeypatch):
    """Before: a sha256 pass by read(), then the value checks through safe_open's mapping (a
    second pass that read counters do not show)."""
    n = big_bundle(tmp_path / "b")
    b = Bundle.load(tmp_path / "b")
    mapped = []
    real = tensor_read.safe_open
    monkeypatch.setattr(tensor_read, "safe_open", lambda *a, **k: mapped.append(a[0]) or real(*a, **k))
    with counted() as io:
        assert b.verify() == []
    assert mapped == []
    assert n <= io["read"] <= 1.05 * n, io
    # still the whole check: a flipped byte, and a NaN whose file hashes as the manifest says
    w = tmp_path / "b" / "model.safetensors"
    raw = bytearray(w.read_bytes())
    raw[-5] ^= 0x40
    w.write_bytes(bytes(raw))
    assert any(p.startswith("model.safetensors: sha256 is ") for p in Bundle.load(tmp_path / "b", check=False).verify())
    _tamper(tmp_path / "b", "model", {"enc.weight": float("nan")})
    assert "weights: tensor 'enc.weight' has NaN or Inf values" in Bundle.load(tmp_path / "b", check=False).verify()


# ----------------------------------------------------------------------------- push


def test_push_reads_every_byte_twice_verify_and_upload_not_three_times(hub, hub_repo_id, tmp_path):
    """Before: verify (one read), the client's sha256 of every file (another), the upload (a
    third). Now the client gets the digests verify read from the descriptors it uploads from."""
    big_bundle(tmp_path / "warm", seed=5)
    push_to_hub(tmp_path / "warm", hub_repo_id + "-warm", token=hub.token, endpoint=hub.url)  # the client's imports
    n = big_bundle(tmp_path / "b")
    with counted() as io:
        push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
    assert 2 * n <= io["read"] <= 2.15 * n, io  # verify, then the upload; nothing else reads the files
    remote = hub.files(hub_repo_id)
    for p in (tmp_path / "b").iterdir():
        if p.name.endswith(".safetensors"):
            assert remote[p.name].sha256 == hashlib.sha256(p.read_bytes()).hexdigest(), p.name


def test_a_file_changed_in_place_after_verify_is_not_committed(hub, hub_repo_id, tmp_path):
    """What is uploaded is what was verified: the client sends verify's sha256 as the LFS oid, the
    Hub checks the bytes it receives against it, so bytes changed after verify are refused."""
    big_bundle(tmp_path / "b")
    bundle = Bundle.load(tmp_path / "b")
    with contextlib.ExitStack() as stack:
        held = sambar_hub._verified_files(bundle, stack)
        with open(tmp_path / "b" / "model.safetensors", "r+b") as f:  # the same inode the push holds
            f.seek(-3, os.SEEK_END)
            f.write(b"\x00\x01\x02")
        with pytest.raises(HubError, match="push failed"):
            sambar_hub._push(bundle, held, hub_repo_id, None, None, None, False, hub.token, hub.url, False)
    assert "model.safetensors" not in hub.files(hub_repo_id)


# ----------------------------------------------------------------------------- pull


def test_pull_writes_every_byte_once_and_reads_it_once(hub, hub_repo_id, tmp_path):
    """Before: the download into the cache, a sha256 of it, a copy into the bundle and verify's
    sha256 of the copy (and its mapped value pass): four reads and two writes. Now the tensor
    files are linked from the cache and read once (sha256 and values)."""
    big_bundle(tmp_path / "warm", seed=5)
    push_to_hub(tmp_path / "warm", hub_repo_id + "-warm", token=hub.token, endpoint=hub.url)
    pull(hub_repo_id + "-warm", local_dir=tmp_path / "pw", **kw(hub, tmp_path))  # the client's imports
    n = big_bundle(tmp_path / "b")
    push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
    with counted() as io:
        got = pull(hub_repo_id, local_dir=tmp_path / "p", **kw(hub, tmp_path))
    # The server runs in this process and sends the files with sendfile(2), which the kernel
    # counts as a read and a write: read = its n and the pull's one read; written = its n and the
    # download (the staged files are links).
    assert 2 * n <= io["read"] <= 2.15 * n, io
    assert 2 * n <= io["written"] <= 2.1 * n, io
    assert got.verify() == []
    cache = tmp_path / "hf-cache"
    blobs = {p.stat().st_ino: p for p in cache.rglob("blobs/*")}
    model = tmp_path / "p" / "model.safetensors"
    assert model.stat().st_ino in blobs and model.stat().st_nlink == 2
    # The card is rewritten by the pull (lineage.source): a copy, so the cache keeps the card pushed.
    assert (tmp_path / "p" / "README.md").stat().st_nlink == 1
    pushed_card = (tmp_path / "b" / "README.md").read_bytes()
    assert [p for p in blobs.values() if p.read_bytes() == pushed_card]


def test_a_blob_changed_in_the_cache_is_refused_by_the_next_pull(hub, hub_repo_id, tmp_path):
    """A linked file shares its bytes with the cache: a blob changed in place there changes the
    pulled copy too, and both verify and the next pull say so (the next pull purges it, and the
    one after downloads it again)."""
    big_bundle(tmp_path / "b")
    push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
    pull(hub_repo_id, local_dir=tmp_path / "p1", **kw(hub, tmp_path))
    with open(tmp_path / "p1" / "importance.safetensors", "r+b") as f:
        f.seek(-1, os.SEEK_END)
        f.write(b"\x7f")
    assert any(p.startswith("importance.safetensors: sha256 is") for p in Bundle.load(tmp_path / "p1", check=False).verify())
    with pytest.raises(BundleError, match=r"importance\.safetensors: sha256 of the download is .*removed from the cache"):
        pull(hub_repo_id, local_dir=tmp_path / "p2", **kw(hub, tmp_path))
    assert not (tmp_path / "p2").exists()
    assert pull(hub_repo_id, local_dir=tmp_path / "p2", **kw(hub, tmp_path)).verify() == []


def _other_filesystem(tmp_path: Path) -> Path | None:
    shm = Path("/dev/shm")
    if not shm.is_dir() or not os.access(shm, os.W_OK) or shm.stat().st_dev == tmp_path.stat().st_dev:
        return None
    return shm


def test_a_cache_on_another_filesystem_is_copied_in_one_read(hub, hub_repo_id, tmp_path):
    """No link across filesystems: each file is copied while it is hashed and checked (one
    read, one write), and a corrupted download is still refused."""
    shm = _other_filesystem(tmp_path)
    if shm is None:
        pytest.skip("no writable /dev/shm on another filesystem")
    import tempfile

    with tempfile.TemporaryDirectory(dir=shm, prefix="sambar-test-cache-") as cache:
        big_bundle(tmp_path / "warm", seed=5)
        push_to_hub(tmp_path / "warm", hub_repo_id + "-warm", token=hub.token, endpoint=hub.url)
        pull(hub_repo_id + "-warm", local_dir=tmp_path / "pw", **kw(hub, tmp_path, Path(cache)))
        n = big_bundle(tmp_path / "b")
        push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
        with counted() as io:
            got = pull(hub_repo_id, local_dir=tmp_path / "p", **kw(hub, tmp_path, Path(cache)))
        assert got.verify() == [] and (tmp_path / "p" / "model.safetensors").stat().st_nlink == 1
        assert 2 * n <= io["read"] <= 2.15 * n, io  # the server's sendfile, and the copy's one read
        assert 3 * n <= io["written"] <= 3.15 * n, io  # the server's sendfile, the download and the copy
        hub.corrupt_downloads = True
        with pytest.raises(BundleError, match=r"sha256 of the download is .*the manifest says"):
            pull(hub_repo_id, local_dir=tmp_path / "bad", **kw(hub, tmp_path, Path(cache) / "fresh"))
        assert not (tmp_path / "bad").exists()
