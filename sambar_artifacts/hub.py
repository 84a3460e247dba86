"""Bundles on the Hugging Face Hub: push, pull, importance-only bundles, integrity.

A bundle directory is pushed as one commit of a model repo (``ORG/NAME``) and pulled back into a
directory. Integrity is checked here, not left to the client: ``huggingface_hub`` checks only the
size of a download, never its sha256 (tests/test_hubserver.py shows a flipped byte going
straight into the cache), so :func:`pull` checks every file against the manifest's size and
sha256 and refuses the bundle, naming the file, before anything appears in the target directory.

Re-pushing unchanged files costs no upload: the Hub's preupload answer carries the remote oid of
each file and the client drops files whose sha256 (LFS) or git sha1 (small files) match, and the
LFS batch answer has no upload action for content the repo already stores.

Tokens are never handled here beyond passing ``token`` through: ``None`` lets the client use
``HF_TOKEN`` or its login cache (``hf auth login``). Online, every pull first asks the Hub to
resolve the revision, so the Hub decides access even for files already in the cache (a private
repo pulled once with a token is not pulled again without one); ``HF_HUB_OFFLINE=1`` is the only
way to use the Hub cache alone.

``huggingface_hub`` is imported lazily, inside the functions, so that importing this module (or
the CLI) does not freeze the client's environment-derived settings early.
"""

# Over 600 lines: the one module that talks to the network (tests/test_layout.py), so push, pull,
# importance-only bundles and their integrity checks against the manifest stay in it together.

from __future__ import annotations

import contextlib
import copy
import functools
import logging
import os
import re
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

from .atomic import atomic_dir, check_replaceable, output_lock
from .bundle import Bundle, _dir_id, _write_card_and_manifest, card_and_manifest_bytes, not_a_bundle
from .constants import CARD_NAME, MANIFEST_NAME
from .errors import BundleError, HubError, SambarError
from .spec import loads_manifest, parse_manifest, public_manifest
from .bounded import CONFIG_MAX_BYTES, MANIFEST_MAX_BYTES, open_regular, read_limited
from .file_check import FileCheck, check_file, check_path, each_in_threads
from .tensor_read import os_reason, sha256_file

if TYPE_CHECKING:
    from huggingface_hub import CommitInfo, HfApi

logger = logging.getLogger(__name__)

# The Hub's rules for a repo id: ORG/NAME, each part starting with a letter or digit, made of
# letters, digits, '-', '_', '.', at most 96 characters, without '--' or '..'.
_PART = r"[A-Za-z0-9][A-Za-z0-9._-]{0,95}"
_REPO_ID = re.compile(rf"^{_PART}/{_PART}$")
_HEX40 = re.compile(r"^[0-9a-f]{40}$")

# Files a bundle may contain; stale ones of these are deleted from the repo on push.
_BUNDLE_FILE = re.compile(
    r"^(sambar\.json|README\.md|(model|importance)(-\d{5}-of-\d{5})?\.safetensors|(model|importance)\.safetensors\.index\.json)$"
)




# --------------------------------------------------------------------------------------------
# arguments


def check_repo_id(repo_id: str) -> str:
    """Return ``repo_id`` if it is a valid ``ORG/NAME``; raise a one-line :class:`HubError` if not."""
    if not isinstance(repo_id, str) or not _REPO_ID.match(repo_id) or "--" in repo_id or ".." in repo_id:
        raise HubError(
            f"repo id {repo_id!r}: expected ORG/NAME (letters, digits, '-', '_', '.'; "
            "each part at most 96 characters, no '--' or '..')"
        )
    if repo_id.endswith(".git"):
        raise HubError(f"repo id {repo_id!r}: must not end in '.git'")
    return repo_id


def names_hub_repo(text: str | os.PathLike[str]) -> bool:
    """Whether an argument that may be a local path or ``ORG/NAME[@REVISION]`` names a Hub repo.

    Local comes first: a path that exists, or is spelled as a path (``./``, ``../``, ``/``,
    ``~``), is local, so a mistyped local path is never sent to the Hub.
    """
    t = os.fspath(text)
    if t.startswith(("./", "../", "/", "~", ".\\")) or t in (".", "..") or os.path.lexists(t):
        return False
    repo, sep, rev = t.partition("@")
    return bool(_REPO_ID.match(repo)) and "--" not in repo and ".." not in repo and (not sep or bool(rev))


def parse_repo_ref(ref: str) -> tuple[str, str | None]:
    """Split ``ORG/NAME[@REVISION]`` into the repo id and the revision (None when absent)."""
    repo_id, sep, revision = ref.partition("@")
    if sep and not revision:
        raise HubError(f"{ref!r}: empty revision after '@' (expected ORG/NAME@REVISION)")
    return check_repo_id(repo_id), (revision or None)


def _check_rel(path: str, where: str) -> str:
    # A manifest from the Hub is untrusted: never let a path name something outside the bundle.
    if not path or path.startswith("/") or "\\" in path or ".." in path.split("/") or os.path.isabs(path):
        raise BundleError(f"{where}: file entry {path!r} points outside the bundle")
    return path


_URL_QUERY = re.compile(r"(https?://[^\s?#]+)\?[^\s]*")


def _one_line(text: object, limit: int = 300) -> str:
    # Query strings of storage links carry signatures: keep them out of messages and logs.
    line = _URL_QUERY.sub(r"\1?...", " ".join(str(text).split()))
    return line if len(line) <= limit else line[: limit - 3] + "..."


# --------------------------------------------------------------------------------------------
# errors from the client, as one line


