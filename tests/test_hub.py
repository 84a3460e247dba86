"""sambar_artifacts.hub and `sambar push/pull` against the local Hub server, with the real client."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

# Fallback for a conftest.py that does not list the plugin yet (see tests/hub_fixtures.py).
from tests.hub_fixtures import hub, hub_repo_id, hub_server, hub_token  # noqa: F401  (fixtures)

import torch  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from sambar_cli.hub import app as hub_cli  # noqa: E402
from sambar_artifacts import hub as sambar_hub  # noqa: E402
from sambar_artifacts.bundle import Bundle, TaskCount, task_entry  # noqa: E402
from sambar_artifacts.card import card_metadata, render_card  # noqa: E402
from sambar_artifacts.errors import BundleError, SambarError  # noqa: E402
from sambar_artifacts.evaluate import result_record  # noqa: E402
from sambar_artifacts.hub import HubError, from_pretrained, pull, push_to_hub  # noqa: E402

from .factories import tiny_importance, tiny_state_dict  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:Use 'content=<...>':DeprecationWarning")

REPO_ROOT = Path(__file__).resolve().parents[1]


def make_bundle(path: Path, seed: int = 0, imp_seed: int = 1, weights_ref: dict | None = None, demos: dict | None = None) -> Bundle:
    sd = tiny_state_dict(seed)
    b = Bundle.create(
        sd,
        policy={"family": "generic", "config": {"hidden": 8}},
        importance=tiny_importance(sd, imp_seed),
        provenance={"granularity": "batch", "batch_size": 4, "num_batches": 2, "loss": "nll", "seed": 0},
        tasks=[
            task_entry("reach", "reach the goal", "pretrain", demos=demos),
            task_entry("push", "push the puck | gently", "pretrain"),
        ],
        task_count=TaskCount(3, 0),
        weights_ref=weights_ref,
    )
    b.save(path)
    return b


def file_shas(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def kw(hub, tmp_path: Path, token: str | bool | None = "default") -> dict:
    return {"endpoint": hub.url, "token": hub.token if token == "default" else token, "cache_dir": tmp_path / "hf-cache"}


def test_push_pull_round_trip_sha256_equal_and_source_recorded(hub, hub_repo_id, tmp_path) -> None:
    b = make_bundle(tmp_path / "b")
    info = push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
    assert hub.head(hub_repo_id) == info.oid
    remote = hub.files(hub_repo_id)
    assert {"sambar.json", "README.md", "model.safetensors", "importance.safetensors"} <= set(remote)
    assert remote["model.safetensors"].lfs and remote["importance.safetensors"].lfs

    pulled = pull(hub_repo_id, local_dir=tmp_path / "out", **kw(hub, tmp_path))
    assert pulled.verify() == []
    src, dst = file_shas(tmp_path / "b"), file_shas(tmp_path / "out")
    for rel in ("model.safetensors", "importance.safetensors"):
        assert dst[rel] == src[rel], rel
    assert pulled.lineage["source"] == {"repo_id": hub_repo_id, "revision": "main", "commit": info.oid}
    assert f"Pulled from `{hub_repo_id}`" in (tmp_path / "out" / "README.md").read_text()
    for name, t in b.state_dict().items():
        assert torch.equal(pulled.weights[name], t), name
    assert not list(tmp_path.glob(".out.*"))  # no temporary siblings left behind


def test_pulls_in_threads_stream_without_the_clients_chunking_and_restore_it(hub, hub_repo_id, tmp_path) -> None:
    """sambar's downloads switch the client's 10 MiB re-chunking off while they run (it cost more
    CPU than writing the file); two pulls side by side both come out whole, and the client's
    setting is back afterwards, for the caller's own downloads."""
    from concurrent.futures import ThreadPoolExecutor

    from huggingface_hub import constants

    before = constants.DOWNLOAD_CHUNK_SIZE
    for i in range(2):
        make_bundle(tmp_path / f"b{i}", seed=i)
        push_to_hub(tmp_path / f"b{i}", f"{hub_repo_id}-{i}", token=hub.token, endpoint=hub.url)
    with ThreadPoolExecutor(2) as ex:
        got = list(ex.map(lambda i: pull(f"{hub_repo_id}-{i}", local_dir=tmp_path / f"p{i}", **kw(hub, tmp_path)), range(2)))
    assert [g.verify() for g in got] == [[], []]
    for i in range(2):
        src, dst = file_shas(tmp_path / f"b{i}"), file_shas(tmp_path / f"p{i}")
        assert dst["model.safetensors"] == src["model.safetensors"] and dst["importance.safetensors"] == src["importance.safetensors"]
    assert constants.DOWNLOAD_CHUNK_SIZE == before and before is not None


