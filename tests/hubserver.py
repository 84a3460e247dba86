"""A small Hugging Face Hub-compatible HTTP server for tests (standard library only).

It speaks the subset of the Hub protocol that the real ``huggingface_hub`` client (1.x and 2.x,
with Xet disabled) uses to create model repos, push commits through preupload + LFS batch +
ndjson commit, and download through ``resolve``. Repo metadata lives in memory; file contents
live on disk under a temporary directory, one file per sha256.

It is deliberately strict: every route it does not know answers 404 with a loud message and is
recorded in ``server.unknown_routes``, so a change in the client fails tests instead of quietly
passing.

Example:
    >>> server = HubServer().start()
    >>> server.url
    'http://127.0.0.1:54321'
    >>> server.stop()

Knobs for fault injection (plain attributes, safe to flip between requests):

* ``corrupt_downloads``: LFS file bodies are served with one byte flipped, under the original
  ETag and sizes (what a bad disk or proxy would do).
* ``drop_upload_after_bytes``: an upload PUT whose body reaches that many bytes is cut there (the
  socket is closed, no reply); smaller uploads go through. ``drop_upload_limit`` says how many
  PUTs to cut (``None``: all of them). The client retries a cut PUT 5 times with backoff (about
  23 s in all) before it gives up.
* ``upload_links_single_use``: a signed upload link is spent by its first PUT, finished or cut,
  so the client's retry of a cut upload gets a quick 403 instead of a successful re-upload.
* ``stall_download_after_bytes``: an LFS download body stops after that many bytes of the file
  (counted from its start) and the connection is held until ``stall_release`` is set, then
  closed: a download hung half way, for a client to be killed in the middle of a file.
  ``stall_reached`` is set when a body first stops there.
"""

from __future__ import annotations

import base64
import datetime as _dt
import hashlib
import hmac
import itertools
import json
import os
import re
import shutil
import socket
import tempfile
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

INVALID_CREDENTIALS = "Invalid credentials in Authorization header"

# The Hub stores these as LFS (its default .gitattributes); anything binary or big also goes to LFS.
LFS_SUFFIXES = (
    ".safetensors", ".bin", ".pt", ".pth", ".ckpt", ".h5", ".msgpack", ".onnx", ".npy", ".npz",
    ".pkl", ".pickle", ".parquet", ".arrow", ".tar", ".gz", ".zip", ".zst", ".7z", ".tflite",
)
LFS_SIZE_THRESHOLD = 10 * 1024 * 1024

GITATTRIBUTES = "".join(f"*{suffix} filter=lfs diff=lfs merge=lfs -text\n" for suffix in LFS_SUFFIXES).encode()

_HEX40 = re.compile(r"^[0-9a-f]{40}$")
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,95}$")


def git_blob_sha1(data: bytes) -> str:
    """Return the git blob id of ``data`` (what the Hub reports as a regular file's oid)."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def lfs_pointer(sha256: str, size: int) -> bytes:
    """Return the git-lfs pointer file that git stores in place of an LFS file."""
    return f"version https://git-lfs.github.com/spec/v1\noid sha256:{sha256}\nsize {size}\n".encode()


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


@dataclass(frozen=True)
class FileEntry:
    """One file in a commit's tree."""

    path: str
    size: int
    sha256: str
    lfs: bool
    # git blob id: of the content for regular files, of the pointer file for LFS files.
    blob_id: str


@dataclass
class Commit:
    """An immutable snapshot of a repo's tree."""

    oid: str
    parents: list[str]
    title: str
    message: str
    date: str
    author: str
    files: dict[str, FileEntry]


@dataclass
class Repo:
    """A model repo: refs, commits and the LFS objects uploaded to it."""

    repo_id: str
    private: bool
    created_at: str
    branches: dict[str, str] = field(default_factory=dict)
    tags: dict[str, str] = field(default_factory=dict)
    commits: dict[str, Commit] = field(default_factory=dict)
    lfs_objects: dict[str, int] = field(default_factory=dict)  # sha256 -> size


class HubError(Exception):
    """An HTTP error reply; ``code`` goes into the X-Error-Code header the client reads."""

    def __init__(self, status: int, message: str, code: str | None = None, extra: dict | None = None):
        super().__init__(message)
        self.status = status
        self.message = message
        self.code = code
        self.extra = extra or {}


class _DropConnection(Exception):
    """Raised to close the socket without sending a reply (fault injection)."""