@contextlib.contextmanager
def _hub_errors(repo_id: str, revision: str | None, action: str) -> Iterator[None]:
    """Turn the client's exceptions (which differ a little between majors) into :class:`HubError`."""
    from huggingface_hub import errors as hf_errors

    at = f"{repo_id}@{revision}" if revision else repo_id
    try:
        yield
    except SambarError:
        raise
    except hf_errors.RevisionNotFoundError:
        raise HubError(f"{repo_id}: revision {revision!r} does not exist") from None
    except hf_errors.RepositoryNotFoundError:
        raise HubError(
            f"{repo_id}: repository not found (if it is private, set HF_TOKEN or run 'hf auth login')"
        ) from None
    except hf_errors.LocalEntryNotFoundError as exc:
        raise HubError(
            f"{at}: {action} needs the Hub, and the files are not in the local cache "
            f"(HF_HUB_OFFLINE is set or the Hub is unreachable: {_one_line(exc, 160)})"
        ) from None
    except hf_errors.HfHubHTTPError as exc:
        status = exc.response.status_code if exc.response is not None else None
        if status == 401 and "Invalid credentials" in str(exc):
            raise HubError(f"{repo_id}: the Hub refused the token (401 invalid credentials); check HF_TOKEN or 'hf auth login'") from None
        if status == 401:
            raise HubError(f"{repo_id}: {action} needs a token (401); set HF_TOKEN or run 'hf auth login'") from None
        if status == 403:
            raise HubError(f"{repo_id}: the token may not {action} here (403 forbidden; a write token is needed to push)") from None
        if status == 412:
            raise HubError(f"{at}: the branch moved while pushing (another push landed first); push again") from None
        raise HubError(f"{at}: {action} failed: {_one_line(exc)}") from None
    except (OSError, RuntimeError, ValueError) as exc:
        # Network errors (httpx in 1.x, httpx2 in 2.x) and the client's "Error while uploading".
        cause = exc.__cause__ or exc.__context__
        extra = f" ({type(cause).__name__}: {_one_line(cause, 160)})" if cause is not None else ""
        raise HubError(f"{at}: {action} failed: {type(exc).__name__}: {_one_line(exc, 200)}{extra}") from None
    except Exception as exc:
        if type(exc).__module__.split(".")[0] in ("httpx", "httpx2", "httpcore", "httpcore2"):
            raise HubError(f"{at}: {action} failed: {type(exc).__name__}: {_one_line(exc, 200)}") from None
        raise


def _api(token: str | bool | None, endpoint: str | None) -> HfApi:
    from huggingface_hub import HfApi

    return HfApi(endpoint=endpoint, token=token)


def _offline() -> bool:
    from huggingface_hub import constants

    return bool(getattr(constants, "HF_HUB_OFFLINE", False))


def _resolve_online(repo_id: str, revision: str | None, token: str | bool | None, endpoint: str | None,
                    repo_type: str = "model", action: str = "pull") -> str | None:
    """Ask the Hub which commit ``revision`` is, unless ``HF_HUB_OFFLINE`` is set (then ``None``).

    Files pinned to a commit are served from the cache without a request, so without this a
    private repo once pulled with a token could be pulled again without one. Online, the Hub
    decides access every time; ``HF_HUB_OFFLINE=1`` is the only way to use the cache alone.
    """
    if _offline():
        return None
    with _hub_errors(repo_id, revision, action):
        return _api(token, endpoint).repo_info(repo_id, revision=revision, repo_type=repo_type).sha


def _git_blob_sha1(data: bytes) -> str:
    import hashlib

    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def _same_remote(remote: Any, local: bytes | BinaryIO, sha256: str | None) -> bool:
    """Whether a remote file (a ``RepoFile``) already holds these bytes (LFS sha256 or git blob id);
    ``local`` is the bytes or an open file (read from its start, left there)."""
    import hashlib

    size = len(local) if isinstance(local, bytes) else os.fstat(local.fileno()).st_size
    if getattr(remote, "size", None) != size:
        return False
    lfs = getattr(remote, "lfs", None)
    if lfs is None or sha256 is None:
        if not isinstance(local, bytes):
            local.seek(0)
            data = local.read(size)
            local.seek(0)
        else:
            data = local
        if lfs is None:
            return getattr(remote, "blob_id", None) == _git_blob_sha1(data)
        sha256 = hashlib.sha256(data).hexdigest()
    return getattr(lfs, "sha256", None) == sha256


# --------------------------------------------------------------------------------------------
# push


def _check_pin(api: HfApi, ref: dict[str, Any]) -> None:
    """Refuse to push an importance-only bundle whose pinned weights the Hub does not have."""
    from huggingface_hub.hf_api import RepoFile

    repo, rev = ref["repo_id"], ref["revision"]
    with _hub_errors(repo, rev, "check the pinned weights"):
        infos = api.get_paths_info(
            repo, [f["path"] for f in ref["files"]], revision=rev, repo_type=ref.get("repo_type") or "model"
        )
    found = {i.path: i for i in infos if isinstance(i, RepoFile)}
    for entry in ref["files"]:
        info = found.get(entry["path"])
        if info is None:
            raise BundleError(f"weights.ref: {repo}@{rev} has no file {entry['path']!r}")
        if info.size != entry["size"]:
            raise BundleError(f"weights.ref: {repo}@{rev}: {entry['path']} is {info.size} bytes, the pin says {entry['size']}")
        lfs = getattr(info, "lfs", None)
        if lfs is not None and getattr(lfs, "sha256", None) not in (None, entry["sha256"]):
            raise BundleError(f"weights.ref: {repo}@{rev}: {entry['path']} has sha256 {lfs.sha256}, the pin says {entry['sha256']}")