def test_repush_of_unchanged_bundle_uploads_no_bytes_and_changed_importance_uploads_only_it(hub, hub_repo_id, tmp_path) -> None:
    make_bundle(tmp_path / "b")
    first = push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
    uploaded, commits = hub.bytes_uploaded, hub.commit_count(hub_repo_id)
    again = push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
    assert again.oid == first.oid
    assert hub.bytes_uploaded == uploaded and hub.commit_count(hub_repo_id) == commits

    # Same weights, new importance (what a finetune that only re-estimates Ω̄ produces).
    make_bundle(tmp_path / "b2", seed=0, imp_seed=7)
    second = push_to_hub(tmp_path / "b2", hub_repo_id, token=hub.token, endpoint=hub.url)
    assert second.oid != first.oid
    imp_size = (tmp_path / "b2" / "importance.safetensors").stat().st_size
    assert hub.bytes_uploaded - uploaded == imp_size  # no weight bytes


def test_second_commit_then_pull_first_by_revision_and_by_tag(hub, hub_repo_id, tmp_path) -> None:
    make_bundle(tmp_path / "v1", seed=0)
    c1 = push_to_hub(tmp_path / "v1", hub_repo_id, tag="v1", message="first bundle", token=hub.token, endpoint=hub.url)
    make_bundle(tmp_path / "v2", seed=5)
    c2 = push_to_hub(tmp_path / "v2", hub_repo_id, token=hub.token, endpoint=hub.url)
    assert c1.oid != c2.oid
    w1 = file_shas(tmp_path / "v1")["model.safetensors"]

    by_commit = pull(hub_repo_id, revision=c1.oid, local_dir=tmp_path / "a", **kw(hub, tmp_path))
    by_tag = pull(f"{hub_repo_id}@v1", local_dir=tmp_path / "b", **kw(hub, tmp_path))
    head = pull(hub_repo_id, local_dir=tmp_path / "c", **kw(hub, tmp_path))
    assert file_shas(tmp_path / "a")["model.safetensors"] == w1
    assert file_shas(tmp_path / "b")["model.safetensors"] == w1
    assert file_shas(tmp_path / "c")["model.safetensors"] == file_shas(tmp_path / "v2")["model.safetensors"]
    assert by_commit.lineage["source"]["commit"] == c1.oid
    assert by_tag.lineage["source"] == {"repo_id": hub_repo_id, "revision": "v1", "commit": c1.oid}
    assert head.lineage["source"]["commit"] == c2.oid

    # A branch push, and the tag cannot be moved silently.
    c3 = push_to_hub(tmp_path / "v1", hub_repo_id, revision="task-3", token=hub.token, endpoint=hub.url)
    assert hub.head(hub_repo_id, "task-3") == c3.oid and hub.head(hub_repo_id) == c2.oid
    with pytest.raises(HubError, match="tag 'v1' already exists"):
        push_to_hub(tmp_path / "v2", hub_repo_id, tag="v1", token=hub.token, endpoint=hub.url)


def test_stale_shards_of_an_earlier_push_are_deleted(hub, hub_repo_id, tmp_path) -> None:
    sd = tiny_state_dict(0)
    sharded = Bundle.create(sd, policy={"family": "generic", "config": {}}, tasks=[task_entry("reach", "reach", "pretrain")])
    sharded.save(tmp_path / "sharded", max_shard_bytes=200)
    assert any("-of-" in f for f in sharded.manifest.data["weights"]["files"])
    push_to_hub(tmp_path / "sharded", hub_repo_id, token=hub.token, endpoint=hub.url)
    make_bundle(tmp_path / "single")
    push_to_hub(tmp_path / "single", hub_repo_id, token=hub.token, endpoint=hub.url)
    remote = set(hub.files(hub_repo_id))
    assert not any("-of-" in p for p in remote) and "model.safetensors.index.json" not in remote
    pulled = pull(hub_repo_id, local_dir=tmp_path / "out", **kw(hub, tmp_path))
    assert pulled.verify() == []


