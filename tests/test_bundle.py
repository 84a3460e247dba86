"""Bundle library: round trips, sharding, atomicity, lazy loading and every refusal."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from sambar_artifacts.bundle import Bundle, TaskCount, task_entry
from sambar_artifacts.errors import BundleError, SambarError, SpecVersionError
from sambar_artifacts.tensor_read import LazyTensors, open_checkpoint, read_header

from .factories import tiny_importance


def _manifest(path: Path) -> dict:
    return json.loads((path / "sambar.json").read_text())


def _write_manifest(path: Path, data: dict) -> None:
    (path / "sambar.json").write_text(json.dumps(data))


def test_round_trip_preserves_tensors_and_ledger(saved_bundle, state_dict):
    b = Bundle.load(saved_bundle.path)
    assert b.verify() == []
    for k, v in state_dict.items():
        assert torch.equal(b.weights[k], v)
    assert set(b.importance) == set(state_dict) - {"norm.running_mean"}
    assert b.task_count == TaskCount(3, 0) and b.task_count.total == 3
    assert [t["name"] for t in b.tasks] == ["reach", "push"]
    assert b.manifest.importance_provenance["task_count"] == 3
    assert b.content_id == saved_bundle.content_id
    # header metadata as Hugging Face tools expect
    _, meta = read_header(b.path / "model.safetensors")
    assert meta["format"] == "pt"
    assert (b.path / "README.md").read_text().startswith("---\nlibrary_name: sambar-artifacts")


def test_content_id_is_stable_and_tracks_content(tmp_path, state_dict):
    imp = tiny_importance(state_dict)
    kw = dict(policy={"family": "generic", "config": {}}, importance=imp, task_count=TaskCount(1, 0))
    a = Bundle.create(state_dict, **kw)
    a.save(tmp_path / "a")
    b = Bundle.create(state_dict, **kw)
    b.save(tmp_path / "b")
    assert a.content_id == b.content_id
    changed = dict(state_dict, **{"net.0.bias": state_dict["net.0.bias"] + 1})
    c = Bundle.create(changed, **kw)
    c.save(tmp_path / "c")
    assert c.content_id != a.content_id
    # recording an evaluation keeps the id and the bundle valid
    a.record_evaluation({"suite": "toy", "metrics": {"weighted_avg_sr": {"mean": 0.5}}})
    again = Bundle.load(tmp_path / "a")
    assert again.content_id == a.content_id and again.verify() == []
    assert again.manifest.evaluations[0]["suite"] == "toy"


def test_sharded_save_uses_hugging_face_layout(tmp_path, state_dict):
    b = Bundle.create(state_dict, policy={"family": "generic", "config": {}}, importance=tiny_importance(state_dict), task_count=TaskCount(1, 0))
    b.save(tmp_path / "s", max_shard_bytes=100)
    names = sorted(p.name for p in (tmp_path / "s").iterdir())
    assert "model.safetensors.index.json" in names and "importance.safetensors.index.json" in names
    shards = [n for n in names if n.startswith("model-")]
    assert len(shards) > 1 and all(n.endswith(f"-of-{len(shards):05d}.safetensors") for n in shards)
    index = json.loads((tmp_path / "s" / "model.safetensors.index.json").read_text())
    assert set(index["weight_map"]) == set(state_dict)
    loaded = Bundle.load(tmp_path / "s")
    assert loaded.verify() == []
    assert all(torch.equal(loaded.weights[k], v) for k, v in state_dict.items())
    # the sharded checkpoint also opens as a plain Hugging Face checkpoint directory
    assert set(open_checkpoint(tmp_path / "s")) == set(state_dict)


def test_lazy_load_reads_one_tensor_at_a_time(saved_bundle):
    b = Bundle.load(saved_bundle.path)
    assert isinstance(b.weights, LazyTensors)
    info = b.weights.info("net.0.weight")
    assert info.shape == (8, 5) and info.dtype == "F32"
    assert b.weights["net.2.bias"].shape == (3,)


def test_existing_output_is_refused_unless_overwrite(saved_bundle, state_dict):
    before = _manifest(saved_bundle.path)
    b = Bundle.create(state_dict, policy={"family": "generic", "config": {}})
    with pytest.raises(SambarError, match="already exists"):
        b.save(saved_bundle.path)
    assert _manifest(saved_bundle.path) == before
    b.save(saved_bundle.path, overwrite=True)
    assert Bundle.load(saved_bundle.path).importance is None
    assert [p.name for p in saved_bundle.path.parent.iterdir()] == ["bundle"]  # no temp leftovers


def test_interrupted_save_leaves_old_bundle_intact(saved_bundle, state_dict):
    class Boom(dict):
        pass

    before = _manifest(saved_bundle.path)
    b = Bundle.create(state_dict, policy={"family": "generic", "config": {}})
    calls = {"n": 0}
    real = b.weights.__class__.__getitem__

    def failing(self, name):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt("simulated crash mid-save")
        return real(self, name)

    b.weights.__class__.__getitem__ = failing
    try:
        with pytest.raises(KeyboardInterrupt):
            b.save(saved_bundle.path, overwrite=True)
    finally:
        b.weights.__class__.__getitem__ = real
    assert _manifest(saved_bundle.path) == before
    assert Bundle.load(saved_bundle.path).verify() == []
    assert [p.name for p in saved_bundle.path.parent.iterdir()] == ["bundle"]


def test_derive_extends_ledger_and_lineage(saved_bundle):
    parent = Bundle.load(saved_bundle.path)
    child = parent.derive(
        operation={"kind": "finetune", "method": "sft", "params": {"lr": 1e-4}},
        new_tasks=[task_entry("open", "open the drawer", "finetune", method="sft")],
        importance={k: v * 0.5 for k, v in parent.importance.to_dict().items()},
    )
    assert child.manifest.importance_provenance["task_count"] == 4
    assert child.task_count == TaskCount(3, 1)
    path = child.save(saved_bundle.path.parent / "child")
    loaded = Bundle.load(path)
    assert loaded.lineage["parents"][0]["content_id"] == parent.content_id
    assert loaded.lineage["ancestors"] == [parent.content_id]
    assert loaded.verify() == []
    with pytest.raises(BundleError, match="no new importance was given"):
        parent.derive(operation={"kind": "finetune"}, new_tasks=[task_entry("x", "x", "finetune")])
    dropped = parent.derive(operation={"kind": "finetune"}, new_tasks=[task_entry("x", "x", "finetune")], drop_importance=True)
    assert dropped.importance is None


# --------------------------------------------------------------------------- refusals


def test_truncated_weights_are_refused(saved_bundle):
    f = saved_bundle.path / "model.safetensors"
    f.write_bytes(f.read_bytes()[:-10])
    with pytest.raises(BundleError, match=r"model.safetensors: size is"):
        Bundle.load(saved_bundle.path)


def test_truncated_checkpoint_and_oversized_header_are_refused(tmp_path, state_dict):
    save_file(state_dict, tmp_path / "ok.safetensors")
    raw = (tmp_path / "ok.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(raw[:-7])
    with pytest.raises(BundleError, match=r"cut.safetensors: truncated"):
        open_checkpoint(tmp_path / "cut.safetensors")
    (tmp_path / "big.safetensors").write_bytes(struct.pack("<Q", 200_000_000) + b"{}")
    with pytest.raises(BundleError, match=r"big.safetensors: safetensors header of 200000000 bytes is over the limit"):
        open_checkpoint(tmp_path / "big.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(struct.pack("<Q", 4) + b"nope")
    with pytest.raises(BundleError, match=r"junk.safetensors: corrupted safetensors header"):
        open_checkpoint(tmp_path / "junk.safetensors")


def test_corrupted_bytes_fail_verify_naming_the_file(saved_bundle):
    f = saved_bundle.path / "importance.safetensors"
    raw = bytearray(f.read_bytes())
    raw[-1] ^= 0xFF
    f.write_bytes(bytes(raw))
    problems = Bundle.load(saved_bundle.path).verify()
    assert any(p.startswith("importance.safetensors: sha256 is") for p in problems)


def test_manifest_not_json_or_failing_schema(saved_bundle):
    (saved_bundle.path / "sambar.json").write_text("{not json")
    with pytest.raises(BundleError, match=r"sambar.json: manifest is not valid JSON"):
        Bundle.load(saved_bundle.path)
    data = json.loads(json.dumps(saved_bundle.manifest.data))
    data["task_count"]["pretrain"] = -1
    _write_manifest(saved_bundle.path, data)
    with pytest.raises(BundleError, match=r"sambar.json: manifest fails the schema at task_count/pretrain"):
        Bundle.load(saved_bundle.path)


def test_newer_major_refused_newer_minor_kept_with_warning(saved_bundle):
    data = json.loads(json.dumps(saved_bundle.manifest.data))
    data["spec_version"] = "2.0"
    _write_manifest(saved_bundle.path, data)
    with pytest.raises(SpecVersionError, match=r"format 2\.0 is newer than this reader supports \(1\.1"):
        Bundle.load(saved_bundle.path)
    data["spec_version"] = "1.7"
    data["future_field"] = {"x": 1}
    _write_manifest(saved_bundle.path, data)
    with pytest.warns(UserWarning, match="future_field"):
        b = Bundle.load(saved_bundle.path)
    assert b.manifest.data["future_field"] == {"x": 1}


def test_file_entries_outside_the_bundle_are_refused(saved_bundle, tmp_path):
    data = json.loads(json.dumps(saved_bundle.manifest.data))
    for bad in ("../x", "/etc/passwd"):
        d = json.loads(json.dumps(data))
        d["files"].append({"path": bad, "size": 1, "sha256": "0" * 64})
        _write_manifest(saved_bundle.path, d)
        with pytest.raises(BundleError, match="sambar.json: manifest fails the schema|points outside the bundle"):
            Bundle.load(saved_bundle.path)
    outside = tmp_path / "outside.txt"
    outside.write_text("secret")
    (saved_bundle.path / "link.txt").symlink_to(outside)
    d = json.loads(json.dumps(data))
    d["files"].append({"path": "link.txt", "size": 6, "sha256": "0" * 64})
    _write_manifest(saved_bundle.path, d)
    with pytest.raises(BundleError, match="link.txt' points outside the bundle"):
        Bundle.load(saved_bundle.path)


def test_size_mismatch_is_refused(saved_bundle):
    data = json.loads(json.dumps(saved_bundle.manifest.data))
    data["files"][0]["size"] += 1
    _write_manifest(saved_bundle.path, data)
    with pytest.raises(BundleError, match="the manifest says"):
        Bundle.load(saved_bundle.path)


def test_importance_disagreeing_with_weights_is_refused(state_dict):
    imp = tiny_importance(state_dict)
    with pytest.raises(BundleError, match="has shape"):
        Bundle.create(state_dict, policy={"family": "g"}, importance={**imp, "net.0.bias": torch.rand(2)})
    with pytest.raises(BundleError, match="has no weight of that name"):
        Bundle.create(state_dict, policy={"family": "g"}, importance={**imp, "ghost": torch.rand(2)})


@pytest.mark.parametrize(
    "value,match",
    [(float("nan"), "NaN or Inf"), (float("inf"), "NaN or Inf"), (-1.0, "negative values")],
)
def test_bad_importance_values_are_refused(state_dict, value, match):
    imp = tiny_importance(state_dict)
    imp["net.0.bias"][0] = value
    with pytest.raises(BundleError, match=match):
        Bundle.create(state_dict, policy={"family": "g"}, importance=imp)


def test_float16_importance_is_refused(state_dict):
    imp = {k: v.half() for k, v in tiny_importance(state_dict).items()}
    with pytest.raises(BundleError, match="must be stored as float32 .float16 underflows"):
        Bundle.create(state_dict, policy={"family": "g"}, importance=imp)


def test_pickles_are_never_loaded(tmp_path):
    (tmp_path / "pytorch_model.bin").write_bytes(b"\x80\x04not really")
    with pytest.raises(BundleError, match="pickle"):
        open_checkpoint(tmp_path)
    with pytest.raises(BundleError, match="pickle"):
        open_checkpoint(tmp_path / "pytorch_model.bin")
    with pytest.raises(BundleError, match="pickle"):
        Bundle.load(tmp_path / "pytorch_model.bin")


def test_verify_reports_every_problem(saved_bundle):
    (saved_bundle.path / "stray.txt").write_text("x")
    (saved_bundle.path / "evil.pt").write_bytes(b"x")
    data = json.loads(json.dumps(saved_bundle.manifest.data))
    data["policy"]["num_parameters"] += 1
    _write_manifest(saved_bundle.path, data)
    with pytest.raises(BundleError, match="evil.pt: pickle file"):
        Bundle.load(saved_bundle.path)  # load refuses the first contradiction it can see cheaply
    problems = Bundle.load(saved_bundle.path, check=False).verify()
    assert any("stray.txt: file is not listed" in p for p in problems)
    assert any("evil.pt: pickle file" in p for p in problems)
    assert any("num_parameters" in p for p in problems)
    assert any("content_id is" in p for p in problems)


def test_task_ledger_invariants(state_dict):
    t = task_entry("a", "do a", "pretrain")
    with pytest.raises(BundleError, match="task names repeat"):
        Bundle.create(state_dict, policy={"family": "g"}, tasks=[t, t])
    with pytest.raises(BundleError, match="task_count: pretrain is 0 but the ledger lists 1"):
        Bundle.create(state_dict, policy={"family": "g"}, tasks=[t], task_count=TaskCount(0, 0))


def test_weights_by_reference(tmp_path, state_dict):
    from sambar_artifacts.tensor_read import sha256_file

    src = tmp_path / "ckpt"
    src.mkdir()
    save_file(state_dict, src / "model.safetensors", metadata={"format": "pt"})
    ref = {"repo_id": "org/base", "revision": "abc123", "files": [{"path": "model.safetensors", "size": (src / "model.safetensors").stat().st_size, "sha256": sha256_file(src / "model.safetensors")}]}
    b = Bundle.create(open_checkpoint(src), policy={"family": "generic"}, importance=tiny_importance(state_dict), task_count=TaskCount(2, 0), weights_ref=ref)
    b.save(tmp_path / "imp-only")
    assert not (tmp_path / "imp-only" / "model.safetensors").exists()
    loaded = Bundle.load(tmp_path / "imp-only")
    assert loaded.verify() == []
    with pytest.raises(BundleError, match="pinned to org/base@abc123"):
        loaded.weights
    loaded.attach_weights(src)
    assert torch.equal(loaded.weights["net.0.weight"], state_dict["net.0.weight"])
    (src / "model.safetensors").write_bytes((src / "model.safetensors").read_bytes()[:-4] + b"xxxx")
    with pytest.raises(BundleError, match="sha256 differs from the pinned"):
        Bundle.load(tmp_path / "imp-only").attach_weights(src)


def test_bad_values_in_a_lazy_importance_abort_the_save(tmp_path, state_dict):
    bad = tiny_importance(state_dict)
    bad["net.2.bias"][1] = float("nan")
    save_file(bad, tmp_path / "imp.safetensors")
    b = Bundle.create(state_dict, policy={"family": "g"}, importance=LazyTensors([tmp_path / "imp.safetensors"]))
    with pytest.raises(BundleError, match="'net.2.bias' has NaN or Inf"):
        b.save(tmp_path / "out")
    assert not (tmp_path / "out").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["imp.safetensors"]


@pytest.mark.parametrize("dtype", ["float64", "float32", "float16", "bfloat16", "float8_e4m3fn", "float8_e5m2"])
def test_a_save_refuses_nan_or_inf_weights_of_every_float_dtype(tmp_path, dtype):
    """The save's one-reduction check (float8 by its bits) finds NaN and ±Inf in any float dtype
    and lets the dtype's finite extremes through."""
    dt = getattr(torch, dtype)
    big = float(torch.finfo(dt).max)
    ok = torch.tensor([big, -big, 0.5, -0.0] * 4, dtype=torch.float64).to(dt)
    Bundle.create({"w": ok}, policy={"family": "g"}).save(tmp_path / "ok")
    assert Bundle.load(tmp_path / "ok").verify() == []
    bads = [float("nan")] + ([float("inf"), float("-inf")] if dtype != "float8_e4m3fn" else [])  # e4m3fn has no Inf
    for i, bad in enumerate(bads):
        t = ok.clone()
        t[5] = bad
        with pytest.raises(BundleError, match="'w' has NaN or Inf values; refusing to write the bundle"):
            Bundle.create({"w": t}, policy={"family": "g"}).save(tmp_path / f"bad{i}")
        assert not (tmp_path / f"bad{i}").exists()