def push_to_hub(
    bundle_or_path: Bundle | str | os.PathLike[str],
    repo_id: str,
    revision: str | None = None,
    private: bool = False,
    message: str | None = None,
    tag: str | None = None,
    token: str | None = None,
    *,
    endpoint: str | None = None,
    local_paths: bool = False,
) -> CommitInfo:
    """Push a saved bundle to a Hub model repo as one commit.

    The bundle is verified first (a bundle that fails :meth:`Bundle.verify` is refused). The repo
    is created if needed; a ``revision`` other than ``main`` is a branch, created from ``main`` if
    it does not exist. The commit adds every file the manifest lists plus ``sambar.json``, deletes
    bundle files of an earlier push that this bundle no longer has (e.g. old shards), and is
    made on top of the head it was computed from, so a concurrent push makes it fail rather than
    mix two bundles. Unchanged files are not uploaded again; when nothing changed (every file
    matches the head by sha256 or git blob id), no commit is made and the head is returned.

    The published manifest leaves out ``lineage.source`` (where a local copy was pulled from)
    and, unless ``local_paths``, reduces local paths (demo directories, init's checkpoint, merge
    inputs) to their last component; neither is part of the content id, so the id is the same.
    Pushing back a pulled, unchanged bundle therefore makes no commit.

    Args:
        bundle_or_path: A saved :class:`Bundle` or a bundle directory.
        repo_id: ``ORG/NAME``.
        revision: Branch to push to (default ``main``).
        private: Create the repo private. An existing public repo is refused rather than
            published to (change its visibility on the Hub first).
        message: Commit message (default: names the content id and the task count).
        tag: Also tag the commit. A tag that exists is refused before anything is committed,
            unless it already names the head and the push changes nothing.
        token: A Hub token; ``None`` uses ``HF_TOKEN`` or the login cache.
        endpoint: Hub URL (default: the client's, ``HF_ENDPOINT``).
        local_paths: Publish local paths as they are in the manifest.

    Returns:
        The client's ``CommitInfo`` (``.oid`` is the commit id, ``.commit_url`` its page).

    Raises:
        HubError: Bad repo id, refused token, missing branch, network failure.
        BundleError: The bundle fails verification or its pinned weights are not on the Hub.
    """
    check_repo_id(repo_id)
    bundle = bundle_or_path if isinstance(bundle_or_path, Bundle) else Bundle.load(bundle_or_path)
    if bundle.path is None:
        raise BundleError("push_to_hub: the bundle is not saved; save it to a directory first")
    with contextlib.ExitStack() as files:
        held = _verified_files(bundle, files)
        return _push(bundle, held, repo_id, message, revision, tag, private, token, endpoint, local_paths)


# A file of the bundle that is not safetensors (an index) and at most this big is uploaded from the
# bytes verify read, not from its descriptor: the Hub stores such files as they are sent in the
# commit, without checking them against a digest, so they are sent exactly as verified.
_SMALL_FILE_BYTES = 1 << 20


def _verified_files(bundle: Bundle, stack: contextlib.ExitStack) -> dict[str, tuple[BinaryIO, FileCheck]]:
    """Open every file ``bundle`` lists, all from one directory, and verify the bundle from them.

    The files are uploaded from these descriptors, never by path again: an ``--overwrite``
    that replaces the bundle during the push cannot mix the new files into the old manifest
    (after the swap, the old files stay readable through the descriptors). Each file is read
    once, through its descriptor, for its sha256 and its values (:func:`~.file_check.check_file`);
    the client is given those digests instead of hashing every file again, so what it uploads is
    what was verified (the Hub checks each LFS upload against its sha256 too).
    """
    root = Path(bundle.path)
    kinds = bundle.file_kinds()
    for _ in range(3):
        bundle._reload_if_replaced(_dir_id(root))
        start = bundle._dir or _dir_id(root)  # the directory the manifest was read from
        held: dict[str, BinaryIO] = {}
        try:
            for entry in bundle.manifest.files:
                held[entry["path"]] = stack.enter_context(open(open_regular(root / entry["path"]), "rb"))
        except OSError:
            pass  # replaced while opening (or missing: verify says which, below)
        if _dir_id(root) == start:
            checked: dict[str, FileCheck] = {}
            with _read_errors(root):
                jobs = [functools.partial(check_file, fh.fileno(), kinds.get(rel), str(root / rel),
                                          keep=0 if rel.endswith(".safetensors") else _SMALL_FILE_BYTES) for rel, fh in held.items()]
                for rel, (result, exc) in zip(held, each_in_threads(jobs)):  # side by side: positional reads
                    if exc is not None:
                        raise exc
                    checked[rel] = result
            problems = bundle._verify(checked)
            if _dir_id(root) == start:
                if problems:
                    more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
                    raise BundleError(f"{root}: refusing to push a bundle that fails verify: {problems[0]}{more}")
                return {rel: (fh, checked[rel]) for rel, fh in held.items()}
        for fh in held.values():
            fh.close()
    raise BundleError(f"{root}: the bundle was replaced three times while pushing; nothing was pushed, push again")


@contextlib.contextmanager
def _read_errors(root: Path) -> Iterator[None]:
    try:
        yield
    except OSError as exc:
        raise BundleError(f"{root}: cannot read the bundle ({os_reason(exc)}); nothing was pushed") from None


def _verified_add(path_in_repo: str, fh: BinaryIO, check: FileCheck) -> Any:
    """A ``CommitOperationAdd`` of an open file whose sha256 verify computed: the client takes the
    digest instead of reading the whole file to hash it again (it reads the file once, to upload
    it). A small file goes as the bytes that were verified."""
    from huggingface_hub import CommitOperationAdd
    from huggingface_hub.lfs import UploadInfo

    if check.data is not None:
        return CommitOperationAdd(path_in_repo=path_in_repo, path_or_fileobj=check.data)
    op = CommitOperationAdd(path_in_repo=path_in_repo, path_or_fileobj=b"")  # validated and sized from nothing
    fh.seek(0)
    op.path_or_fileobj = fh
    op.upload_info = UploadInfo(size=check.size, sample=os.pread(fh.fileno(), 512, 0), sha256=bytes.fromhex(check.sha256))
    return op