def test_importance_only_bundle_resolves_pinned_weights_from_another_repo(hub, hub_repo_id, tmp_path) -> None:
    base_repo = hub_repo_id + "-base"
    base = make_bundle(tmp_path / "base")
    base_commit = push_to_hub(tmp_path / "base", base_repo, token=hub.token, endpoint=hub.url).oid
    entry = base.manifest.file_entry("model.safetensors")
    ref = {
        "repo_id": base_repo,
        "revision": base_commit,
        "repo_type": "model",
        "files": [{"path": "model.safetensors", "size": entry["size"], "sha256": entry["sha256"]}],
    }
    make_bundle(tmp_path / "imp", weights_ref=ref)
    assert not (tmp_path / "imp" / "model.safetensors").exists()

    uploaded = hub.bytes_uploaded
    push_to_hub(tmp_path / "imp", hub_repo_id, token=hub.token, endpoint=hub.url)
    # Only the importance went up: the weights stay in the base repo.
    assert hub.bytes_uploaded - uploaded == (tmp_path / "imp" / "importance.safetensors").stat().st_size
    assert "model.safetensors" not in hub.files(hub_repo_id)

    cache = tmp_path / "hf-cache"
    pulled = pull(hub_repo_id, local_dir=tmp_path / "out", **kw(hub, tmp_path))
    assert not (tmp_path / "out" / "model.safetensors").exists()
    assert pulled.has_weights
    for name, t in base.state_dict().items():
        assert torch.equal(pulled.weights[name], t), name
    # The pinned weights came through the normal Hub cache, at the pinned commit.
    cached = list(cache.glob(f"models--{base_repo.replace('/', '--')}/snapshots/{base_commit}/model.safetensors"))
    assert cached, "pinned weights are not in the Hub cache"
    assert card_metadata(pulled.manifest.data)["base_model"] == base_repo

    # A local importance-only bundle opened with from_pretrained fetches its pin too.
    local = from_pretrained(tmp_path / "imp", **kw(hub, tmp_path))
    assert local.has_weights


def test_importance_only_bundle_with_a_bad_pin(hub, hub_repo_id, tmp_path) -> None:
    base_repo = hub_repo_id + "-base"
    base = make_bundle(tmp_path / "base")
    base_commit = push_to_hub(tmp_path / "base", base_repo, token=hub.token, endpoint=hub.url).oid
    entry = dict(base.manifest.file_entry("model.safetensors"))
    entry.pop("role", None)
    wrong = {**entry, "sha256": "0" * 64}
    make_bundle(tmp_path / "imp", weights_ref={"repo_id": base_repo, "revision": base_commit, "files": [wrong]})
    with pytest.raises(BundleError, match=r"weights.ref: .*model.safetensors has sha256 .* the pin says 0000"):
        push_to_hub(tmp_path / "imp", hub_repo_id, token=hub.token, endpoint=hub.url)
    assert hub.head(hub_repo_id) is None  # refused before the repo was even created

    # Served corrupted, the pinned weights are refused on pull, naming the file and the pin.
    make_bundle(tmp_path / "imp2", weights_ref={"repo_id": base_repo, "revision": base_commit, "files": [entry]})
    push_to_hub(tmp_path / "imp2", hub_repo_id, token=hub.token, endpoint=hub.url)
    hub.corrupt_downloads = True
    with pytest.raises(BundleError, match=rf"weights.ref {base_repo}@{base_commit}: model.safetensors: sha256"):
        from_pretrained(tmp_path / "imp2", **kw(hub, tmp_path))


