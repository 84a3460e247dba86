"""The built-in mlp-mse and mlp-flow families: losses, Fisher, SAMBAR, save/load, determinism, acting."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
import torch

from sambar_artifacts.bundle import Bundle
from sambar_artifacts.errors import SambarError, TrainingError
from sambar_artifacts.estimators import loss_for
from sambar_artifacts.finetune import TrainConfig, finetune, fisher, pretrain
from sambar_artifacts.policies import FeatureType, PolicyFeature, build_policy, get_family, load_policy
from sambar_artifacts.policies.heads import observation_noise

from .factories import synthetic_demos

STATE_ACTION = {"observation.state": PolicyFeature(FeatureType.STATE, (39,)), "action": PolicyFeature(FeatureType.ACTION, (4,))}
FAST = dict(fisher_batches=4, batch_size=32)
HEADS = ["mlp-mse", "mlp-flow"]


def _model(name: str, **overrides):
    fam = get_family(name)
    torch.manual_seed(0)
    return fam, build_policy(fam, fam.default_config(STATE_ACTION, hidden=[16], **overrides))


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(tensors):
        h.update(k.encode() + tensors[k].contiguous().numpy().tobytes())
    return h.hexdigest()


def test_mse_loss_is_half_squared_error_and_its_trunk_matches_the_gaussian_init():
    fam, model = _model("mlp-mse")
    gauss, gmodel = _model("mlp-gaussian")
    for k in ("trunk.0.weight", "trunk.0.bias", "mean.weight", "mean.bias"):
        assert torch.equal(model.state_dict()[k], gmodel.state_dict()[k]), k  # same trunk, same init under one seed
    demos = synthetic_demos({"a-v3": "do a"}, episodes=2, length=6)
    batch = fam.batches(model, demos)[torch.arange(5)]
    pred = model(batch["observation.state"], batch["text"])[:, 0]
    expected = 0.5 * (batch["action"] - pred).square().sum(-1)
    assert torch.allclose(fam.per_sample_loss(model, batch), expected)
    assert torch.allclose(fam.loss(model, batch), expected.mean())


def test_flow_loss_is_the_velocity_mse_on_the_linear_path():
    fam, model = _model("mlp-flow")
    demos = synthetic_demos({"a-v3": "do a"}, episodes=2, length=6)
    batch = fam.batches(model, demos)[torch.arange(4)]
    torch.manual_seed(3)
    got = fam.per_sample_loss(model, batch)
    torch.manual_seed(3)  # the same draws, by hand: ε then t from the global generator
    a = batch["action"][:, None, :]
    eps = torch.randn(a.shape)
    t = torch.rand(4)
    x_t = (1 - t)[:, None, None] * eps + t[:, None, None] * a
    v = model(model.features(batch["observation.state"], batch["text"]), x_t, t)
    assert torch.allclose(got, 0.5 * (v - (a - eps)).square().sum(-1).mean(-1))
    assert got.shape == (4,) and bool((got > 0).all())


def test_flow_sampling_integrates_the_velocity_and_is_deterministic_per_observation():
    fam, model = _model("mlp-flow", flow_steps=4)
    obs = torch.randn(3, 39)
    text = fam._text(model, ["do a"] * 3)
    noise = observation_noise(obs, ["do a"] * 3, (1, 4))
    # Euler by hand: x ← x + v(x, t)/steps from t = 0.
    h, x = model.features(obs, text), noise.clone()
    with torch.no_grad():
        for i in range(4):
            x = x + 0.25 * model(h, x, torch.full((3,), i / 4))
    assert torch.allclose(model.sample(obs, text, noise, 4), x)
    # The noise depends on the row alone: batching or order does not change an action.
    actor = fam.actor(model, num_envs=3)
    both = actor.select_action({"observation.state": obs.numpy()}, ["do a", "do b", "do a"])
    one = fam.actor(model, num_envs=1).select_action({"observation.state": obs[1:2].numpy()}, ["do b"])
    assert np.array_equal(both[1], one[0]) and both.shape == (3, 4) and np.abs(both).max() <= 1.0
    assert not np.array_equal(both[0], both[2]) or np.array_equal(obs[0].numpy(), obs[2].numpy())


def test_action_chunks_are_windows_with_pads_and_the_actor_plays_n_steps():
    fam, model = _model("mlp-mse", chunk=3, n_action_steps=2)
    assert fam.delta_indices(model.sambar_config) == {"action": [0, 1, 2]}
    demos = synthetic_demos({"a-v3": "do a"}, episodes=2, length=4)
    data = fam.batches(model, demos)
    last = data[torch.tensor([3])]  # the last frame of episode 0: two future steps are padded
    assert last["action"].shape == (1, 3, 4) and last["action_is_pad"].tolist() == [[False, True, True]]
    assert torch.equal(last["action"][0, 1], torch.tensor(demos.actions[3]))  # clamped to the episode's last frame
    # Padded steps carry no loss: changing their targets changes nothing.
    moved = {**last, "action": last["action"].clone()}
    moved["action"][0, 1:] += 5.0
    assert torch.equal(fam.per_sample_loss(model, last), fam.per_sample_loss(model, moved))
    calls = []
    actor = fam.actor(model, num_envs=1)
    orig = actor.predict_chunk
    actor.predict_chunk = lambda o, i: calls.append(1) or orig(o, i)
    for _ in range(4):
        actor.select_action({"observation.state": demos.observations[:1]}, ["do a"])
    assert len(calls) == 2  # a chunk of 3, two of its steps played each time
    with pytest.raises(SambarError, match="n_action_steps"):
        _model("mlp-mse", chunk=2, n_action_steps=3)


def test_expected_fisher_is_defined_for_mse_and_refused_for_flow():
    mse, _ = _model("mlp-mse")
    assert callable(loss_for(mse, "expected", seed=0))
    flow, _ = _model("mlp-flow")
    with pytest.raises(TrainingError, match="mlp-flow"):
        loss_for(flow, "expected", seed=0)


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    """A pretrained 2-task bundle per head family."""
    pre = synthetic_demos({"a-v3": "do task a", "b-v3": "do task b"}, episodes=3)
    out = {}
    for name in HEADS:
        root = tmp_path_factory.mktemp(name)
        pretrain(pre, out=root / "pre", family_name=name, config=TrainConfig(steps=120, lr=1e-3, **FAST), policy_config={"hidden": [32, 32]})
        out[name] = root
    return out


@pytest.mark.parametrize("name", HEADS)
def test_pretrain_records_the_family_loss_and_round_trips(worlds, name):
    b = Bundle.load(worlds[name] / "pre")
    assert b.verify() == [] and b.policy["family"] == name
    assert b.manifest.importance_provenance["loss"] == get_family(name).loss_name
    assert set(b.importance) == {k for k in b.weights if not k.startswith("obs_")}
    assert all(v.dtype == torch.float32 and bool((v >= 0).all()) for v in b.importance.values())
    fam, model = load_policy(b)
    assert type(fam).__name__ == type(get_family(name)).__name__
    assert _digest({k: v for k, v in model.state_dict().items()}) == _digest(dict(b.weights))
    # The loaded policy is the saved one: the same loss on the same batch (the same draws for flow).
    demos = synthetic_demos({"a-v3": "do task a"}, episodes=1)
    batch = fam.batches(model, demos)[torch.arange(8)]
    torch.manual_seed(1)
    l1 = fam.loss(model, batch)
    fam2, model2 = load_policy(Bundle.load(worlds[name] / "pre"))
    torch.manual_seed(1)
    assert torch.equal(l1, fam2.loss(model2, batch))


@pytest.mark.parametrize("name", HEADS)
def test_fisher_is_the_squared_gradient_of_the_family_loss(worlds, name):
    b = Bundle.load(worlds[name] / "pre")
    new = synthetic_demos({"c-v3": "do task c"}, episodes=2, seed=7)
    cfg = TrainConfig(fisher_batches=3, batch_size=16)
    omega, prov = fisher(b, new, config=cfg)
    assert prov["loss"] == get_family(name).loss_name and prov["task_count"] == 1
    again, _ = fisher(b, new, config=cfg)
    assert _digest(omega) == _digest(again)  # seeded: the same Ω twice
    assert sum(float(v.sum()) for v in omega.values()) > 0 and all(math.isfinite(float(v.sum())) for v in omega.values())


@pytest.mark.parametrize("name", HEADS)
def test_sambar_finetune_is_deterministic_and_updates_importance_with_eq_11(worlds, name, tmp_path):
    new = synthetic_demos({"c-v3": "do task c"}, episodes=3, seed=7)
    cfg = TrainConfig(steps=40, lr=1e-3, **FAST)
    outs = []
    for i in range(2):
        finetune(worlds[name] / "pre", new, task="c-v3", method="sambar", method_params={"rho": 0.5}, config=cfg, out=tmp_path / f"s{i}")
        outs.append(Bundle.load(tmp_path / f"s{i}"))
    a, b = outs
    assert a.verify() == [] and a.task_count.total == 3 and a.tasks[-1]["name"] == "c-v3"
    assert _digest(dict(a.weights)) == _digest(dict(b.weights)) and _digest(a.importance) == _digest(b.importance)
    parent = Bundle.load(worlds[name] / "pre")
    assert _digest(dict(a.weights)) != _digest(dict(parent.weights))
    # eq. (11): Ω̄₁ = (2·Ω̄₀ + Ω₁)/3, with Ω₁ the Fisher of the new demos at the parent's weights.
    omega, _ = fisher(parent, new, config=cfg)
    k = next(iter(omega))
    assert torch.allclose(a.importance[k], (2 * parent.importance[k] + omega[k]) / 3, rtol=1e-5, atol=1e-12)
    # The constraint acts: SAMBAR at a large ρ stays nearer the parent than SFT does.
    finetune(worlds[name] / "pre", new, task="c-v3", method="sft", config=cfg, out=tmp_path / "sft")
    finetune(worlds[name] / "pre", new, task="c-v3", method="sambar", method_params={"rho": 50.0}, config=cfg, out=tmp_path / "tight")
    sft, tight = Bundle.load(tmp_path / "sft"), Bundle.load(tmp_path / "tight")

    def drift(x):
        return sum(float((x.weights[k] - parent.weights[k]).square().sum()) for k in parent.importance)

    assert drift(tight) < drift(sft)