def _push(bundle: Bundle, held: dict[str, tuple[BinaryIO, FileCheck]], repo_id: str, message: str | None, revision: str | None,
          tag: str | None, private: bool, token: str | None, endpoint: str | None, local_paths: bool) -> Any:
    from huggingface_hub import CommitOperationAdd, CommitOperationDelete
    from huggingface_hub.hf_api import RepoFile

    root = Path(bundle.path)
    # What is published: this bundle's manifest without where it was pulled from, and without
    # local paths unless asked (both outside the content id), with the card rendered from it.
    data = public_manifest(bundle.manifest.data, local_paths=local_paths)
    card_bytes, manifest_bytes = card_and_manifest_bytes(data)
    branch = revision or "main"
    api = _api(token, endpoint)
    ref = data["weights"]["ref"]
    if ref:
        _check_pin(api, ref)

    with _hub_errors(repo_id, branch, "push"):
        api.create_repo(repo_id, private=private, exist_ok=True)
        if private and not api.repo_info(repo_id).private:
            raise HubError(f"{repo_id}: exists and is public; refusing --private push (make the repo private on the Hub first)")
        if branch != "main":
            api.create_branch(repo_id, branch=branch, exist_ok=True)
        head = api.repo_info(repo_id, revision=branch).sha
        remote = {f.path: f for f in api.list_repo_tree(repo_id, revision=head, recursive=True) if isinstance(f, RepoFile)}
        sha = {e["path"]: e["sha256"] for e in data["files"]}
        content: dict[str, bytes | BinaryIO] = {p: fh if chk.data is None else chk.data for p, (fh, chk) in held.items() if p in sha}
        content[CARD_NAME] = card_bytes
        content[MANIFEST_NAME] = manifest_bytes
        stale = [p for p in remote if p not in content and _BUNDLE_FILE.match(p)]
        unchanged = not stale and all(
            p in remote and _same_remote(remote[p], c, sha.get(p) if p != CARD_NAME else None) for p, c in content.items()
        )
        tags = {t.name: t.target_commit for t in api.list_repo_refs(repo_id).tags} if tag else {}
        # A tag is checked before anything is committed: an existing tag is only fine when it
        # already names the head and this push changes nothing.
        if tag and tag in tags and not (unchanged and tags[tag] == head):
            raise HubError(f"{repo_id}: tag {tag!r} already exists at commit {tags[tag][:12]}; choose another tag (nothing was pushed)")
        # The commit is asked for even when nothing changed, so the Hub still checks write
        # access; the client then uploads nothing and makes no commit (it returns the head).
        # Files go with the digests verify read from their descriptors (it refused any that differ
        # from the manifest); the card and manifest as the bytes rendered here.
        rendered = (CARD_NAME, MANIFEST_NAME)
        ops: list[Any] = [CommitOperationAdd(path_in_repo=p, path_or_fileobj=c) if p in rendered else _verified_add(p, *held[p])
                          for p, c in content.items()]
        for op in ops:
            if op.path_in_repo in sha and op.upload_info.sha256.hex() != sha[op.path_in_repo]:  # verify refused such a file already
                raise BundleError(f"{root / op.path_in_repo}: changed while pushing (sha256 differs from the manifest); nothing was pushed")
        ops += [CommitOperationDelete(path_in_repo=p) for p in stale]
        tc = data["task_count"]
        default = f"SAMBAR bundle {str(data['content_id'])[:19]} ({tc['pretrain']}+{tc['finetune']} tasks)"
        info = api.create_commit(
            repo_id,
            operations=ops,
            commit_message=message or default,
            revision=branch,
            parent_commit=head,
        )
        if info.oid == head:
            logger.info("%s@%s already holds this bundle (commit %s); nothing uploaded", repo_id, branch, head)
        if tag and tag not in tags:
            _tag_after_commit(api, repo_id, tag, info.oid)
        elif tag and tags[tag] != info.oid:  # only if the client committed what looked unchanged
            raise HubError(f"{repo_id}: tag {tag!r} already exists at commit {tags[tag][:12]}; choose another tag")
    return info


def _tag_after_commit(api: HfApi, repo_id: str, tag: str, oid: str) -> None:
    """Tag the commit just made. If another client created the tag meanwhile, say what happened:
    the commit landed either way (it names the commit if the tag is ours after all)."""
    from huggingface_hub import errors as hf_errors

    try:
        api.create_tag(repo_id, tag=tag, revision=oid)
        return
    except hf_errors.HfHubHTTPError as exc:
        status = exc.response.status_code if exc.response is not None else None
        if status != 409:
            raise
    tags = {t.name: t.target_commit for t in api.list_repo_refs(repo_id).tags}
    if tags.get(tag) == oid:
        return  # another push of this same commit tagged it first
    raise HubError(
        f"{repo_id}: the bundle was pushed (commit {oid[:12]}), but tag {tag!r} was created meanwhile by another "
        f"client at commit {str(tags.get(tag))[:12]}; the commit is not tagged (tag it under another name)"
    )


# --------------------------------------------------------------------------------------------
# pull


def _purge_cached(path: str) -> None:
    """Remove a bad download from the Hub cache (the symlink and the blob it points to)."""
    real = os.path.realpath(path)
    for p in {path, real}:
        with contextlib.suppress(FileNotFoundError):
            os.remove(p)


def _check_download_size(path: str, entry: dict[str, Any], where: str) -> None:
    """Refuse a download whose size is not the manifest's (and purge it from the cache)."""
    size = os.path.getsize(path)
    if size != entry["size"]:
        _purge_cached(path)
        raise BundleError(f"{where}: downloaded {size} bytes, the manifest says {entry['size']}; refusing the bundle")


def _check_digest(path: str, digest: str, entry: dict[str, Any], where: str) -> None:
    """Refuse a download whose sha256 (``digest``, as read) is not the manifest's; purge it from the cache."""
    if digest != entry["sha256"]:
        _purge_cached(path)
        raise BundleError(
            f"{where}: sha256 of the download is {digest}, the manifest says {entry['sha256']}; "
            "refusing the bundle (the bad copy was removed from the cache)"
        )