def test_private_repo_with_right_wrong_and_missing_token(hub, hub_repo_id, tmp_path) -> None:
    make_bundle(tmp_path / "b")
    info = push_to_hub(tmp_path / "b", hub_repo_id, private=True, token=hub.token, endpoint=hub.url)
    assert hub.repos[hub_repo_id].private
    assert pull(hub_repo_id, local_dir=tmp_path / "ok", **kw(hub, tmp_path)).verify() == []

    with pytest.raises(HubError, match="repository not found"):
        pull(hub_repo_id, local_dir=tmp_path / "none", endpoint=hub.url, token=False, cache_dir=tmp_path / "fresh")
    with pytest.raises(HubError, match=r"refused the token \(401"):
        pull(hub_repo_id, local_dir=tmp_path / "wrong", endpoint=hub.url, token="hf_wrong", cache_dir=tmp_path / "fresh")
    for token in ("hf_wrong", hub.read_token):
        with pytest.raises(HubError, match="401|403"):
            push_to_hub(tmp_path / "b", hub_repo_id, message="evil", token=token, endpoint=hub.url)
    assert hub.head(hub_repo_id) == info.oid
    assert not (tmp_path / "none").exists() and not (tmp_path / "wrong").exists()
    # --private never publishes into an existing public repo.
    public = hub_repo_id + "-public"
    push_to_hub(tmp_path / "b", public, token=hub.token, endpoint=hub.url)
    with pytest.raises(HubError, match="exists and is public"):
        push_to_hub(tmp_path / "b", public, private=True, token=hub.token, endpoint=hub.url)


def test_corrupted_download_is_refused_and_nothing_is_left(hub, hub_repo_id, tmp_path) -> None:
    make_bundle(tmp_path / "b")
    push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
    empty = tmp_path / "empty"
    empty.mkdir()
    hub.corrupt_downloads = True
    for target in (tmp_path / "absent", empty):
        with pytest.raises(BundleError, match=r"@[0-9a-f]{12}: (model|importance)\.safetensors: sha256 of the download is .*, the manifest says"):
            pull(hub_repo_id, local_dir=target, **kw(hub, tmp_path))
    assert not (tmp_path / "absent").exists()
    assert list(empty.iterdir()) == []
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    # The bad copies were purged from the cache: with the network healthy again the same pull works.
    hub.corrupt_downloads = False
    assert pull(hub_repo_id, local_dir=empty, **kw(hub, tmp_path)).verify() == []


def test_dropped_upload_gives_clear_error_and_no_half_commit(hub, hub_repo_id, tmp_path) -> None:
    make_bundle(tmp_path / "b")
    push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
    head, commits = hub.head(hub_repo_id), hub.commit_count(hub_repo_id)
    before = hub.files(hub_repo_id)
    make_bundle(tmp_path / "b2", seed=3, imp_seed=4)
    hub.drop_upload_after_bytes = 64
    hub.upload_links_single_use = True  # the client's retry of a cut PUT fails fast
    with pytest.raises(HubError, match=r"push failed: .*Error while uploading '(model|importance)\.safetensors'"):
        push_to_hub(tmp_path / "b2", hub_repo_id, token=hub.token, endpoint=hub.url)
    assert hub.head(hub_repo_id) == head and hub.commit_count(hub_repo_id) == commits
    assert hub.files(hub_repo_id) == before
    # One cut that the client's own retry gets past: the push lands whole.
    hub.reset_faults()
    hub.drop_upload_after_bytes, hub.drop_upload_limit = 64, 1
    info = push_to_hub(tmp_path / "b2", hub_repo_id, token=hub.token, endpoint=hub.url)
    assert hub.uploads_dropped == 1
    assert pull(hub_repo_id, revision=info.oid, local_dir=tmp_path / "out", **kw(hub, tmp_path)).verify() == []


