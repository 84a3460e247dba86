"""The written spec's artifacts: schema, example manifests, versioning rules."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

from sambar_artifacts.constants import SPEC_VERSION
from sambar_artifacts.errors import BundleError, SpecVersionError
from sambar_artifacts.spec import compute_content_id, parse_manifest, schema, schema_errors, upgrade_manifest

SPEC = Path(__file__).resolve().parent.parent / "spec"
EXAMPLES = sorted((SPEC / "examples").glob("*.json"))


def test_examples_exist_and_cover_the_main_shapes():
    names = {p.stem for p in EXAMPLES}
    assert {"pretrained", "finetuned", "importance-only"} <= names


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_example_manifests_validate(path):
    data = json.loads(path.read_text())
    assert schema_errors(data) == []
    m = parse_manifest(data, where=path.name)
    assert m.spec_version == SPEC_VERSION
    assert compute_content_id(data) == data["content_id"]


def test_shipped_schema_is_the_spec_folder_schema():
    assert schema() == json.loads((SPEC / "manifest.schema.json").read_text())


def test_schema_rejects_bad_manifests():
    data = json.loads((SPEC / "examples" / "finetuned.json").read_text())
    for mutate, where in [
        (lambda d: d["tasks"][0].update(role="mystery"), "tasks/0/role"),
        (lambda d: d["files"].append({"path": "../escape", "size": 1, "sha256": "0" * 64}), "files/"),
        (lambda d: d["importance"]["provenance"].update(dtype="float16"), "importance"),
        (lambda d: d.pop("task_count"), "(top level)"),
        (lambda d: d["lineage"]["operation"].update(kind="teleport"), "lineage/operation/kind"),
    ]:
        d = copy.deepcopy(data)
        mutate(d)
        errors = schema_errors(d)
        assert errors and any(where in e for e in errors), errors
        with pytest.raises(BundleError, match="fails the schema"):
            parse_manifest(d)


def test_versions():
    data = json.loads((SPEC / "examples" / "pretrained.json").read_text())
    with pytest.raises(SpecVersionError, match="3.1 is newer"):
        parse_manifest({**data, "spec_version": "3.1"})
    with pytest.raises(BundleError, match="not MAJOR.MINOR"):
        parse_manifest({**data, "spec_version": "one"})
    with pytest.raises(BundleError, match="not a SAMBAR bundle manifest"):
        parse_manifest({**data, "format": "other"})
    with pytest.warns(UserWarning, match="unknown manifest keys"):
        m = parse_manifest({**data, "spec_version": "1.3", "x_new": 1})
    assert m.data["x_new"] == 1


def test_content_id_ignores_evaluations_but_not_the_ledger():
    data = json.loads((SPEC / "examples" / "finetuned.json").read_text())
    d = copy.deepcopy(data)
    d["evaluations"] = []
    assert compute_content_id(d) == data["content_id"]
    d["tasks"][0]["instruction"] = "something else"
    assert compute_content_id(d) != data["content_id"]


def test_versions_older_than_the_first_release_are_refused():
    data = json.loads((SPEC / "examples" / "pretrained.json").read_text())
    for old in ("0.9", "0.0"):
        with pytest.raises(BundleError, match="older than any released format"):
            parse_manifest({**data, "spec_version": old})


def test_content_id_leaves_out_circumstances_from_1_1_on():
    data = json.loads((SPEC / "examples" / "finetuned.json").read_text())
    d = copy.deepcopy(data)
    d["tasks"][-1]["added_at"] = "2031-01-01T00:00:00Z"
    d["tasks"][-1]["demos"]["ref"] = "/somewhere/else/demos"
    d["tasks"][-1]["hyperparameters"]["seconds"] = 999.0
    d["lineage"]["operation"]["params"]["seconds"] = 999.0
    for p in d["lineage"]["parents"]:
        p["source"] = {"repo_id": "org/x", "revision": "main", "commit": "0" * 40}
    assert compute_content_id(d) == data["content_id"]
    d["tasks"][-1]["demos"]["sha256"] = "ef" * 32  # other frames: other content
    assert compute_content_id(d) != data["content_id"]


def test_1_0_manifests_keep_the_1_0_rule_and_are_upgraded_when_written():
    old = json.loads((SPEC / "examples" / "1.0" / "finetuned.json").read_text())
    assert parse_manifest(old).spec_version == "1.0"
    assert compute_content_id(old) == old["content_id"]  # still verifies
    changed = copy.deepcopy(old)
    changed["tasks"][-1]["added_at"] = "2031-01-01T00:00:00Z"
    assert compute_content_id(changed) != old["content_id"]  # 1.0 hashed the circumstances
    nested = copy.deepcopy(old)
    nested["tasks"][0]["demos"]["sources"] = [{"ref": "/x/joint", "sha256": "ef" * 32, "episodes": 9, "subset": ["reach-v3"],
                                                "sources": [{"ref": f"/x/t{i}", "sha256": str(i) * 64} for i in range(10)]}]
    up = upgrade_manifest(nested)
    assert up["spec_version"] == SPEC_VERSION
    assert up["tasks"][0]["demos"]["sources"] == [{"sha256": "ef" * 32, "subset": ["reach-v3"]}]
    assert schema_errors(up) == []


def _mutations(data, rng, n):
    """``n`` manifests, each ``data`` with one to three random edits anywhere in it."""
    import random  # noqa: F401  (rng is a random.Random)

    pool = [None, True, False, 0, -1, 1, 2.0, 1.5, float("nan"), "", "x", "sha256:" + "0" * 64, "0" * 64, "../a", "a/../b", "/abs",
            "a\\b", "1.1", "batch", "sample", "float32", "init", "finetune", "2026-01-01T00:00:00Z", [], {}, [1], ["a"], {"a": 1}]

    def paths(node, prefix=()):
        yield prefix
        if isinstance(node, dict):
            for k, v in node.items():
                yield from paths(v, (*prefix, k))
        elif isinstance(node, list):
            for i, v in enumerate(node):
                yield from paths(v, (*prefix, i))

    for _ in range(n):
        d = copy.deepcopy(data)
        for _ in range(rng.randint(1, 3)):
            where = rng.choice(list(paths(d))[1:])
            parent = d
            for k in where[:-1]:
                parent = parent[k]
            op = rng.random()
            if op < 0.15 and isinstance(parent, dict):
                del parent[where[-1]]
            elif op < 0.25 and isinstance(parent[where[-1]], dict):
                parent[where[-1]]["unknown_key"] = rng.choice(pool)
            elif op < 0.35 and isinstance(parent[where[-1]], list):
                parent[where[-1]].append(copy.deepcopy(rng.choice(pool)))
            else:
                parent[where[-1]] = copy.deepcopy(rng.choice(pool))
        yield d


def test_the_fast_schema_check_gives_jsonschemas_answer():
    """spec.schema_errors answers "valid" without jsonschema (sambar_artifacts/_fastschema.py); it must
    never call valid what jsonschema rejects, and should call valid what it accepts."""
    import random

    import jsonschema.validators

    from sambar_artifacts._fastschema import Checker

    cls = jsonschema.validators.validator_for(schema())
    full = cls(schema(), format_checker=cls.FORMAT_CHECKER)
    fast = Checker(schema())
    rng = random.Random(0)
    counts = {True: 0, False: 0}
    for path in EXAMPLES:
        data = json.loads(path.read_text())
        assert fast.is_valid(data)
        for d in _mutations(data, rng, 400):
            want = not list(full.iter_errors(d))
            assert fast.is_valid(d) == want, (want, json.dumps(d)[:2000])
            counts[want] += 1
    assert min(counts.values()) > 100, counts  # both answers were exercised, not only one


def test_the_fast_schema_check_refuses_what_it_does_not_implement():
    from sambar_artifacts._fastschema import Checker, Unsupported

    for sch, value in [({"maxLength": 2}, "abc"), ({"type": "string", "format": "uri"}, "x"), ({"$ref": "other.json#/a"}, 1),
                       ({"items": [{"type": "string"}]}, ["a"]), ({"enum": [[1]]}, [1])]:
        with pytest.raises(Unsupported):
            Checker(sch).is_valid(value)
    assert schema_errors({"format": "sambar-bundle"})  # an invalid manifest still gets jsonschema's messages