def _verify_download(path: str, entry: dict[str, Any], where: str) -> None:
    """Check a downloaded file's size and sha256 against ``entry``; purge it from the cache if bad."""
    _check_download_size(path, entry, where)
    _check_digest(path, sha256_file(Path(path)), entry, where)


def _byte_cap(limit: int, where: str) -> type:
    """A progress-bar class for ``hf_hub_download`` that aborts a download over ``limit`` bytes.

    The client streams whatever the server sends to a temporary file in the cache and compares
    sizes only at the end, so an endless or huge reply would fill the disk first. The bar is
    built once the reply's headers are in (a declared size over the limit is refused before any
    byte of the body) and sees every chunk; raising from it ends the transfer, and the client
    removes its temporary file.
    """
    from huggingface_hub.utils import tqdm as hf_tqdm

    def refuse(what: str) -> HubError:
        return HubError(f"{where}: {what}; download stopped, nothing kept")

    class ByteCap(hf_tqdm):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            total = kwargs.get("total")
            # A declared size binds the reply too: a server that says N bytes and sends more is cut at N.
            self._cap = min(limit, total) if isinstance(total, int) and total >= 0 else limit
            self._got = int(kwargs.get("initial") or 0)
            if isinstance(total, int) and total > limit:
                self.close()
                raise refuse(f"the Hub sends {total} bytes, over the {limit}-byte limit for this file")

        def update(self, n: float | None = 1) -> bool | None:
            self._got += int(n or 0)
            if self._got > self._cap:
                said = "the size the Hub declared" if self._cap < limit else "the limit for this file"
                raise refuse(f"the Hub sent more than {self._cap} bytes, {said}")
            return super().update(n)

    return ByteCap


def _download(repo_id: str, filename: str, revision: str | None, *, token: str | bool | None, endpoint: str | None,
              cache_dir: str | os.PathLike[str] | None, repo_type: str = "model", limit: int | None = None,
              sha256: str | None = None) -> str:
    """``hf_hub_download``; with ``limit``, a reply over ``limit`` bytes is stopped as it streams.

    With ``sha256`` (a file the manifest names by its digest, fetched at a commit), the file is
    first brought into the cache's blob by :func:`_resume_blob`, which resumes what a killed pull
    left; the client then only links it into the snapshot."""
    from huggingface_hub import hf_hub_download

    at = revision[:12] if revision and _HEX40.match(revision) else revision or "main"
    cap = None if limit is None else _byte_cap(limit, f"{repo_id}@{at}: {filename}")
    if sha256 is not None and limit is not None and revision and _HEX40.match(revision) and not _offline():
        _resume_blob(repo_id, filename, revision, sha256, limit, cap, token=token, endpoint=endpoint, cache_dir=cache_dir, repo_type=repo_type)
    return hf_hub_download(
        repo_id, filename, revision=revision, repo_type=repo_type, token=token, endpoint=endpoint, cache_dir=cache_dir,
        tqdm_class=cap,
    )


_PARTIAL_SUFFIX = ".sambar-partial"
_chunking_lock = threading.Lock()
_unchunked = 0  # downloads in progress with the client's chunk size switched off
_saved_chunk_size: Any = None


@contextlib.contextmanager
def _reads_as_they_come(constants: Any) -> Iterator[None]:
    """``http_get`` with ``constants.DOWNLOAD_CHUNK_SIZE = None`` while the block runs.

    The client streams a body through httpx's ``iter_bytes(chunk_size=10 MiB)``, which gathers
    every 64 KiB socket read in a ``BytesIO`` and slices 10 MiB chunks out of it: 1.6 CPU s per GB
    in a profile of a 0.8 GB pull (docs/benchmarks-scale.md), more than writing the file costs.
    Without a chunk size each read goes to the file as it comes. Both majors read the constant at
    call time; a download another thread runs meanwhile only gets smaller writes.
    """
    global _unchunked, _saved_chunk_size
    if not hasattr(constants, "DOWNLOAD_CHUNK_SIZE"):
        yield
        return
    with _chunking_lock:
        if _unchunked == 0:
            _saved_chunk_size = constants.DOWNLOAD_CHUNK_SIZE
            constants.DOWNLOAD_CHUNK_SIZE = None
        _unchunked += 1
    try:
        yield
    finally:
        with _chunking_lock:
            _unchunked -= 1
            if _unchunked == 0:
                constants.DOWNLOAD_CHUNK_SIZE = _saved_chunk_size