def test_bad_input(hub, hub_repo_id, tmp_path) -> None:
    make_bundle(tmp_path / "b")
    for bad in ("name", "a/b/c", "-a/b", "a--b/c", "a/b..c", "a/b.git", "", "a/" + "x" * 97):
        with pytest.raises(HubError, match="expected ORG/NAME|must not end"):
            push_to_hub(tmp_path / "b", bad, token=hub.token, endpoint=hub.url)
        with pytest.raises(HubError):
            pull(bad, local_dir=tmp_path / "x", **kw(hub, tmp_path))
    push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
    with pytest.raises(HubError, match="revision 'nope' does not exist"):
        pull(hub_repo_id, revision="nope", local_dir=tmp_path / "x", **kw(hub, tmp_path))
    with pytest.raises(HubError, match="repository not found"):
        pull(hub_repo_id + "-missing", local_dir=tmp_path / "x", **kw(hub, tmp_path))
    assert not (tmp_path / "x").exists()

    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    requests = len(hub.requests)
    with pytest.raises(HubError, match="directory is not empty"):
        pull(hub_repo_id, local_dir=full, **kw(hub, tmp_path))
    assert len(hub.requests) == requests  # refused before any download
    assert (full / "keep.txt").read_text() == "mine"
    # --overwrite replaces only a bundle (or an empty directory), never other files (issue 27)
    with pytest.raises(SambarError, match="is not a bundle"):
        pull(hub_repo_id, local_dir=full, overwrite=True, **kw(hub, tmp_path))
    assert (full / "keep.txt").read_text() == "mine"
    (full / "keep.txt").unlink()
    assert pull(hub_repo_id, local_dir=full, **kw(hub, tmp_path)).verify() == []
    assert pull(hub_repo_id, local_dir=full, overwrite=True, **kw(hub, tmp_path)).verify() == []

    # A bundle that fails verify is refused before anything is sent.
    weights = tmp_path / "b" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="refusing to push a bundle that fails verify: model.safetensors: sha256"):
        push_to_hub(tmp_path / "b", hub_repo_id + "-bad", token=hub.token, endpoint=hub.url)
    assert hub.head(hub_repo_id + "-bad") is None
    with pytest.raises(HubError, match="neither|no such bundle directory"):
        from_pretrained(tmp_path / "does-not-exist")


def test_model_card(hub, hub_repo_id, tmp_path) -> None:
    b = make_bundle(tmp_path / "b", demos={"dataset": "sambar-test/reach-demos", "sha256": "0" * 64})
    results = {"reach": {0: [True, True, False, True], 1: [True, False, True, True]},
               "push": {0: [False, True, False, False], 1: [True, False, False, False]}}
    b.record_evaluation(result_record(results, suite="metaworld", pretrain_tasks=["reach", "push"]))
    push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
    assert any(r["path"] == "/api/validate-yaml" for r in hub.requests)  # the client checked the card
    pulled = pull(hub_repo_id, local_dir=tmp_path / "out", **kw(hub, tmp_path))
    text = (tmp_path / "out" / "README.md").read_text()
    assert text.startswith("---\nlibrary_name: sambar-artifacts\n")
    meta = yaml.safe_load(text.split("---\n")[1])
    assert meta["library_name"] == "sambar-artifacts"
    assert meta["tags"] == ["sambar", "continual-learning", "robotics"]
    assert meta["datasets"] == ["sambar-test/reach-demos"]
    results_entry = meta["model-index"][0]["results"][0]
    assert results_entry["dataset"]["type"] == "metaworld"
    values = {m["name"]: m["value"] for m in results_entry["metrics"]}
    assert values["Pretrain SR (%)"] == 50.0 and values["reach SR (%)"] == 75.0
    assert "## Latest evaluation" in text and "| reach | pretrain | 75.0 |" in text
    assert "## Task ledger" in text and "push the puck \\| gently" in text
    assert "## Continue finetuning" in text and "sambar finetune" in text
    assert "3 pretraining + 0 finetuned" in text
    assert pulled.verify() == []
    # No evaluation, no weights ref: no model-index, no base_model, still valid front matter.
    bare = render_card({"policy": {"family": "x"}, "task_count": {"pretrain": 0, "finetune": 0}})
    assert set(yaml.safe_load(bare.split("---\n")[1])) == {"library_name", "tags", "pipeline_tag"}


