"""The local Hub server (tests/hubserver.py) driven by the real huggingface_hub client over HTTP.

Nothing in the client is patched: the only link between the two is HF_ENDPOINT (set by the
hub_fixtures plugin before the client is imported) and the ``endpoint=`` arguments.
"""

from __future__ import annotations

import hashlib
import os
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

# Fallback for a conftest.py that does not list the plugin yet: importing it here, before the
# client, still sets HF_ENDPOINT in time unless another module imported huggingface_hub first
# (then the hub_server fixture fails with an explanation). With the plugin listed this is a no-op.
from tests.hub_fixtures import hub, hub_repo_id, hub_server, hub_token  # noqa: F401  (fixtures)

import huggingface_hub  # noqa: E402  (after the fixtures import on purpose)
from huggingface_hub import (  # noqa: E402
    CommitOperationAdd,
    CommitOperationDelete,
    HfApi,
    hf_hub_download,
    snapshot_download,
)
from huggingface_hub.errors import (  # noqa: E402
    EntryNotFoundError,
    HfHubHTTPError,
    RepositoryNotFoundError,
    RevisionNotFoundError,
)

# The client itself passes raw bytes with data= to httpx; not ours to fix.
pytestmark = pytest.mark.filterwarnings("ignore:Use 'content=<...>':DeprecationWarning")