def _resume_blob(repo_id: str, filename: str, commit: str, sha256: str, size: int, cap: type | None, *,
                 token: str | bool | None, endpoint: str | None, cache_dir: str | os.PathLike[str] | None,
                 repo_type: str) -> None:
    """Download ``filename`` into the Hub cache's blob ``blobs/<sha256>``, resuming a partial file.

    huggingface_hub 2.x downloads into a process-unique ``<etag>.<uuid>.incomplete`` file that
    only the same process resumes, so a killed pull started a 14 GB file again from byte 0 and
    left the partial file in the cache. Here the partial file has one name per blob
    (``<sha256>.sambar-partial``), written under the client's own lock for that blob, and a rerun
    asks only for the rest (a ranged request); the client's orphaned partial files of that blob
    are removed under the same lock. The cache keeps its layout, so the client then finds the
    blob, links it into the snapshot, and offline pulls see it. Only a file whose Hub etag is the
    manifest's digest and size (an LFS file) is fetched this way; anything else is left to the
    client. The pull checks the blob's sha256 afterwards, as for any download, and purges a bad one.
    """
    from urllib.parse import urlsplit

    from huggingface_hub import constants, get_hf_file_metadata, hf_hub_url
    from huggingface_hub.file_download import http_get, is_xet_available, repo_folder_name  # in 1.x and 2.x alike
    from huggingface_hub.utils import WeakFileLock, build_hf_headers

    url = hf_hub_url(repo_id, filename, revision=commit, repo_type=repo_type, endpoint=endpoint)
    meta = get_hf_file_metadata(url, token=token, endpoint=endpoint)
    if meta.etag != sha256 or meta.size != size or (meta.xet_file_data is not None and is_xet_available()):
        return  # not the manifest's LFS file, or hf_xet's (chunked, with its own cache): the client's
    folder = repo_folder_name(repo_id=repo_id, repo_type=repo_type)
    cache = Path(cache_dir if cache_dir is not None else constants.HF_HUB_CACHE)
    blobs = cache / folder / "blobs"
    blob = blobs / sha256
    if blob.exists():
        return
    headers = build_hf_headers(token=token)
    if meta.xet_file_data is None and meta.location != url:
        if urlsplit(meta.location).netloc != urlsplit(url).netloc:
            headers.pop("authorization", None)  # a signed CDN address, as the client does
        url = meta.location
    blobs.mkdir(parents=True, exist_ok=True)
    lock = cache / ".locks" / folder / f"{sha256}.lock"
    lock.parent.mkdir(parents=True, exist_ok=True)
    with WeakFileLock(lock):
        if blob.exists():
            return  # another process finished it while this one waited
        for orphan in blobs.glob(f"{sha256}.*.incomplete"):  # the lock is free: no live download owns them
            with contextlib.suppress(FileNotFoundError):
                orphan.unlink()
        partial = blobs / f"{sha256}{_PARTIAL_SUFFIX}"
        fd = os.open(partial, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), 0o644)
        with os.fdopen(fd, "r+b") as f:
            have = os.fstat(fd).st_size
            if have > size:
                f.truncate(0)
                have = 0
            f.seek(have)
            try:
                with _reads_as_they_come(constants):
                    http_get(url, f, resume_size=have, headers=headers, expected_size=size, displayed_filename=filename, tqdm_class=cap)
            except HubError:
                partial.unlink(missing_ok=True)  # refused by the cap: nothing half-written is kept
                raise
            f.flush()
            os.fsync(fd)
        os.replace(partial, blob)


# What a checkpoint repo may give `sambar init`: configs, weights, processor states, the card.
# Nothing else is fetched (no pickled .bin/.pt, no code: nothing in it is imported or run).
CHECKPOINT_SUFFIXES = (".json", ".safetensors", ".md")


def fetch_checkpoint(
    ref: str,
    revision: str | None = None,
    *,
    token: str | bool | None = None,
    endpoint: str | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
) -> Path:
    """A model repo's checkpoint folder (e.g. LeRobot's ``save_pretrained`` layout) from the Hub cache.

    Only the top-level ``.json``, ``.safetensors`` and ``.md`` files are downloaded, at one commit.

    Args:
        ref: ``ORG/NAME`` or ``ORG/NAME@REVISION``.
        revision: Branch, tag or commit, when ``ref`` names none (default ``main``).

    Returns:
        The local snapshot directory holding those files.

    Raises:
        HubError: Bad repo id, unknown repo or revision, refused token, network errors, or a
            repo with no safetensors weights (a pickled checkpoint is never loaded).
    """
    repo_id, rev = parse_repo_ref(ref)
    rev = revision or rev
    commit = _resolve_online(repo_id, rev, token, endpoint, action="fetch the checkpoint") or rev
    with _hub_errors(repo_id, rev, "list the checkpoint"):
        from huggingface_hub.hf_api import RepoFile

        names = sorted(f.path for f in _api(token, endpoint).list_repo_tree(repo_id, revision=commit) if isinstance(f, RepoFile))
    wanted = [n for n in names if "/" not in n and n.endswith(CHECKPOINT_SUFFIXES)]
    if not any(n.endswith(".safetensors") for n in wanted):
        pickles = [n for n in names if n.endswith((".bin", ".pt", ".pth", ".pkl", ".ckpt"))]
        hint = f" (it has {pickles[0]}: pickled checkpoints are never loaded)" if pickles else ""
        raise HubError(f"{repo_id}: no .safetensors weights at the top of the repo{hint}")
    paths = []
    with _hub_errors(repo_id, rev, "download the checkpoint"):
        for name in wanted:
            limit = None if name.endswith(".safetensors") else CONFIG_MAX_BYTES  # configs and the card: capped as they stream
            paths.append(Path(_download(repo_id, name, commit, token=token, endpoint=endpoint, cache_dir=cache_dir, limit=limit)))
    return paths[0].parent


def default_pull_dir(repo_id: str, commit: str) -> Path:
    """Where :func:`pull` puts a bundle when no directory is given: under ``HF_HOME``, per commit."""
    from huggingface_hub import constants

    org, name = repo_id.split("/")
    return Path(constants.HF_HOME) / "sambar" / "bundles" / f"{org}--{name}" / commit


def attach_pinned_weights(
    bundle: Bundle,
    token: str | bool | None = None,
    *,
    endpoint: str | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
) -> Bundle:
    """Fetch the weights an importance-only bundle pins, through the Hub cache, and attach them.

    Each pinned file is downloaded with ``hf_hub_download`` at the pinned revision (so a later
    call, or ``HF_HUB_OFFLINE=1``, is served from the cache) and checked against the pinned size
    and sha256; a bad copy is removed from the cache and refused, naming the file.

    Returns:
        ``bundle``, with its weights attached.

    Raises:
        BundleError: A pinned file does not match its pin, or disagrees with the importance.
        HubError: The pinned repo, revision or file cannot be fetched.
    """
    ref = bundle.manifest.weights_ref
    if not ref:
        return bundle
    files = fetch_pinned_weights(ref, token, endpoint=endpoint, cache_dir=cache_dir)
    bundle.attach_weight_files(files, where=f"weights.ref {ref['repo_id']}@{ref['revision']}")
    return bundle