def test_cli_push_and_pull_and_tokens_never_shown(hub, hub_repo_id, tmp_path, monkeypatch) -> None:
    make_bundle(tmp_path / "b")
    monkeypatch.setenv("HF_TOKEN", hub.token)  # the only way the CLI gets a token
    runner = CliRunner()
    res = runner.invoke(hub_cli, ["push", str(tmp_path / "b"), hub_repo_id, "--tag", "v1", "--message", "from the CLI"])
    assert res.exit_code == 0, res.output
    assert f"to {hub_repo_id}@main: commit {hub.head(hub_repo_id)}, tag v1" in res.stdout
    res = runner.invoke(hub_cli, ["pull", f"{hub_repo_id}@v1", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    assert "verified" in res.stdout
    assert Bundle.load(tmp_path / "out").verify() == []

    res = runner.invoke(hub_cli, ["pull", "not-a-repo-id", str(tmp_path / "x")])
    assert res.exit_code == 1
    assert res.stderr.strip().count("\n") == 0 and "expected ORG/NAME" in res.stderr
    res = runner.invoke(hub_cli, ["pull", hub_repo_id, str(tmp_path / "out")])
    assert res.exit_code == 1 and "directory is not empty (pass --overwrite" in res.stderr

    secret = hub.token.encode()
    for root in (tmp_path / "b", tmp_path / "out"):
        for p in root.rglob("*"):
            assert not p.is_file() or secret not in p.read_bytes(), p
    assert hub.token not in res.stdout + res.stderr


def test_offline_pull_from_cache(hub, hub_repo_id, tmp_path) -> None:
    """HF_HUB_OFFLINE=1 (read at import, so in a fresh process) pulls from the Hub cache alone.

    The same process also shows that importing the hub module and CLI does not import the client.
    """
    base = make_bundle(tmp_path / "base")
    base_repo = hub_repo_id + "-base"
    base_commit = push_to_hub(tmp_path / "base", base_repo, token=hub.token, endpoint=hub.url).oid
    entry = {k: v for k, v in base.manifest.file_entry("model.safetensors").items() if k != "role"}
    make_bundle(tmp_path / "imp", weights_ref={"repo_id": base_repo, "revision": base_commit, "files": [entry]})
    push_to_hub(tmp_path / "imp", hub_repo_id, token=hub.token, endpoint=hub.url)
    pull(hub_repo_id, local_dir=tmp_path / "online", token=hub.token, endpoint=hub.url)  # fills the default cache

    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    env.pop("HF_TOKEN", None)
    script = """
import json, sys
import sambar_cli.hub
lazy = "huggingface_hub" not in sys.modules
from typer.testing import CliRunner
runner = CliRunner()
runs = [runner.invoke(sambar_cli.hub.app, ["pull", repo, out]) for repo, out in zip(sys.argv[1::2], sys.argv[2::2])]
print(json.dumps({"lazy": lazy, "runs": [[r.exit_code, r.stdout, r.stderr] for r in runs]}))
"""
    seen = len(hub.requests)
    proc = subprocess.run(
        [sys.executable, "-c", script, hub_repo_id, str(tmp_path / "offline"),
         hub_repo_id + "-never-pulled", str(tmp_path / "nothing")],
        env=env, capture_output=True, text=True, timeout=120, cwd=REPO_ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["lazy"], "importing sambar_artifacts.hub / cli.hub imported huggingface_hub"
    assert len(hub.requests) == seen, "the offline pull talked to the Hub"

    (code, stdout, stderr), (code2, _, stderr2) = out["runs"]
    assert code == 0, stderr
    assert "weights pinned to" in stdout
    pulled = Bundle.load(tmp_path / "offline")
    assert pulled.verify() == [] and pulled.lineage["source"]["repo_id"] == hub_repo_id
    # Offline and not cached: a clear one-line error, exit 1, nothing written.
    assert code2 == 1
    assert "not in the local cache" in stderr2 and stderr2.strip().count("\n") == 0
    assert not (tmp_path / "nothing").exists()
    assert sambar_hub.check_repo_id("org/name") == "org/name"


def test_a_pull_killed_mid_file_resumes_in_the_next_process(hub, hub_repo_id, tmp_path) -> None:
    """SIGKILL while a tensor file is half downloaded; the next pull (another process) asks only
    for the rest (one HTTP 206), removes the client's orphaned partial files of that blob, leaves
    no partial file in the cache, and its bundle is the pushed one."""
    import signal
    import time

    g = torch.Generator().manual_seed(0)
    sd = {"enc.weight": torch.randn(6 << 20, generator=g), "enc.bias": torch.randn(8, generator=g)}  # 24 MiB files
    b = Bundle.create(sd, policy={"family": "generic", "config": {"hidden": 8}},
                      importance={k: torch.rand(v.shape, generator=g) for k, v in sd.items()},
                      provenance={"granularity": "batch", "batch_size": 4, "num_batches": 2, "loss": "nll", "seed": 0},
                      tasks=[task_entry("reach", "reach the goal", "pretrain")], task_count=TaskCount(1, 0))
    b.save(tmp_path / "b")
    push_to_hub(tmp_path / "b", hub_repo_id, token=hub.token, endpoint=hub.url)
    cache = tmp_path / "hf-cache"
    size = (tmp_path / "b" / "model.safetensors").stat().st_size
    half = size // 2  # both tensor files are this large: the first one downloaded is held half way
    chunk = 10 << 20  # most of the held half: sambar's download writes each read as it comes
    hub.stall_download_after_bytes = half
    hub.stall_release.clear()
    env = {**os.environ, "HF_HUB_CACHE": str(cache), "HF_TOKEN": hub.token, "HF_ENDPOINT": hub.url,
           "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "sambar_cli", "pull", hub_repo_id, str(tmp_path / "first")], env=env,
                            cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        assert hub.stall_reached.wait(120), "the pull never reached the held body"
        deadline = time.monotonic() + 60
        while not any(p.stat().st_size >= chunk for p in cache.rglob("*.sambar-partial")):
            assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        hub.stall_download_after_bytes = None
        hub.stall_release.set()
    (partial,) = cache.rglob("*.sambar-partial")
    assert chunk <= partial.stat().st_size <= half and not (tmp_path / "first" / "sambar.json").exists()
    orphan = partial.with_name(partial.name.replace(".sambar-partial", ".0123abcd.incomplete"))  # the client's, of a dead process
    orphan.write_bytes(b"x" * 1000)

    seen = len(hub.requests)
    pulled = pull(hub_repo_id, local_dir=tmp_path / "second", **kw(hub, tmp_path))
    ranged = [r for r in hub.requests[seen:] if r["status"] == 206]
    assert len(ranged) == 1, hub.requests[seen:]
    assert pulled.content_id == b.content_id and pulled.verify() == []
    assert file_shas(tmp_path / "second")["model.safetensors"] == file_shas(tmp_path / "b")["model.safetensors"]
    assert not list(cache.rglob("*.sambar-partial")) and not list(cache.rglob("*.incomplete"))


def test_init_from_a_hub_checkpoint_repo_fetches_configs_and_safetensors_only(hub, hub_repo_id, tmp_path) -> None:
    """`sambar init ORG/NAME` (a LeRobot-style save_pretrained folder on the Hub): no pickle is fetched."""
    import json as _json

    from huggingface_hub import HfApi
    from safetensors.torch import save_file
    from typer.testing import CliRunner

    from sambar_cli.main import app

    folder = tmp_path / "ckpt"
    folder.mkdir()
    sd = {"layer.weight": torch.randn(3, 4), "layer.bias": torch.randn(3)}
    save_file(sd, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(_json.dumps({"hidden": 3}))
    (folder / "optimizer.bin").write_bytes(b"not a pickle we will ever open")
    api = HfApi(endpoint=hub.url, token=hub.token)
    api.create_repo(hub_repo_id)
    api.upload_folder(repo_id=hub_repo_id, folder_path=str(folder))
    local = sambar_hub.fetch_checkpoint(hub_repo_id, endpoint=hub.url, token=hub.token, cache_dir=tmp_path / "cache")
    assert sorted(p.name for p in local.iterdir()) == ["config.json", "model.safetensors"]  # the .bin never came
    r = CliRunner().invoke(app, ["init", hub_repo_id, "--out", str(tmp_path / "b")])
    assert r.exit_code == 0, r.output
    b = Bundle.load(tmp_path / "b")
    assert b.policy["config"] == {"hidden": 3} and torch.equal(b.weights["layer.weight"], sd["layer.weight"])
    assert b.lineage["operation"]["params"]["checkpoint"] == hub_repo_id
    r = CliRunner().invoke(app, ["init", hub_repo_id + "-nope", "--out", str(tmp_path / "c")])
    assert r.exit_code == 1 and "error:" in r.output and not (tmp_path / "c").exists()