class HubServer:
    """An in-memory Hub for tests. Start it, point ``HF_ENDPOINT`` at ``url``, use the real client.

    Attributes:
        url: ``http://127.0.0.1:<port>`` once started.
        tokens: token -> (user name, role); role is ``"write"`` or ``"read"``.
        token: a write token for the default user.
        read_token: a read-only token.
        requests: log of every request (dicts with method, path, status, auth, bytes_in).
        unknown_routes: ``"METHOD /path"`` for every request that matched no route.
        bytes_uploaded: body bytes the server read from LFS upload PUTs (cut and refused ones included).
        bytes_received: body bytes received by all requests.
    """

    def __init__(self, storage_dir: str | None = None, user: str = "sambar-bot"):
        """Create a stopped server.

        Args:
            storage_dir: where blobs are stored; a fresh temporary directory when omitted.
            user: name of the user owning the default write token.
        """
        self._own_storage = storage_dir is None
        self.storage_dir = storage_dir or tempfile.mkdtemp(prefix="hubserver-")
        os.makedirs(os.path.join(self.storage_dir, "blobs"), exist_ok=True)
        os.makedirs(os.path.join(self.storage_dir, "incoming"), exist_ok=True)
        self.user = user
        self.token = "hf_test_write_" + hashlib.sha256(os.urandom(16)).hexdigest()[:24]
        self.read_token = "hf_test_read_" + hashlib.sha256(os.urandom(16)).hexdigest()[:24]
        self.tokens: dict[str, tuple[str, str]] = {self.token: (user, "write"), self.read_token: ("reader", "read")}
        self.repos: dict[str, Repo] = {}
        self.requests: list[dict[str, Any]] = []
        self.unknown_routes: list[str] = []
        self.bytes_uploaded = 0
        self.bytes_received = 0
        self.corrupt_downloads = False
        # path -> (bytes, declared): serve that file as its content padded with spaces to
        # that many bytes; declared in Content-Length, or not (HEAD says the true size, GET is chunked).
        self.inflated_downloads: dict[str, tuple[int, bool]] = {}
        self.bytes_inflated = 0  # body bytes sent for inflated downloads
        self.drop_upload_after_bytes: int | None = None
        self.drop_upload_limit: int | None = None
        self.upload_links_single_use = False
        self.uploads_dropped = 0
        self.stall_download_after_bytes: int | None = None
        self.stall_release = threading.Event()
        self.stall_release.set()  # set: nothing is held
        self.stall_reached = threading.Event()
        self._spent_links: set[str] = set()
        self._secret = os.urandom(32)
        self._lock = threading.RLock()
        self._counter = itertools.count(1)
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self.url = ""

    # ----------------------------------------------------------------------------------- lifecycle

    def start(self, port: int = 0) -> "HubServer":
        """Bind 127.0.0.1 (``port`` 0 picks a free one) and serve in a daemon thread."""
        server = self

        class Handler(_Handler):
            hub = server

        self._httpd = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self._httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self._httpd.server_address[1]}"
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="hubserver", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and remove the storage directory if this server created it."""
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None
        if self._own_storage:
            shutil.rmtree(self.storage_dir, ignore_errors=True)

    def __enter__(self) -> "HubServer":
        return self.start() if self._httpd is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def reset_faults(self) -> None:
        """Turn every fault-injection knob off and zero the count of cut uploads."""
        self.corrupt_downloads = False
        self.inflated_downloads = {}
        self.bytes_inflated = 0
        self.drop_upload_after_bytes = None
        self.drop_upload_limit = None
        self.stall_download_after_bytes = None
        self.stall_release.set()
        self.stall_reached.clear()
        self.upload_links_single_use = False
        self.uploads_dropped = 0  # drop_upload_limit counts from here

    # ------------------------------------------------------------------------------- test helpers

    def head(self, repo_id: str, revision: str = "main") -> str | None:
        """Return the commit oid ``revision`` points at, or None."""
        with self._lock:
            repo = self.repos.get(repo_id)
            if repo is None:
                return None
            try:
                return self._resolve(repo, revision).oid
            except HubError:
                return None

    def files(self, repo_id: str, revision: str = "main") -> dict[str, FileEntry]:
        """Return the tree (path -> FileEntry) at ``revision``."""
        with self._lock:
            return dict(self._resolve(self.repos[repo_id], revision).files)

    def commit_count(self, repo_id: str) -> int:
        """Number of commits stored for ``repo_id`` (including the initial one)."""
        with self._lock:
            return len(self.repos[repo_id].commits)

    def blob_path(self, sha256: str) -> str:
        """Path on disk of the content with this sha256."""
        return os.path.join(self.storage_dir, "blobs", sha256)

    # --------------------------------------------------------------------------------- internals

    def _new_oid(self, *parts: str) -> str:
        seed = "\0".join([*parts, str(next(self._counter)), str(time.time_ns())])
        return hashlib.sha1(seed.encode()).hexdigest()

    def _store_bytes(self, data: bytes) -> str:
        sha = hashlib.sha256(data).hexdigest()
        path = self.blob_path(sha)
        if not os.path.exists(path):
            tmp = os.path.join(self.storage_dir, "incoming", f"{sha}.{next(self._counter)}")
            with open(tmp, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        return sha

    def _create_repo(self, repo_id: str, private: bool) -> Repo:
        repo = Repo(repo_id=repo_id, private=private, created_at=_now())
        sha = self._store_bytes(GITATTRIBUTES)
        entry = FileEntry(".gitattributes", len(GITATTRIBUTES), sha, False, git_blob_sha1(GITATTRIBUTES))
        oid = self._new_oid(repo_id, "initial")
        repo.commits[oid] = Commit(oid, [], "initial commit", "", _now(), self.user, {entry.path: entry})
        repo.branches["main"] = oid
        self.repos[repo_id] = repo
        return repo

    @staticmethod
    def _resolve(repo: Repo, revision: str) -> Commit:
        if revision in repo.branches:
            return repo.commits[repo.branches[revision]]
        if revision.startswith("refs/heads/") and revision[11:] in repo.branches:
            return repo.commits[repo.branches[revision[11:]]]
        if revision in repo.tags:
            return repo.commits[repo.tags[revision]]
        if revision.startswith("refs/tags/") and revision[10:] in repo.tags:
            return repo.commits[repo.tags[revision[10:]]]
        if _HEX40.match(revision) and revision in repo.commits:
            return repo.commits[revision]
        raise HubError(404, f"Invalid rev id: {revision}", "RevisionNotFound")

    def _sign(self, *parts: str) -> str:
        return hmac.new(self._secret, "\0".join(parts).encode(), hashlib.sha256).hexdigest()

    def _signed_url(self, kind: str, repo_id: str, oid: str, size: int, commit: str = "", ttl: int = 3600) -> str:
        expires = str(int(time.time()) + ttl)
        sig = self._sign(kind, repo_id, oid, str(size), commit, expires)
        query = urllib.parse.urlencode(
            {"repo": repo_id, "size": size, "commit": commit, "expires": expires, "sig": sig}
        )
        return f"{self.url}/_lfs/{kind}/{oid}?{query}"

    def _check_signed(self, kind: str, oid: str, query: dict[str, str]) -> tuple[str, int]:
        try:
            repo_id, size, expires, sig = query["repo"], query["size"], query["expires"], query["sig"]
        except KeyError:
            raise HubError(403, "Missing signature on storage link") from None
        if not hmac.compare_digest(sig, self._sign(kind, repo_id, oid, size, query.get("commit", ""), expires)):
            raise HubError(403, "The request signature we calculated does not match the signature you provided")
        if int(expires) < time.time():
            raise HubError(403, "Request has expired")
        return repo_id, int(size)


class _Handler(BaseHTTPRequestHandler):
    """Routes one request. ``hub`` is set on a per-server subclass."""

    hub: HubServer
    protocol_version = "HTTP/1.1"
    server_version = "hubserver/1.0"

    # Silence the default stderr access log: the request log on the server object replaces it.
    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
        pass

    def do_GET(self) -> None:
        self._dispatch("GET")

    def do_HEAD(self) -> None:
        self._dispatch("HEAD")

    def do_POST(self) -> None:
        self._dispatch("POST")

    def do_PUT(self) -> None:
        self._dispatch("PUT")

    def do_DELETE(self) -> None:
        self._dispatch("DELETE")

    # ------------------------------------------------------------------------------ plumbing

    def _dispatch(self, method: str) -> None:
        self._method = method
        self._status = 0
        self._bytes_in = 0
        self._body_read = False
        split = urllib.parse.urlsplit(self.path)
        self._query = dict(urllib.parse.parse_qsl(split.query, keep_blank_values=True))
        # Split before unquoting: a revision like "refs%2Fpr%2F1" is one segment.
        segments = [s for s in split.path.split("/") if s != ""]
        try:
            self._route(method, segments)
        except _DropConnection:
            self._status = -1
            self.close_connection = True
            try:
                self.connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        except HubError as e:
            self._send_error(e)
        except (ConnectionError, socket.timeout):
            self.close_connection = True
        except Exception as e:  # a bug in the server: answer 500 loudly rather than hang the client
            self._send_error(HubError(500, f"hubserver internal error: {type(e).__name__}: {e}"))
        finally:
            has_body = int(self.headers.get("Content-Length") or 0) > 0 or "chunked" in self.headers.get(
                "Transfer-Encoding", ""
            ).lower()
            if has_body and not self._body_read:
                # An unread body would be parsed as the next request on a kept-alive connection.
                self.close_connection = True
            self.hub.requests.append(
                {
                    "method": method,
                    "path": split.path,
                    "query": self._query,
                    "status": self._status,
                    "auth": "Authorization" in self.headers,
                    "bytes_in": self._bytes_in,
                }
            )

    def _read_body(self) -> bytes:
        """Read the whole request body (Content-Length or chunked)."""
        return b"".join(self._iter_body())

    def _iter_body(self, chunk_size: int = 1 << 16):
        self._body_read = True
        if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
            while True:
                line = self.rfile.readline(65537)
                size = int(line.split(b";")[0].strip() or b"0", 16)
                if size == 0:
                    while self.rfile.readline(65537) not in (b"\r\n", b"\n", b""):
                        pass
                    return
                yield from self._read_exactly(size, chunk_size)
                self.rfile.readline(3)
        else:
            yield from self._read_exactly(int(self.headers.get("Content-Length") or 0), chunk_size)

    def _read_exactly(self, remaining: int, chunk_size: int):
        """Yield ``remaining`` body bytes in chunks, counting them; a short read is a dropped client."""
        while remaining:
            data = self.rfile.read(min(remaining, chunk_size))
            if not data:
                raise ConnectionError("client closed mid-body")
            remaining -= len(data)
            self._count_in(len(data))
            yield data

    def _count_in(self, n: int) -> None:
        self._bytes_in += n
        with self.hub._lock:
            self.hub.bytes_received += n
            if self._method == "PUT" and self.path.startswith("/_lfs/upload/"):
                self.hub.bytes_uploaded += n

    def _json_body(self) -> Any:
        raw = self._read_body()
        if not raw:
            return {}
        try:
            return json.loads(raw)
        except ValueError:
            raise HubError(400, "Request body is not valid JSON") from None

    def _send(self, status: int, body: bytes = b"", content_type: str = "application/json",
              headers: dict[str, str] | None = None) -> None:
        if not self._body_read and self._method in ("POST", "PUT"):
            self._read_body()
        self._status = status
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)) if "Content-Length" not in (headers or {}) else headers["Content-Length"])
        for key, value in (headers or {}).items():
            if key != "Content-Length":
                self.send_header(key, value)
        self.end_headers()
        if self._method != "HEAD" and body:
            self.wfile.write(body)

    def _send_json(self, data: Any, status: int = 200, headers: dict[str, str] | None = None) -> None:
        self._send(status, json.dumps(data).encode(), headers=headers)

    def _send_error(self, e: HubError) -> None:
        headers = {"X-Error-Message": e.message.encode("ascii", "replace").decode()}
        if e.code:
            headers["X-Error-Code"] = e.code
        if isinstance(e, _EntryNotFound):
            # The client reads X-Repo-Commit from a missing file's 404 (to cache "no such file").
            headers["X-Repo-Commit"] = e.commit_oid
        try:
            self._send(e.status, json.dumps({"error": e.message, **e.extra}).encode(), headers=headers)
        except (ConnectionError, socket.timeout):
            self.close_connection = True

    # ----------------------------------------------------------------------------------- auth

    def _user(self) -> tuple[str, str] | None:
        """Return (user, role) for the request's token, None without one; 401 for a bad one."""
        auth = self.headers.get("Authorization")
        if not auth:
            return None
        scheme, _, token = auth.partition(" ")
        if scheme.lower() == "basic":  # git-lfs style: base64("user:token")
            try:
                token = base64.b64decode(token).decode().partition(":")[2]
            except ValueError:
                token = ""
        found = self.hub.tokens.get(token.strip())
        if found is None:
            raise HubError(401, INVALID_CREDENTIALS)
        return found

    def _repo_for_read(self, repo_id: str) -> Repo:
        user = self._user()
        repo = self.hub.repos.get(repo_id)
        # A private repo looks exactly like a missing one to someone without a token.
        if repo is None or (repo.private and user is None):
            raise HubError(404, "Repository not found", "RepoNotFound")
        return repo

    def _repo_for_write(self, repo_id: str) -> Repo:
        user = self._require_write()
        repo = self.hub.repos.get(repo_id)
        if repo is None:
            raise HubError(404, "Repository not found", "RepoNotFound")
        del user
        return repo

    def _require_write(self) -> tuple[str, str]:
        user = self._user()
        if user is None:
            raise HubError(401, "You must be authenticated to access this resource. Please provide a token.")
        if user[1] != "write":
            raise HubError(403, f"Your token ({user[0]}) does not have write access")
        return user

    # ---------------------------------------------------------------------------------- routes

    def _unknown(self, method: str) -> None:
        route = f"{method} {urllib.parse.urlsplit(self.path).path}"
        self.hub.unknown_routes.append(route)
        raise HubError(404, f"hubserver: unknown route {route} (add it to tests/hubserver.py)")

    def _route(self, method: str, seg: list[str]) -> None:
        q = urllib.parse.unquote
        n = len(seg)
        if seg[:1] == ["api"]:
            if seg == ["api", "whoami-v2"] and method == "GET":
                return self._whoami()
            if seg == ["api", "repos", "create"] and method == "POST":
                return self._create_repo()
            if seg == ["api", "repos", "delete"] and method == "DELETE":
                return self._delete_repo()
            if seg == ["api", "validate-yaml"] and method == "POST":
                return self._validate_yaml()
            if n >= 4 and seg[1] == "models":
                repo_id = f"{q(seg[2])}/{q(seg[3])}"
                rest = seg[4:]
                if not rest and method == "GET":
                    return self._repo_info(repo_id, "main")
                if len(rest) == 2 and rest[0] == "revision" and method == "GET":
                    return self._repo_info(repo_id, q(rest[1]))
                if len(rest) == 2 and rest[0] == "preupload" and method == "POST":
                    return self._preupload(repo_id, q(rest[1]))
                if len(rest) == 2 and rest[0] == "commit" and method == "POST":
                    return self._commit(repo_id, q(rest[1]))
                if len(rest) >= 2 and rest[0] == "tree" and method == "GET":
                    return self._tree(repo_id, q(rest[1]), q("/".join(rest[2:])))
                if len(rest) == 2 and rest[0] == "paths-info" and method == "POST":
                    return self._paths_info(repo_id, q(rest[1]))
                if rest == ["refs"] and method == "GET":
                    return self._refs(repo_id)
                if len(rest) == 2 and rest[0] == "commits" and method == "GET":
                    return self._commits(repo_id, q(rest[1]))
                if len(rest) == 2 and rest[0] == "tag" and method == "POST":
                    return self._create_tag(repo_id, q(rest[1]))
                if len(rest) == 2 and rest[0] == "tag" and method == "DELETE":
                    return self._delete_ref(repo_id, "tags", q(rest[1]))
                if len(rest) == 2 and rest[0] == "branch" and method == "POST":
                    return self._create_branch(repo_id, q(rest[1]))
                if len(rest) == 2 and rest[0] == "branch" and method == "DELETE":
                    return self._delete_ref(repo_id, "branches", q(rest[1]))
                if rest == ["settings"] and method == "PUT":
                    return self._settings(repo_id)
            return self._unknown(method)
        if n == 3 and seg[0] == "_lfs" and seg[1] == "upload" and method == "PUT":
            return self._lfs_put(seg[2])
        if n == 3 and seg[0] == "_lfs" and seg[1] == "cdn" and method in ("GET", "HEAD"):
            return self._lfs_cdn(seg[2])
        if n == 6 and seg[1].endswith(".git") and seg[2:5] == ["info", "lfs", "objects"] and method == "POST":
            repo_id = f"{q(seg[0])}/{q(seg[1][:-4])}"
            if seg[5] == "batch":
                return self._lfs_batch(repo_id)
            if seg[5] == "verify":
                return self._lfs_verify(repo_id)
        if n >= 5 and seg[2] == "resolve" and method in ("GET", "HEAD"):
            return self._resolve_file(f"{q(seg[0])}/{q(seg[1])}", q(seg[3]), q("/".join(seg[4:])))
        return self._unknown(method)

    def _whoami(self) -> None:
        user = self._user()
        if user is None:
            raise HubError(401, "Invalid username or password.")
        name, role = user
        self._send_json(
            {
                "type": "user",
                "id": hashlib.sha1(name.encode()).hexdigest()[:24],
                "name": name,
                "fullname": name,
                "email": f"{name}@example.invalid",
                "emailVerified": True,
                "isPro": False,
                "orgs": [],
                "auth": {"type": "access_token", "accessToken": {"displayName": "tests", "role": role}},
            }
        )

    def _create_repo(self) -> None:
        user, _ = self._require_write()
        body = self._json_body()
        repo_type = body.get("type") or "model"
        if repo_type != "model":
            raise HubError(400, f"hubserver only hosts model repos, not {repo_type!r}")
        name = body.get("name") or ""
        namespace = body.get("organization") or user
        if not _NAME.match(name) or not _NAME.match(namespace):
            raise HubError(400, f"Invalid repo name {namespace}/{name}")
        private = bool(body.get("private")) or body.get("visibility") == "private"
        repo_id = f"{namespace}/{name}"
        url = f"{self.hub.url}/{repo_id}"
        with self.hub._lock:
            if repo_id in self.hub.repos:
                raise HubError(409, "You already created this model repo", extra={"url": url})
            self.hub._create_repo(repo_id, private)
        self._send_json({"url": url, "name": repo_id, "id": repo_id})

    def _delete_repo(self) -> None:
        user, _ = self._require_write()
        body = self._json_body()
        repo_id = f"{body.get('organization') or user}/{body.get('name')}"
        with self.hub._lock:
            if self.hub.repos.pop(repo_id, None) is None:
                raise HubError(404, "Repository not found", "RepoNotFound")
        self._send_json({})

    def _settings(self, repo_id: str) -> None:
        repo = self._repo_for_write(repo_id)
        body = self._json_body()
        if "private" in body:
            repo.private = bool(body["private"])
        if "visibility" in body:
            repo.private = body["visibility"] == "private"
        self._send_json({})

    def _validate_yaml(self) -> None:
        body = self._json_body()
        content = body.get("content", "")
        errors = []
        if content.startswith("---") and "\n---" not in content[3:]:
            errors.append({"message": "README.md front matter is not closed by a '---' line"})
        self._send_json({"errors": errors, "warnings": []}, status=400 if errors else 200)

    def _repo_info(self, repo_id: str, revision: str) -> None:
        repo = self._repo_for_read(repo_id)
        with self.hub._lock:
            commit = self.hub._resolve(repo, revision)
        blobs = self._query.get("blobs") in ("1", "true", "True")
        siblings = []
        for entry in sorted(commit.files.values(), key=lambda e: e.path):
            sib: dict[str, Any] = {"rfilename": entry.path}
            if blobs:
                sib.update({"size": entry.size, "blobId": entry.blob_id})
                if entry.lfs:
                    sib["lfs"] = {"sha256": entry.sha256, "size": entry.size, "pointerSize": 134}
            siblings.append(sib)
        self._send_json(
            {
                "_id": hashlib.sha1(repo_id.encode()).hexdigest()[:24],
                "id": repo_id,
                "modelId": repo_id,
                "author": repo_id.split("/")[0],
                "sha": commit.oid,
                "lastModified": commit.date,
                "createdAt": repo.created_at,
                "private": repo.private,
                "disabled": False,
                "gated": False,
                "downloads": 0,
                "likes": 0,
                "tags": [],
                "siblings": siblings,
            }
        )

    @staticmethod
    def _wants_lfs(path: str, size: int, sample: bytes) -> bool:
        return path.lower().endswith(LFS_SUFFIXES) or size >= LFS_SIZE_THRESHOLD or b"\0" in sample

    def _preupload(self, repo_id: str, revision: str) -> None:
        repo = self._repo_for_write(repo_id)
        body = self._json_body()
        if self._query.get("create_pr"):
            raise HubError(400, "hubserver does not support pull requests (create_pr)")
        with self.hub._lock:
            commit = self.hub._resolve(repo, revision)
        out = []
        for f in body.get("files", []):
            path, size = f["path"], int(f["size"])
            sample = base64.b64decode(f.get("sample", ""))
            lfs = self._wants_lfs(path, size, sample)
            existing = commit.files.get(path)
            oid = None
            # Only report the oid when the mode matches: the client compares it to its own hash
            # (sha256 for LFS, git sha1 for regular) to skip unchanged files.
            if existing is not None and existing.lfs == lfs:
                oid = existing.sha256 if lfs else existing.blob_id
            out.append({"path": path, "uploadMode": "lfs" if lfs else "regular", "shouldIgnore": False, "oid": oid})
        self._send_json({"files": out, "commitOid": commit.oid})

    def _lfs_batch(self, repo_id: str) -> None:
        repo = self._repo_for_write(repo_id)
        body = self._json_body()
        if body.get("operation") != "upload":
            raise HubError(400, "hubserver only supports the LFS 'upload' operation")
        if "basic" not in body.get("transfers", ["basic"]):
            raise HubError(400, "hubserver only supports the 'basic' LFS transfer")
        objects = []
        for obj in body.get("objects", []):
            oid, size = obj["oid"], int(obj["size"])
            if not _HEX64.match(oid):
                objects.append({"oid": oid, "size": size, "error": {"code": 422, "message": "Invalid oid"}})
                continue
            with self.hub._lock:
                present = repo.lfs_objects.get(oid) == size and os.path.exists(self.hub.blob_path(oid))
            if present:
                # No actions: the client skips the upload (this is the dedupe by sha256).
                objects.append({"oid": oid, "size": size})
                continue
            objects.append(
                {
                    "oid": oid,
                    "size": size,
                    "authenticated": True,
                    "actions": {
                        "upload": {"href": self.hub._signed_url("upload", repo_id, oid, size)},
                        "verify": {"href": f"{self.hub.url}/{repo_id}.git/info/lfs/objects/verify"},
                    },
                }
            )
        self._send(200, json.dumps({"transfer": "basic", "objects": objects}).encode(),
                   content_type="application/vnd.git-lfs+json")

    def _lfs_put(self, oid: str) -> None:
        repo_id, size = self.hub._check_signed("upload", oid, self._query)
        link = self._query["sig"]
        hub = self.hub
        with hub._lock:
            if hub.upload_links_single_use and link in hub._spent_links:
                raise HubError(403, "Request has expired: this upload link was already used")
            hub._spent_links.add(link)
            drop_at = hub.drop_upload_after_bytes
            if drop_at is not None and hub.drop_upload_limit is not None and hub.uploads_dropped >= hub.drop_upload_limit:
                drop_at = None
            if drop_at is not None:
                hub.uploads_dropped += 1
        tmp = os.path.join(hub.storage_dir, "incoming", f"{oid}.{next(hub._counter)}")
        digest = hashlib.sha256()
        received = 0
        try:
            with open(tmp, "wb") as f:
                for chunk in self._iter_body(1 << 16 if drop_at is not None else 1 << 20):  # MiB reads unless a cut is counted
                    if drop_at is not None and received + len(chunk) >= drop_at:
                        raise _DropConnection()
                    received += len(chunk)
                    digest.update(chunk)
                    f.write(chunk)
            if received != size or digest.hexdigest() != oid:
                raise HubError(400, f"Uploaded content does not match oid {oid} and size {size}")
            os.replace(tmp, hub.blob_path(oid))
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
        with hub._lock:
            repo = hub.repos.get(repo_id)
            if repo is not None:
                repo.lfs_objects[oid] = size
        # S3 answers with an ETag; the multipart path of the client needs one.
        self._send(200, b"", headers={"ETag": f'"{oid}"'})

    def _lfs_verify(self, repo_id: str) -> None:
        repo = self._repo_for_write(repo_id)
        body = self._json_body()
        oid, size = body.get("oid"), body.get("size")
        with self.hub._lock:
            if repo.lfs_objects.get(oid) != size:
                raise HubError(404, f"LFS object {oid} of size {size} was not uploaded")
        self._send_json({"success": True})

    def _commit(self, repo_id: str, revision: str) -> None:
        user, _ = self._require_write()
        repo = self._repo_for_write(repo_id)
        if self._query.get("create_pr"):
            raise HubError(400, "hubserver does not support pull requests (create_pr)")
        raw = self._read_body()
        if revision not in repo.branches:
            if self.hub._resolve(repo, revision):  # a tag or a commit: not a branch
                raise HubError(400, f"Revision {revision} is not a branch; commits go to branches only")
        header = None
        ops: list[tuple[str, dict]] = []
        for line in raw.splitlines():
            if not line.strip():
                continue
            try:
                item = json.loads(line)
            except ValueError:
                raise HubError(400, "Commit payload is not valid ndjson") from None
            if item.get("key") == "header":
                header = item.get("value") or {}
            else:
                ops.append((item.get("key"), item.get("value") or {}))
        if header is None:
            raise HubError(400, "Commit payload has no header line")
        # Stage everything outside the lock: regular file bytes go to disk first; nothing is
        # visible until the branch pointer moves below.
        staged: list[tuple[str, Any]] = []
        for key, value in ops:
            path = value.get("path", "")
            if key in ("file", "lfsFile", "deletedFile") and (not path or path.startswith("/") or ".." in path.split("/")):
                raise HubError(400, f"Invalid path in commit: {path!r}")
            if key == "file":
                if value.get("encoding", "base64") != "base64":
                    raise HubError(400, f"Unsupported encoding {value.get('encoding')!r}")
                data = base64.b64decode(value.get("content", ""))
                sha = self.hub._store_bytes(data)
                staged.append(("add", FileEntry(path, len(data), sha, False, git_blob_sha1(data))))
            elif key == "lfsFile":
                oid = value.get("oid", "")
                if value.get("algo", "sha256") != "sha256":
                    raise HubError(400, "Only sha256 LFS objects are supported")
                staged.append(("lfs", (path, oid, value.get("size"))))
            elif key == "deletedFile":
                staged.append(("delete", path))
            elif key == "deletedFolder":
                staged.append(("delete_folder", path.rstrip("/")))
            else:
                raise HubError(400, f"Unknown commit operation {key!r}")
        with self.hub._lock:
            head_oid = repo.branches.get(revision)
            if head_oid is None:
                raise HubError(404, f"Invalid rev id: {revision}", "RevisionNotFound")
            parent = header.get("parentCommit")
            if parent and parent != head_oid:
                raise HubError(412, "A commit has happened since. Please refresh and try again.")
            files = dict(repo.commits[head_oid].files)
            for kind, arg in staged:
                if kind == "add":
                    files[arg.path] = arg
                elif kind == "lfs":
                    path, oid, size = arg
                    stored = repo.lfs_objects.get(oid)
                    if stored is None or not os.path.exists(self.hub.blob_path(oid)):
                        raise HubError(422, f"LFS file {path} (oid {oid}) was not uploaded to this repo")
                    if size is not None and int(size) != stored:
                        raise HubError(422, f"LFS file {path}: size {size} does not match the uploaded {stored}")
                    files[path] = FileEntry(path, stored, oid, True, git_blob_sha1(lfs_pointer(oid, stored)))
                elif kind == "delete":
                    if arg not in files:
                        raise HubError(404, f"A file with this name doesn't exist: {arg}", "EntryNotFound")
                    del files[arg]
                else:
                    prefix = arg + "/" if arg else ""
                    doomed = [p for p in files if p.startswith(prefix)]
                    if not doomed:
                        raise HubError(404, f"A folder with this name doesn't exist: {arg}", "EntryNotFound")
                    for p in doomed:
                        del files[p]
            oid = self.hub._new_oid(repo_id, head_oid, header.get("summary", ""))
            repo.commits[oid] = Commit(
                oid, [head_oid], header.get("summary") or "", header.get("description") or "", _now(), user, files
            )
            repo.branches[revision] = oid
        self._send_json(
            {
                "success": True,
                "commitOid": oid,
                "commitUrl": f"{self.hub.url}/{repo_id}/commit/{oid}",
                "pullRequestUrl": None,
            }
        )

    def _tree_entries(self, commit: Commit, prefix: str, recursive: bool) -> list[dict]:
        prefix = prefix.strip("/")
        base = prefix + "/" if prefix else ""
        if prefix and prefix in commit.files:
            raise HubError(400, f"{prefix} is a file, not a directory")
        dirs: set[str] = set()
        files = []
        for path, entry in commit.files.items():
            if not path.startswith(base):
                continue
            rel = path[len(base):]
            parts = rel.split("/")
            for i in range(1, len(parts)):
                if recursive or i == 1:
                    dirs.add(base + "/".join(parts[:i]))
            if recursive or len(parts) == 1:
                files.append(self._file_json(entry))
        if prefix and not files and not dirs:
            raise HubError(404, f"{prefix} does not exist at this revision", "EntryNotFound")
        out = [{"type": "directory", "path": d, "oid": hashlib.sha1(d.encode()).hexdigest(), "size": 0}
               for d in sorted(dirs)]
        return out + sorted(files, key=lambda e: e["path"])

    @staticmethod
    def _file_json(entry: FileEntry) -> dict:
        out: dict[str, Any] = {"type": "file", "path": entry.path, "size": entry.size, "oid": entry.blob_id}
        if entry.lfs:
            out["lfs"] = {"oid": entry.sha256, "size": entry.size, "pointerSize": len(lfs_pointer(entry.sha256, entry.size))}
        return out

    def _tree(self, repo_id: str, revision: str, path: str) -> None:
        repo = self._repo_for_read(repo_id)
        with self.hub._lock:
            commit = self.hub._resolve(repo, revision)
        recursive = self._query.get("recursive") in ("1", "true", "True")
        self._send_json(self._tree_entries(commit, path, recursive))

    def _paths_info(self, repo_id: str, revision: str) -> None:
        repo = self._repo_for_read(repo_id)
        raw = self._read_body()
        ctype = self.headers.get("Content-Type", "")
        if "json" in ctype:
            paths = json.loads(raw or b"{}").get("paths", [])
        else:
            paths = [v for k, v in urllib.parse.parse_qsl(raw.decode()) if k == "paths"]
        with self.hub._lock:
            commit = self.hub._resolve(repo, revision)
        out = []
        for p in paths if isinstance(paths, list) else [paths]:
            p = p.strip("/")
            if p in commit.files:
                out.append(self._file_json(commit.files[p]))
            elif any(f.startswith(p + "/") for f in commit.files):
                out.append({"type": "directory", "path": p, "oid": hashlib.sha1(p.encode()).hexdigest(), "size": 0})
        self._send_json(out)

    def _refs(self, repo_id: str) -> None:
        repo = self._repo_for_read(repo_id)
        with self.hub._lock:
            branches = [{"name": b, "ref": f"refs/heads/{b}", "targetCommit": c} for b, c in sorted(repo.branches.items())]
            tags = [{"name": t, "ref": f"refs/tags/{t}", "targetCommit": c} for t, c in sorted(repo.tags.items())]
        data: dict[str, Any] = {"branches": branches, "tags": tags, "converts": []}
        if self._query.get("include_prs"):
            data["pullRequests"] = []
        self._send_json(data)

    def _commits(self, repo_id: str, revision: str) -> None:
        repo = self._repo_for_read(repo_id)
        out = []
        with self.hub._lock:
            commit: Commit | None = self.hub._resolve(repo, revision)
            while commit is not None:
                out.append(
                    {
                        "id": commit.oid,
                        "title": commit.title,
                        "message": commit.message,
                        "date": commit.date,
                        "authors": [{"user": commit.author, "avatar": ""}],
                    }
                )
                commit = repo.commits[commit.parents[0]] if commit.parents else None
        self._send_json(out)

    def _create_tag(self, repo_id: str, revision: str) -> None:
        repo = self._repo_for_write(repo_id)
        body = self._json_body()
        tag = body.get("tag") or ""
        if not tag or "/" in tag or tag.startswith("."):
            raise HubError(400, f"Invalid tag name {tag!r}")
        with self.hub._lock:
            commit = self.hub._resolve(repo, revision)
            if tag in repo.tags:
                raise HubError(409, f"Tag {tag} already exists")
            repo.tags[tag] = commit.oid
        self._send_json({"name": tag, "ref": f"refs/tags/{tag}", "targetCommit": commit.oid})

    def _create_branch(self, repo_id: str, branch: str) -> None:
        repo = self._repo_for_write(repo_id)
        body = self._json_body()
        if not branch or branch.startswith(".") or ".." in branch:
            raise HubError(400, f"Invalid branch name {branch!r}")
        with self.hub._lock:
            start = self.hub._resolve(repo, body.get("startingPoint") or "main")
            if branch in repo.branches:
                raise HubError(409, f"Branch {branch} already exists")
            repo.branches[branch] = start.oid
        self._send_json({"name": branch, "ref": f"refs/heads/{branch}", "targetCommit": start.oid})

    def _delete_ref(self, repo_id: str, kind: str, name: str) -> None:
        repo = self._repo_for_write(repo_id)
        self._read_body()
        with self.hub._lock:
            refs = repo.tags if kind == "tags" else repo.branches
            if name not in refs or (kind == "branches" and name == "main"):
                raise HubError(404, f"Invalid rev id: {name}", "RevisionNotFound")
            del refs[name]
        self._send_json({})

    def _resolve_file(self, repo_id: str, revision: str, path: str) -> None:
        repo = self._repo_for_read(repo_id)
        with self.hub._lock:
            commit = self.hub._resolve(repo, revision)
        entry = commit.files.get(path)
        headers = {"X-Repo-Commit": commit.oid, "Accept-Ranges": "bytes"}
        if entry is None:
            raise _EntryNotFound(commit.oid, path)
        if entry.lfs and path in self.hub.inflated_downloads:  # the storage link knows only the oid
            self.hub.inflated_downloads.setdefault(entry.sha256, self.hub.inflated_downloads[path])
        if entry.lfs:
            # Like the Hub: a redirect to a storage link that authorizes itself, plus the linked
            # headers that carry the real sha256 and size (the client reads those from the 302).
            location = self.hub._signed_url("cdn", repo_id, entry.sha256, entry.size, commit.oid)
            headers.update(
                {
                    "Location": location,
                    "ETag": f'"{entry.blob_id}"',
                    "X-Linked-Etag": f'"{entry.sha256}"',
                    "X-Linked-Size": str(entry.size),
                }
            )
            self._send(302, b"", headers=headers)
            return
        headers["ETag"] = f'"{entry.blob_id}"'
        if path in self.hub.inflated_downloads:
            self._send_inflated(entry, headers, *self.hub.inflated_downloads[path])
            return
        self._send_content(entry, headers, corrupt=False)

    def _send_inflated(self, entry: FileEntry, headers: dict[str, str], total: int, declared: bool) -> None:
        """A hostile reply: the file, then spaces up to ``total`` bytes (chunked unless ``declared``)."""
        with open(self.hub.blob_path(entry.sha256), "rb") as f:
            head = f.read()
        self._status = 200
        self.send_response(200)
        self.send_header("Content-Type", "application/octet-stream")
        for key, value in headers.items():
            self.send_header(key, value)
        if declared or self._method == "HEAD":
            self.send_header("Content-Length", str(total if declared else len(head)))
        else:
            self.send_header("Transfer-Encoding", "chunked")
        self.end_headers()
        if self._method == "HEAD":
            return
        self.close_connection = True
        sent, pad = 0, b" " * (1 << 16)
        while sent < total:
            chunk = head if sent == 0 else pad[: total - sent]
            self.wfile.write(chunk if declared else b"%x\r\n%s\r\n" % (len(chunk), chunk))
            sent += len(chunk)
            with self.hub._lock:
                self.hub.bytes_inflated += len(chunk)
        if not declared:
            self.wfile.write(b"0\r\n\r\n")

    def _lfs_cdn(self, oid: str) -> None:
        _, size = self.hub._check_signed("cdn", oid, self._query)
        entry = FileEntry("", size, oid, True, "")
        headers = {"ETag": f'"{oid}"', "Accept-Ranges": "bytes", "X-Linked-Etag": f'"{oid}"', "X-Linked-Size": str(size)}
        # huggingface_hub 1.x follows a redirect that stays on the same host and reads the file
        # metadata from this reply, so the storage link carries the commit it was issued for.
        if self._query.get("commit"):
            headers["X-Repo-Commit"] = self._query["commit"]
        if oid in self.hub.inflated_downloads:
            self._send_inflated(entry, {k: v for k, v in headers.items() if k != "X-Linked-Size"}, *self.hub.inflated_downloads[oid])
            return
        self._send_content(entry, headers, corrupt=self.hub.corrupt_downloads)

    def _send_content(self, entry: FileEntry, headers: dict[str, str], corrupt: bool) -> None:
        path = self.hub.blob_path(entry.sha256)
        size = entry.size
        start, end = 0, size - 1
        status = 200
        rng = self.headers.get("Range")
        if rng:
            m = re.fullmatch(r"bytes=(\d*)-(\d*)", rng.strip())
            if not m or (m.group(1) == "" and m.group(2) == ""):
                raise HubError(416, f"Unsupported Range header {rng!r}", extra={})
            if m.group(1) == "":  # suffix range: the last N bytes
                start, end = max(0, size - int(m.group(2))), size - 1
            else:
                start = int(m.group(1))
                end = min(int(m.group(2)), size - 1) if m.group(2) else size - 1
            if start >= size and size > 0:
                self._send(416, b"", headers={**headers, "Content-Range": f"bytes */{size}"})
                return
            status = 206
            headers["Content-Range"] = f"bytes {start}-{end}/{size}"
        length = max(0, end - start + 1)
        headers["Content-Length"] = str(length)
        self._status = status
        self.send_response(status)
        self.send_header("Content-Type", "application/octet-stream")
        for key, value in headers.items():
            self.send_header(key, value)
        self.end_headers()
        if self._method == "HEAD" or length == 0:
            return
        flip_at = size // 2 if corrupt else -1
        with open(path, "rb") as f:
            f.seek(start)
            pos = start
            remaining = length
            stall = self.hub.stall_download_after_bytes
            if stall is None and not corrupt and hasattr(os, "sendfile"):
                # Nothing injected: the kernel sends the bytes, as a CDN would cost the client's
                # machine nothing (a Python loop here took a core from the client it serves).
                self.wfile.flush()
                while remaining:
                    sent = os.sendfile(self.connection.fileno(), f.fileno(), pos, min(remaining, 1 << 30))
                    if sent <= 0:
                        break
                    pos += sent
                    remaining -= sent
                return
            while remaining:
                want = min(remaining, 1 << 16)
                if stall is not None:
                    if pos >= stall:
                        self.wfile.flush()
                        self.hub.stall_reached.set()
                        self.hub.stall_release.wait(600)
                        self.close_connection = True
                        return
                    want = min(want, stall - pos)
                chunk = f.read(want)
                if not chunk:
                    break
                if pos <= flip_at < pos + len(chunk):
                    buf = bytearray(chunk)
                    buf[flip_at - pos] ^= 0xFF
                    chunk = bytes(buf)
                self.wfile.write(chunk)
                pos += len(chunk)
                remaining -= len(chunk)


class _EntryNotFound(HubError):
    def __init__(self, commit_oid: str, path: str):
        super().__init__(404, f"Entry not found: {path}", "EntryNotFound")
        self.commit_oid = commit_oid