def sha256_file(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def make_folder(root: Path, weights: bytes, note: str = "first") -> Path:
    """A bundle-like folder: an LFS file, a JSON file and a nested text file."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "model.safetensors").write_bytes(weights)
    (root / "sambar.json").write_text('{"note": "%s"}\n' % note)
    (root / "ledger").mkdir(exist_ok=True)
    (root / "ledger" / "tasks.txt").write_text(f"tasks for {note}\n")
    return root


@pytest.fixture
def api(hub) -> HfApi:
    return HfApi(endpoint=hub.url, token=hub.token)


def test_client_major_is_the_expected_one(hub) -> None:
    """Under .ci/hub-majors.sh, HUB_EXPECT_MAJOR says which client major must be running."""
    major = int(huggingface_hub.__version__.split(".")[0])
    print(f"huggingface_hub {huggingface_hub.__version__} from {huggingface_hub.__file__}")
    expected = os.environ.get("HUB_EXPECT_MAJOR")
    if expected:
        assert major == int(expected), f"running huggingface_hub {huggingface_hub.__version__}, expected {expected}.x"
    assert huggingface_hub.constants.ENDPOINT == hub.url
    assert huggingface_hub.constants.HF_HUB_DISABLE_XET


def test_round_trip_sha256_equal(hub, api, hub_repo_id, tmp_path) -> None:
    weights = os.urandom(1_500_000)
    src = make_folder(tmp_path / "src", weights)
    url = api.create_repo(hub_repo_id)
    assert url.repo_id == hub_repo_id
    before = hub.bytes_uploaded
    info = api.upload_folder(folder_path=src, repo_id=hub_repo_id, commit_message="first push")
    assert hub.head(hub_repo_id) == info.oid
    # The weights went through an LFS PUT that carried no Authorization header (signed link).
    puts = [r for r in hub.requests if r["method"] == "PUT"]
    assert puts and puts[-1]["auth"] is False and puts[-1]["status"] == 200
    assert hub.bytes_uploaded - before == len(weights)

    out = snapshot_download(hub_repo_id, endpoint=hub.url, token=hub.token, cache_dir=tmp_path / "cache")
    for rel in ("model.safetensors", "sambar.json", "ledger/tasks.txt"):
        assert sha256_file(Path(out) / rel) == sha256_file(src / rel), rel

    tree = {f.path: f for f in api.list_repo_tree(hub_repo_id, recursive=True)}
    assert tree["model.safetensors"].lfs.sha256 == hashlib.sha256(weights).hexdigest()
    assert tree["sambar.json"].lfs is None
    assert "ledger" in tree  # folders are listed too

    one = hf_hub_download(hub_repo_id, "model.safetensors", endpoint=hub.url, cache_dir=tmp_path / "c2")
    assert sha256_file(one) == hashlib.sha256(weights).hexdigest()


def test_repush_of_unchanged_files_sends_no_bytes_and_no_commit(hub, api, hub_repo_id, tmp_path) -> None:
    src = make_folder(tmp_path / "src", os.urandom(600_000))
    api.create_repo(hub_repo_id)
    first = api.upload_folder(folder_path=src, repo_id=hub_repo_id)
    commits, uploaded = hub.commit_count(hub_repo_id), hub.bytes_uploaded
    again = api.upload_folder(folder_path=src, repo_id=hub_repo_id)
    assert again.oid == first.oid
    assert hub.commit_count(hub_repo_id) == commits
    assert hub.bytes_uploaded == uploaded

    # Changing only the small file uploads no weight bytes but makes a commit.
    (src / "sambar.json").write_text('{"note": "changed"}\n')
    third = api.upload_folder(folder_path=src, repo_id=hub_repo_id)
    assert third.oid != first.oid and hub.bytes_uploaded == uploaded


def test_second_commit_then_first_by_revision_and_by_tag(hub, api, hub_repo_id, tmp_path) -> None:
    api.create_repo(hub_repo_id)
    w1, w2 = os.urandom(300_000), os.urandom(300_000)
    c1 = api.upload_folder(folder_path=make_folder(tmp_path / "v1", w1, "v1"), repo_id=hub_repo_id, commit_message="v1")
    api.create_tag(hub_repo_id, tag="v1.0", revision=c1.oid)
    c2 = api.upload_folder(folder_path=make_folder(tmp_path / "v2", w2, "v2"), repo_id=hub_repo_id, commit_message="v2")
    assert c1.oid != c2.oid

    commits = api.list_repo_commits(hub_repo_id)
    assert [c.commit_id for c in commits[:2]] == [c2.oid, c1.oid]
    assert commits[0].title == "v2" and commits[-1].title == "initial commit"
    refs = api.list_repo_refs(hub_repo_id)
    assert {t.name: t.target_commit for t in refs.tags} == {"v1.0": c1.oid}
    assert {b.name: b.target_commit for b in refs.branches} == {"main": c2.oid}
    assert api.repo_info(hub_repo_id, revision="v1.0").sha == c1.oid

    cache = tmp_path / "cache"
    for rev in (c1.oid, "v1.0"):
        p = hf_hub_download(hub_repo_id, "model.safetensors", revision=rev, endpoint=hub.url, cache_dir=cache)
        assert sha256_file(p) == hashlib.sha256(w1).hexdigest()
        snap = snapshot_download(hub_repo_id, revision=rev, endpoint=hub.url, cache_dir=cache)
        assert (Path(snap) / "sambar.json").read_text() == '{"note": "v1"}\n'
    head = hf_hub_download(hub_repo_id, "model.safetensors", endpoint=hub.url, cache_dir=cache)
    assert sha256_file(head) == hashlib.sha256(w2).hexdigest()


def test_branch_commit_delete_and_parent_check(hub, api, hub_repo_id, tmp_path) -> None:
    api.create_repo(hub_repo_id)
    base = api.upload_folder(folder_path=make_folder(tmp_path / "src", os.urandom(1000)), repo_id=hub_repo_id)
    api.create_branch(hub_repo_id, branch="task-2")
    api.create_branch(hub_repo_id, branch="task-2", exist_ok=True)
    with pytest.raises(HfHubHTTPError) as err:
        api.create_branch(hub_repo_id, branch="task-2")
    assert err.value.response.status_code == 409

    info = api.create_commit(
        hub_repo_id,
        operations=[
            CommitOperationAdd("notes/new.txt", b"on the branch\n"),
            CommitOperationDelete("ledger/"),
        ],
        commit_message="branch work",
        revision="task-2",
        parent_commit=base.oid,
    )
    assert set(hub.files(hub_repo_id, "task-2")) == {".gitattributes", "model.safetensors", "sambar.json", "notes/new.txt"}
    assert "ledger/tasks.txt" in hub.files(hub_repo_id, "main")  # main untouched

    # A stale parent commit is refused and leaves the branch where it was.
    with pytest.raises(HfHubHTTPError) as err:
        api.create_commit(
            hub_repo_id,
            operations=[CommitOperationAdd("late.txt", b"x")],
            commit_message="stale",
            revision="task-2",
            parent_commit=base.oid,
        )
    assert err.value.response.status_code == 412
    assert hub.head(hub_repo_id, "task-2") == info.oid

    with pytest.raises(RevisionNotFoundError):
        api.upload_file(path_or_fileobj=b"x", path_in_repo="x.txt", repo_id=hub_repo_id, revision="no-such-branch")


def test_errors_map_to_client_exceptions(hub, api, hub_repo_id, tmp_path) -> None:
    api.create_repo(hub_repo_id)
    api.create_repo(hub_repo_id, exist_ok=True)
    with pytest.raises(HfHubHTTPError) as err:
        api.create_repo(hub_repo_id)
    assert err.value.response.status_code == 409
    api.upload_file(path_or_fileobj=b"hi\n", path_in_repo="a.txt", repo_id=hub_repo_id)
    kw = {"endpoint": hub.url, "cache_dir": tmp_path / "cache"}
    with pytest.raises(RevisionNotFoundError):
        hf_hub_download(hub_repo_id, "a.txt", revision="nope", **kw)
    with pytest.raises(EntryNotFoundError):
        hf_hub_download(hub_repo_id, "missing.txt", **kw)
    with pytest.raises(RepositoryNotFoundError):
        hf_hub_download("sambar-test/does-not-exist", "a.txt", **kw)
    with pytest.raises(RevisionNotFoundError):
        api.repo_info(hub_repo_id, revision="nope")


def test_model_card_upload_goes_through_validate_yaml(hub, api, hub_repo_id) -> None:
    api.create_repo(hub_repo_id)
    card = "---\nlibrary_name: sambar-artifacts\ntags:\n- sambar\n---\n# Card\n"
    api.upload_file(path_or_fileobj=card.encode(), path_in_repo="README.md", repo_id=hub_repo_id)
    assert any(r["path"] == "/api/validate-yaml" for r in hub.requests)
    assert "README.md" in hub.files(hub_repo_id)


def test_private_repo_right_wrong_and_missing_token(hub, api, hub_repo_id, tmp_path) -> None:
    api.create_repo(hub_repo_id, private=True)
    api.upload_file(path_or_fileobj=os.urandom(2000), path_in_repo="model.safetensors", repo_id=hub_repo_id)
    assert api.repo_info(hub_repo_id).private is True
    kw = {"endpoint": hub.url, "cache_dir": tmp_path / "cache"}

    # Right token: reads work (the LFS file comes through a signed storage link).
    assert Path(hf_hub_download(hub_repo_id, "model.safetensors", token=hub.token, **kw)).stat().st_size == 2000
    # Missing token: the repo looks like it does not exist.
    with pytest.raises(RepositoryNotFoundError):
        HfApi(endpoint=hub.url, token=False).repo_info(hub_repo_id)
    with pytest.raises(RepositoryNotFoundError):
        snapshot_download(hub_repo_id, token=False, endpoint=hub.url, cache_dir=tmp_path / "fresh")
    # Observed: with the repo already in the cache, a tokenless snapshot_download returns the
    # cached snapshot instead of raising.
    assert Path(snapshot_download(hub_repo_id, token=False, **kw), "model.safetensors").exists()
    # Wrong token: 401 "Invalid credentials", which the client does not disguise as not-found.
    wrong = HfApi(endpoint=hub.url, token="hf_wrong_token")
    with pytest.raises(HfHubHTTPError) as err:
        wrong.repo_info(hub_repo_id)
    assert not isinstance(err.value, RepositoryNotFoundError)
    assert err.value.response.status_code == 401
    assert "Invalid credentials" in str(err.value)

    # Writes with a wrong token, a read-only token or none are refused and change nothing.
    head = hub.head(hub_repo_id)
    for token in ("hf_wrong_token", hub.read_token, False):
        with pytest.raises(HfHubHTTPError) as err:
            HfApi(endpoint=hub.url, token=token).upload_file(
                path_or_fileobj=b"evil", path_in_repo="evil.txt", repo_id=hub_repo_id
            )
        assert err.value.response.status_code in (401, 403, 404)
    assert hub.head(hub_repo_id) == head
    assert "evil.txt" not in hub.files(hub_repo_id)


def test_corrupted_download_is_not_caught_by_the_client(hub, api, hub_repo_id, tmp_path) -> None:
    """Observed: the client checks only the size of an LFS download, never its sha256.

    A flipped byte under the right ETag and size is stored in the cache (under the blob named by
    the expected sha256!) and returned as if it were good. Integrity is therefore the caller's job:
    sambar_artifacts.hub verifies every file against the manifest after download.
    """
    weights = os.urandom(100_000)
    api.create_repo(hub_repo_id)
    api.upload_file(path_or_fileobj=weights, path_in_repo="model.safetensors", repo_id=hub_repo_id)
    api.upload_file(path_or_fileobj=b"plain text\n", path_in_repo="notes.txt", repo_id=hub_repo_id)
    hub.corrupt_downloads = True
    path = hf_hub_download(hub_repo_id, "model.safetensors", endpoint=hub.url, cache_dir=tmp_path / "cache")
    data = Path(path).read_bytes()
    assert len(data) == len(weights)
    assert data != weights
    assert hashlib.sha256(data).hexdigest() != hashlib.sha256(weights).hexdigest()
    # The poisoned cache entry is named after the sha256 it does not have.
    assert Path(os.path.realpath(path)).name == hashlib.sha256(weights).hexdigest()
    # Regular (non-LFS) files are served from the Hub itself and are not corrupted.
    plain = hf_hub_download(hub_repo_id, "notes.txt", endpoint=hub.url, cache_dir=tmp_path / "cache")
    assert Path(plain).read_bytes() == b"plain text\n"


def test_dropped_upload_is_retried_by_the_client(hub, api, hub_repo_id, tmp_path) -> None:
    api.create_repo(hub_repo_id)
    src = make_folder(tmp_path / "src", os.urandom(400_000))
    hub.drop_upload_after_bytes = 100_000
    hub.drop_upload_limit = 1
    info = api.upload_folder(folder_path=src, repo_id=hub_repo_id)
    assert hub.uploads_dropped == 1
    assert [r["status"] for r in hub.requests if r["method"] == "PUT"][-2:] == [-1, 200]
    assert hub.head(hub_repo_id) == info.oid
    got = hf_hub_download(hub_repo_id, "model.safetensors", endpoint=hub.url, cache_dir=tmp_path / "cache")
    assert sha256_file(got) == sha256_file(src / "model.safetensors")


def test_dropped_upload_gives_clear_error_and_no_half_commit(hub, api, hub_repo_id, tmp_path) -> None:
    api.create_repo(hub_repo_id)
    head, commits = hub.head(hub_repo_id), hub.commit_count(hub_repo_id)
    src = make_folder(tmp_path / "src", os.urandom(400_000))
    (src / "small.safetensors").write_bytes(os.urandom(10_000))  # under the cut: uploads fine
    hub.drop_upload_after_bytes = 100_000
    # A cut link is spent, so the client's retry fails fast (403) instead of backing off ~23 s.
    hub.upload_links_single_use = True
    started = time.monotonic()
    with pytest.raises(Exception) as err:
        api.upload_folder(folder_path=src, repo_id=hub_repo_id)
    assert time.monotonic() - started < 10
    assert "model.safetensors" in str(err.value)  # the client names the file that failed
    # Nothing became visible: same head, same commit count, no new file at main.
    assert hub.head(hub_repo_id) == head
    assert hub.commit_count(hub_repo_id) == commits
    assert set(hub.files(hub_repo_id)) == {".gitattributes"}
    # The small LFS object did reach storage, but no commit references it.
    small_sha = sha256_file(src / "small.safetensors")
    assert os.path.exists(hub.blob_path(small_sha))

    # Once the network is healthy the same push succeeds and dedupes what was already stored.
    hub.reset_faults()
    info = api.upload_folder(folder_path=src, repo_id=hub_repo_id)
    assert set(hub.files(hub_repo_id, info.oid)) >= {"model.safetensors", "small.safetensors", "sambar.json"}


def test_unknown_route_is_a_loud_404_and_is_logged(hub_server) -> None:
    seen = len(hub_server.unknown_routes)
    api = HfApi(endpoint=hub_server.url, token=hub_server.token)
    with pytest.raises(HfHubHTTPError) as err:
        api.dataset_info("sambar-test/some-dataset")
    assert err.value.response.status_code == 404
    assert "unknown route" in str(err.value)
    with pytest.raises(urllib.error.HTTPError) as raw:
        urllib.request.urlopen(f"{hub_server.url}/api/no/such/route")
    assert raw.value.code == 404 and b"unknown route GET /api/no/such/route" in raw.value.read()
    new = hub_server.unknown_routes[seen:]
    assert new == ["GET /api/datasets/sambar-test/some-dataset", "GET /api/no/such/route"]
    del hub_server.unknown_routes[seen:]  # expected ones: keep the log clean for the other tests


def test_resolve_headers_and_range(hub, api, hub_repo_id) -> None:
    weights = bytes(range(256)) * 40
    api.create_repo(hub_repo_id)
    info = api.upload_file(path_or_fileobj=weights, path_in_repo="model.safetensors", repo_id=hub_repo_id)
    api.upload_file(path_or_fileobj=b"0123456789", path_in_repo="digits.txt", repo_id=hub_repo_id)
    head = hub.head(hub_repo_id)

    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *args, **kwargs):
            return None

    opener = urllib.request.build_opener(NoRedirect)
    req = urllib.request.Request(f"{hub.url}/{hub_repo_id}/resolve/main/model.safetensors", method="HEAD")
    with pytest.raises(urllib.error.HTTPError) as redirect:
        opener.open(req)
    h = redirect.value.headers
    assert redirect.value.code == 302
    assert h["X-Repo-Commit"] == head and h["X-Linked-Size"] == str(len(weights))
    assert h["X-Linked-Etag"] == f'"{hashlib.sha256(weights).hexdigest()}"'
    assert info.oid != head  # the tree moved on with digits.txt

    req = urllib.request.Request(f"{hub.url}/{hub_repo_id}/resolve/main/digits.txt", headers={"Range": "bytes=3-5"})
    with urllib.request.urlopen(req) as resp:
        assert resp.status == 206 and resp.read() == b"345"
        assert resp.headers["Content-Range"] == "bytes 3-5/10"
        assert resp.headers["X-Repo-Commit"] == head
    storage = h["Location"]
    with urllib.request.urlopen(urllib.request.Request(storage, headers={"Range": "bytes=1000-"})) as resp:
        assert resp.status == 206 and resp.read() == weights[1000:]
    tampered = storage.replace("sig=", "sig=0")
    with pytest.raises(urllib.error.HTTPError) as denied:
        urllib.request.urlopen(tampered)
    assert denied.value.code == 403