def fetch_pinned_weights(
    ref: dict[str, Any],
    token: str | bool | None = None,
    *,
    endpoint: str | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
) -> list[Path]:
    """Download and check the files a weights reference pins; return their cached paths.

    Online, the pinned repo is asked for the revision first (see :func:`_resolve_online`), so a
    private base needs a token even when its files are cached.

    Raises:
        BundleError: A pinned file does not match its pin.
        HubError: The pinned repo, revision or file cannot be fetched.
    """
    repo, rev = ref["repo_id"], ref["revision"]
    repo_type = ref.get("repo_type") or "model"
    _resolve_online(repo, rev, token, endpoint, repo_type=repo_type, action="fetch the pinned weights")
    files: list[Path] = []
    for entry in ref["files"]:
        rel = _check_rel(entry["path"], f"weights.ref {repo}@{rev}")
        with _hub_errors(repo, rev, "fetch the pinned weights"):
            path = _download(repo, rel, rev, token=token, endpoint=endpoint, cache_dir=cache_dir, repo_type=repo_type,
                             limit=entry["size"])
        _verify_download(path, entry, f"weights.ref {repo}@{rev}: {rel}")
        if rel.endswith(".safetensors"):
            files.append(Path(path))
    return files


def pull(
    repo_id: str,
    revision: str | None = None,
    local_dir: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
    token: str | None = None,
    *,
    endpoint: str | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
) -> Bundle:
    """Download a bundle from the Hub, verify every file, and write it atomically to a directory.

    The Hub resolves the revision to one commit (and decides access: without ``HF_HUB_OFFLINE``
    a cached private repo still needs a token) and every file is fetched at that commit through
    the Hub cache, then checked against the manifest's size and sha256; an importance-only
    bundle's pinned weights are fetched and checked too. Only when all of that passes is the
    bundle copied into a temporary directory next to the target and renamed into place, with
    ``lineage.source`` set to ``{repo_id, revision, commit}``; on any failure the target is left
    as it was (absent or empty) and a bad download is removed from the cache. The target's
    output lock is held throughout, so two pulls into one directory do not race.

    Args:
        repo_id: ``ORG/NAME``, or ``ORG/NAME@REVISION`` when ``revision`` is not given.
        revision: Branch, tag or commit (default ``main``).
        local_dir: Target directory; it must be absent or empty unless ``overwrite``. Default:
            :func:`default_pull_dir` (reused if that commit was pulled before).
        overwrite: Replace a non-empty ``local_dir`` (atomically).
        token: A Hub token; ``None`` uses ``HF_TOKEN`` or the login cache.
        endpoint: Hub URL (default: the client's, ``HF_ENDPOINT``).
        cache_dir: Hub cache directory (default: the client's).

    Returns:
        The pulled :class:`Bundle`, loaded from the target directory.

    Raises:
        HubError: Bad repo id, missing repo or revision, refused token, non-empty target, network.
        BundleError: A file does not match the manifest, or the bundle fails verification.
    """
    if revision is None:
        repo_id, revision = parse_repo_ref(repo_id)
    check_repo_id(repo_id)
    kw: dict[str, Any] = {"token": token, "endpoint": endpoint, "cache_dir": cache_dir}
    if local_dir is not None:
        with output_lock(local_dir):
            return _pull(repo_id, revision, Path(local_dir), overwrite, kw)
    return _pull(repo_id, revision, None, overwrite, kw)


def _pull(repo_id: str, revision: str | None, target: Path | None, overwrite: bool, kw: dict[str, Any]) -> Bundle:
    if target is not None and (target.exists() or target.is_symlink()):
        if target.is_symlink() or not target.is_dir():
            check_replaceable(target, "bundle")  # a symlink or a file: refused, saying which
        if any(target.iterdir()):
            if not overwrite:
                raise HubError(f"{target}: directory is not empty (pass --overwrite to replace it)")
            check_replaceable(target, "bundle", not_a_bundle)
    token, endpoint, cache_dir = kw["token"], kw["endpoint"], kw["cache_dir"]

    # Online, the Hub decides access first, even when every file is cached; offline, the cache alone.
    _resolve_online(repo_id, revision, token, endpoint)
    with _hub_errors(repo_id, revision, "pull"):
        manifest_path = _download(repo_id, MANIFEST_NAME, revision, **kw, limit=MANIFEST_MAX_BYTES)
    # The cache keeps files under snapshots/<commit>/, so the manifest's folder names the commit
    # the revision resolved to (online and offline alike); everything else is fetched at it.
    commit = Path(manifest_path).parent.name
    if not _HEX40.match(commit):
        with _hub_errors(repo_id, revision, "pull"):
            commit = _api(token, endpoint).repo_info(repo_id, revision=revision).sha
    where = f"{repo_id}@{commit[:12]}"
    try:
        raw = read_limited(manifest_path, MANIFEST_MAX_BYTES)  # checked before reading: no 200 MB manifest in memory
    except OSError as exc:
        raise BundleError(f"{where}/{MANIFEST_NAME}: cannot read the manifest ({os_reason(exc)})") from None
    manifest = parse_manifest(loads_manifest(raw, f"{where}/{MANIFEST_NAME}"), where=f"{where}/{MANIFEST_NAME}")
    if target is None:
        target = default_pull_dir(repo_id, commit)
        if (target / MANIFEST_NAME).is_file():
            bundle = Bundle.load(target)  # written atomically after a full check: only sizes again
            return attach_pinned_weights(bundle, token, endpoint=endpoint, cache_dir=cache_dir)
        with output_lock(target):
            return _pull_into(repo_id, revision, commit, where, manifest, raw, target, False, kw)
    return _pull_into(repo_id, revision, commit, where, manifest, raw, target, overwrite, kw)


