"""The policy-family contract: registry and trust, the built-in family, action queues, fit checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sambar_artifacts.errors import DemoError, RegistryError
from sambar_artifacts.policies import (
    ActionQueue,
    ChunkingActor,
    FeatureType,
    PolicyFamily,
    PolicyFeature,
    build_policy,
    check_demos_fit,
    check_suite_fit,
    get_family,
    list_families,
)
from sambar_artifacts.policies.builtin import MLPGaussianFamily

from .factories import synthetic_demos

STATE_ACTION = {"observation.state": PolicyFeature(FeatureType.STATE, (39,)), "action": PolicyFeature(FeatureType.ACTION, (4,))}


class EchoFamily(MLPGaussianFamily):
    """A plug-in family importable only as 'tests.test_policies:EchoFamily'."""

    name = "echo"


def not_a_family() -> int:
    return 3


def test_untrusted_module_string_is_refused_and_trusted_one_loads():
    with pytest.raises(RegistryError, match=r"policy family 'tests.test_policies:EchoFamily' is not a built-in or installed plug-in.*trust_remote_code=True"):
        get_family("tests.test_policies:EchoFamily")
    with pytest.raises(RegistryError, match="policy family 'os:abort' is not a built-in"):
        get_family("os:abort")
    fam = get_family("tests.test_policies:EchoFamily", trust_remote_code=True)
    assert isinstance(fam, EchoFamily) and fam.name == "echo"
    with pytest.raises(RegistryError, match="factory returned int, not a PolicyFamily"):
        get_family("tests.test_policies:not_a_family", trust_remote_code=True)


def test_unknown_names_get_suggestions():
    assert "mlp-gaussian" in list_families()
    with pytest.raises(RegistryError, match="unknown policy family 'mlp-gausian'; did you mean 'mlp-gaussian'"):
        get_family("mlp-gausian")
    with pytest.raises(RegistryError, match="unknown policy family 'generic'.*re-create the bundle with --family"):
        get_family("generic")


def test_builtin_declares_typed_features_and_reads_legacy_configs():
    fam = get_family("mlp-gaussian")
    cfg = fam.default_config(STATE_ACTION, hidden=[8])
    assert cfg["input_features"] == {"observation.state": {"type": "STATE", "shape": [39]}}
    assert fam.input_features(cfg) == {"observation.state": STATE_ACTION["observation.state"]}
    assert fam.output_features(cfg) == {"action": STATE_ACTION["action"]}
    assert fam.delta_indices(cfg) == {} and fam.per_sample_loss is not PolicyFamily.per_sample_loss
    legacy = {"obs_dim": 39, "act_dim": 4, "text_dim": 64, "text_scale": 4.0, "hidden": [8]}
    torch.manual_seed(0)
    a = build_policy(fam, cfg).state_dict()
    torch.manual_seed(0)
    b = build_policy(fam, legacy).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert fam.input_features(legacy) == fam.input_features(cfg)


def test_builtin_batches_losses_and_actor():
    fam = get_family("mlp-gaussian")
    demos = synthetic_demos({"a-v3": "do a", "b-v3": "do b"}, episodes=2, length=5)
    model = build_policy(fam, fam.default_config(STATE_ACTION, hidden=[8]))
    data = fam.batches(model, demos)
    assert len(data) == demos.num_frames
    batch = data[torch.tensor([0, 11, 19])]
    assert set(batch) == {"observation.state", "text", "action"} and batch["text"].shape == (3, 64)
    per = fam.per_sample_loss(model, batch)
    assert per.shape == (3,) and torch.allclose(per.mean(), fam.loss(model, batch))
    assert set(fam.trainable(model)) == {k for k, _ in model.named_parameters()}
    actor = fam.actor(model, num_envs=3)
    act = actor.select_action({"observation.state": demos.observations[:2]}, ["do a", "do b"], env_indices=[2, 0])
    assert act.shape == (2, 4) and np.abs(act).max() <= 1.0
    actor.reset(1)  # stateless: a no-op that must not fail


def test_action_queue_plays_n_steps_per_chunk_per_slot():
    class Counter(ChunkingActor):
        calls = 0

        def predict_chunk(self, observation, instructions):
            Counter.calls += 1
            base = observation["observation.state"][:, :1]
            return np.stack([base + k for k in range(5)], axis=1)  # (M, 5, 1), only 3 are played

    actor = Counter(num_envs=2, n_action_steps=3)
    obs = {"observation.state": np.array([[10.0], [20.0]])}
    seq = [actor.select_action(obs, ["x", "x"])[:, 0].tolist() for _ in range(4)]
    assert seq == [[10, 20], [11, 21], [12, 22], [10, 20]] and Counter.calls == 2
    actor.select_action({"observation.state": np.array([[30.0]])}, ["x"], env_indices=[1])  # slot 1 only
    actor.reset(0)
    assert actor.queue.size(0) == 0 and actor.queue.size(1) == 1
    q = ActionQueue(1, 2)
    with pytest.raises(Exception, match="action chunk must be"):
        q.push(0, np.zeros(3))


def test_fit_checks_name_the_feature():
    fam = get_family("mlp-gaussian")
    cfg = fam.default_config(STATE_ACTION)
    with pytest.raises(DemoError, match="observation size 12 does not match the policy's 39"):
        check_demos_fit(fam, cfg, synthetic_demos({"a": "do a"}, obs_dim=12))
    check_demos_fit(fam, cfg, synthetic_demos({"a": "do a"}))
    assert check_suite_fit(fam, cfg, STATE_ACTION) is None
    wrong = {**STATE_ACTION, "action": PolicyFeature(FeatureType.ACTION, (7,))}
    assert check_suite_fit(fam, cfg, wrong) == "action dim 4 != 7"
    assert "no 'observation.state'" in check_suite_fit(fam, cfg, {"action": STATE_ACTION["action"]})
