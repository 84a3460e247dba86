"""Hub push benchmark: bytes sent on a first push vs. re-pushes whose weights did not change.

Runs the real ``huggingface_hub`` client (Xet disabled, plain LFS) against the project's local
Hub server (``tests/hubserver.py``, 127.0.0.1, port 0), which counts every body byte it reads:
``LFS PUT bytes`` are the file contents uploaded to storage, ``all request bytes`` add the API
calls (preupload samples, the ndjson commit with the small files inlined, refs).

Scenarios, on one bundle of float32 weights and float32 importance (``--params`` parameters each;
default 8M, i.e. 32 MB + 32 MB):

1. first push      -- a new repo: everything goes up.
2. re-push same    -- the same directory again: nothing changed, no commit, no upload.
3. new importance  -- same weights, re-estimated Ω̄ and one more task (what a finetune that
                      froze the weights produces): only the importance and the small files go up.
4. importance-only -- a bundle pinning its weights to repo 1 (weights by reference) pushed to a
                      second repo: only the importance goes up.

    python benchmarks/bench_hub.py                 # prints a table
    python benchmarks/bench_hub.py --write-docs    # also (re)writes docs/benchmarks-hub.md

With ``.hub1/`` present (``bash .ci/hub-majors.sh`` creates it) the same scenarios are run again
in a subprocess under huggingface_hub 1.x, and both are reported.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from hubserver import HubServer  # noqa: E402

# The client reads these once, at import: the server must be up before huggingface_hub loads.
_SERVER = HubServer().start()
_HF_HOME = tempfile.mkdtemp(prefix="bench-hub-home-")
for _name in ("HF_TOKEN", "HUGGING_FACE_HUB_TOKEN", "HF_HUB_OFFLINE", "HF_HUB_CACHE"):
    os.environ.pop(_name, None)
os.environ.update(
    HF_ENDPOINT=_SERVER.url,
    HF_HOME=_HF_HOME,
    HF_HUB_DISABLE_XET="1",
    HF_HUB_DISABLE_TELEMETRY="1",
    HF_HUB_DISABLE_PROGRESS_BARS="1",
)

import torch  # noqa: E402

import huggingface_hub  # noqa: E402
from sambar_artifacts.bundle import Bundle, TaskCount, task_entry  # noqa: E402
from sambar_artifacts.hub import push_to_hub  # noqa: E402

DOC = ROOT / "docs" / "benchmarks-hub.md"


def _bundle(path: Path, params: int, weights_seed: int, imp_seed: int, tasks: int, weights_ref: dict | None = None) -> Bundle:
    g = torch.Generator().manual_seed(weights_seed)
    rows = max(1, params // 1024)
    sd = {"net.weight": torch.randn(rows, 1024, generator=g), "net.bias": torch.randn(1024, generator=g)}
    gi = torch.Generator().manual_seed(imp_seed)
    imp = {k: torch.rand(v.shape, generator=gi) for k, v in sd.items()}
    ledger = [task_entry(f"task-{i}", f"do task {i}", "pretrain" if i < 2 else "finetune") for i in range(tasks)]
    b = Bundle.create(
        sd,
        policy={"family": "generic", "config": {}},
        importance=imp,
        provenance={"granularity": "batch", "loss": "nll"},
        tasks=ledger,
        task_count=TaskCount(2, tasks - 2),
        weights_ref=weights_ref,
    )
    b.save(path)
    return b


def _measure(name: str, path: Path, repo_id: str) -> dict:
    s = _SERVER
    put0, all0, commits0 = s.bytes_uploaded, s.bytes_received, len(s.repos[repo_id].commits) if repo_id in s.repos else 0
    t0 = time.perf_counter()
    info = push_to_hub(path, repo_id, token=s.token, endpoint=s.url)
    wall = time.perf_counter() - t0
    files = {f.name: f.stat().st_size for f in path.iterdir()}
    return {
        "scenario": name,
        "bundle_bytes": sum(files.values()),
        "weights_bytes": files.get("model.safetensors", 0),
        "importance_bytes": files.get("importance.safetensors", 0),
        "lfs_put_bytes": s.bytes_uploaded - put0,
        "request_bytes": s.bytes_received - all0,
        "new_commit": len(s.repos[repo_id].commits) - commits0 > 0,
        "seconds": round(wall, 3),
        "commit": info.oid,
    }


def run(params: int) -> dict:
    work = Path(tempfile.mkdtemp(prefix="bench-hub-"))
    repo, repo2 = "bench/policy", "bench/policy-importance"
    rows = []
    b1 = _bundle(work / "v1", params, 0, 1, tasks=2)
    rows.append(_measure("first push", work / "v1", repo))
    rows.append(_measure("re-push same", work / "v1", repo))
    _bundle(work / "v2", params, 0, 2, tasks=3)
    rows.append(_measure("new importance, same weights", work / "v2", repo))
    entry = {k: v for k, v in b1.manifest.file_entry("model.safetensors").items() if k != "role"}
    ref = {"repo_id": repo, "revision": rows[0]["commit"], "repo_type": "model", "files": [entry]}
    _bundle(work / "imp", params, 0, 3, tasks=3, weights_ref=ref)
    rows.append(_measure("importance-only (pinned weights)", work / "imp", repo2))
    return {
        "huggingface_hub": huggingface_hub.__version__,
        "python": platform.python_version(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "params": params,
        "rows": rows,
    }


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 10_000 else f"{n} B"


def table(result: dict) -> str:
    lines = [
        f"huggingface_hub {result['huggingface_hub']} (Python {result['python']}, {result['machine']}), "
        f"{result['params']:,} parameters per tensor set",
        "",
        "| scenario | bundle on disk | weights | importance | LFS PUT bytes (exact) | all request bytes (exact) | new commit | seconds |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['scenario']} | {_mb(r['bundle_bytes'])} | {_mb(r['weights_bytes'])} | {_mb(r['importance_bytes'])} | "
            f"{r['lfs_put_bytes']:,} | {r['request_bytes']:,} | {'yes' if r['new_commit'] else 'no'} | {r['seconds']} |"
        )
    return "\n".join(lines)


def write_doc(results: list[dict]) -> None:
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d")
    parts = [
        "# Hub push benchmark: bytes sent",
        "",
        f"Generated by `python benchmarks/bench_hub.py --write-docs` on {date}. The real `huggingface_hub` client "
        "(Xet disabled, plain LFS) pushes bundles with `sambar_artifacts.hub.push_to_hub` to the project's local "
        "Hub server (`tests/hubserver.py`), which counts every request body byte it reads. *LFS PUT bytes* are "
        "file contents uploaded to storage; *all request bytes* add the API calls (preupload samples, the ndjson "
        "commit with the small files — manifest, card — inlined as base64, refs, tags).",
        "",
        "What it shows: a re-push of an unchanged bundle sends no file bytes and makes no commit (the client drops "
        "files whose remote oid from `preupload` matches its own sha256, and the LFS batch answer has no upload "
        "action for content the repo already stores); a bundle whose weights did not change uploads only the "
        "importance; an importance-only bundle never uploads weights at all.",
        "",
    ]
    for r in results:
        parts += [f"## huggingface_hub {r['huggingface_hub']}", "", table(r), ""]
    parts += [
        "Notes: the loopback server makes the *seconds* column a measure of hashing and client overhead, not of a "
        "network. The byte counts follow from the client's plain-LFS protocol, which the local server implements; "
        "they were not measured against huggingface.co. With Xet (the client's default there) this path was not "
        "measured either: there, content already stored is deduplicated by Xet's chunk store instead of the LFS "
        "batch answer, and the commit still drops files whose preupload oid matches.",
        "",
    ]
    DOC.write_text("\n".join(parts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", type=int, default=8_000_000, help="parameters per tensor set (float32)")
    ap.add_argument("--write-docs", action="store_true", help=f"(re)write {DOC.relative_to(ROOT)}")
    ap.add_argument("--json", action="store_true", help="print the result as JSON only (used for the 1.x rerun)")
    ap.add_argument("--no-majors", action="store_true", help="do not rerun under huggingface_hub 1.x from .hub1/")
    args = ap.parse_args()
    try:
        results = [run(args.params)]
    finally:
        _SERVER.stop()
    if args.json:
        print(json.dumps(results[0]))
        return
    hub1 = ROOT / ".hub1"
    if not args.no_majors and (hub1 / "huggingface_hub").is_dir() and not huggingface_hub.__version__.startswith("1."):
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(hub1), os.environ.get("PYTHONPATH", "")])}
        out = subprocess.run(
            [sys.executable, __file__, "--json", "--params", str(args.params)], env=env, capture_output=True, text=True
        )
        if out.returncode == 0:
            results.append(json.loads(out.stdout.strip().splitlines()[-1]))
        else:
            print(f"bench_hub: the 1.x rerun failed: {out.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
    for r in results:
        print(table(r), end="\n\n")
    if args.write_docs:
        write_doc(results)
        print(f"wrote {DOC.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