def _pull_into(repo_id: str, revision: str | None, commit: str, where: str, manifest: Any, raw: bytes,
               target: Path, overwrite: bool, kw: dict[str, Any]) -> Bundle:
    """Fetch every file (and any pinned weights), stage and check each in one read, then write
    ``target`` in one rename."""
    token, endpoint, cache_dir = kw["token"], kw["endpoint"], kw["cache_dir"]
    cached: dict[str, str] = {}
    for entry in manifest.files:
        rel = _check_rel(entry["path"], f"{where}/{MANIFEST_NAME}")
        with _hub_errors(repo_id, revision, "pull"):
            try:
                cached[rel] = _download(repo_id, rel, commit, **kw, limit=entry["size"], sha256=entry["sha256"])  # no more than the manifest says
            except Exception as exc:
                from huggingface_hub.errors import EntryNotFoundError, LocalEntryNotFoundError

                if isinstance(exc, EntryNotFoundError) and not isinstance(exc, LocalEntryNotFoundError):
                    raise BundleError(f"{where}: {rel} is listed in the manifest but missing from the repo") from None
                raise
        _check_download_size(cached[rel], entry, f"{where}: {rel}")
    # Pinned weights are fetched and checked before anything is written, so a bad base leaves
    # the target as it was.
    pinned = fetch_pinned_weights(manifest.weights_ref, token, endpoint=endpoint, cache_dir=cache_dir) if manifest.weights_ref else []
    kinds = {f: g for g in ("weights", "importance") if manifest.data.get(g) for f in manifest.data[g].get("files") or []}

    # Only what was checked at the start is replaced: an empty directory, or with overwrite a
    # bundle; anything another process put there during the download is left alone.
    with atomic_dir(target, overwrite=overwrite, what="bundle", replaceable=not_a_bundle, empty_ok=True) as tmp:
        checked: dict[str, FileCheck] = {}
        bad: list[BundleError] = []
        for entry in manifest.files:
            (tmp / entry["path"]).parent.mkdir(parents=True, exist_ok=True)
        # Each file's one read (sha256 and values), the files side by side.
        staged_files = each_in_threads([functools.partial(_stage, cached[e["path"]], tmp / e["path"], kinds.get(e["path"])) for e in manifest.files])
        for entry, (result, exc) in zip(manifest.files, staged_files):
            if exc is not None:
                raise exc
            rel = entry["path"]
            checked[rel] = result
            try:
                _check_digest(cached[rel], checked[rel].sha256, entry, f"{where}: {rel}")
            except BundleError as exc:
                bad.append(exc)  # every bad copy is purged from the cache, not only the first
        if bad:
            raise bad[0]
        (tmp / MANIFEST_NAME).write_bytes(raw)
        staged = Bundle.load(tmp)
        if pinned:
            staged.attach_weight_files(pinned, where=f"weights.ref {manifest.weights_ref['repo_id']}@{manifest.weights_ref['revision']}")
        problems = staged.verify(checked=checked)  # every file read once already: only the small checks are left
        if problems:
            more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
            raise BundleError(f"{where}: the pulled bundle fails verify: {problems[0]}{more}")
        data = copy.deepcopy(manifest.data)
        data["lineage"]["source"] = {"repo_id": repo_id, "revision": revision or "main", "commit": commit}
        # lineage.source is not part of the content id: a pulled copy keeps its identity (and
        # push leaves it out again, so pushing the copy back changes nothing).
        _write_card_and_manifest(tmp, data, atomic=False)
    bundle = Bundle.load(target)
    if pinned:
        bundle.attach_weight_files(pinned, where=f"weights.ref {manifest.weights_ref['repo_id']}@{manifest.weights_ref['revision']}")
    return bundle


def _stage(src: str, dest: Path, kind: str | None) -> FileCheck:
    """Put the downloaded file ``src`` (in the Hub cache) at ``dest`` and read it once there.

    A tensor file is hard-linked from the cache's blob, so its bytes are written once (by the
    client's download) and read once (here: sha256 and values); the bundle's files are never
    written in place (and :func:`~.atomic.open_nofollow` refuses to write a file with other
    links), so the link cannot change the cache. Anything else (the card, which the pull
    rewrites, and indexes), and every file where a link cannot be made (the cache on another
    filesystem), is copied in one read that hashes and checks what it writes.
    """
    if kind is not None:
        try:
            os.link(os.path.realpath(src), dest)
        except OSError:
            pass  # another filesystem, or links not allowed: copied below
        else:
            return check_path(dest, kind)
    fd = open_regular(src)
    try:
        out = os.open(dest, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), 0o644)
        try:
            def write(chunk: memoryview) -> None:
                while chunk:
                    chunk = chunk[os.write(out, chunk):]

            return check_file(fd, kind, str(src), sink=write)
        finally:
            os.close(out)
    finally:
        os.close(fd)


def from_pretrained(
    name_or_path: str | os.PathLike[str],
    revision: str | None = None,
    token: str | None = None,
    *,
    local_dir: str | os.PathLike[str] | None = None,
    endpoint: str | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
) -> Bundle:
    """Open a bundle from a local directory or from the Hub (``ORG/NAME[@REVISION]``).

    A local directory is loaded as it is (its pinned weights, if any, are fetched through the
    Hub cache); anything else must be a repo id and is pulled (see :func:`pull`).

    Raises:
        HubError: ``name_or_path`` is neither a directory nor a valid repo id, or the pull fails.
        BundleError: The bundle or its pinned weights fail verification.
    """
    path = Path(name_or_path)
    if path.is_dir():
        bundle = Bundle.load(path)
        if not bundle.has_weights:
            attach_pinned_weights(bundle, token, endpoint=endpoint, cache_dir=cache_dir)
        return bundle
    text = str(name_or_path)
    if path.exists():
        raise HubError(f"{text}: is a file; expected a bundle directory or a Hub repo id ORG/NAME")
    if not names_hub_repo(text):
        raise HubError(f"{text}: no such bundle directory, and not a Hub repo id ORG/NAME")
    return pull(text, revision=revision, local_dir=local_dir, token=token, endpoint=endpoint, cache_dir=cache_dir)
