"""Finetuning methods on a tiny real model: declared parameters, hooks, statistics rule, registry."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from sambar_artifacts.errors import ParameterError, RegistryError
from sambar_artifacts.importance import accumulate_importance
from sambar_artifacts.methods import COUNT_WEIGHTED_MEAN, METHODS, Method, get_method, get_method_class


def _tiny():
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(5, 7), nn.Tanh(), nn.Linear(7, 3))


def _loss(model, batch):
    return (model(batch["x"]) - batch["y"]).square().mean()


def _batch(seed=1):
    g = torch.Generator().manual_seed(seed)
    return {"x": torch.randn(16, 5, generator=g), "y": torch.randn(16, 3, generator=g)}


def _importance(model, scale=1.0, seed=2):
    g = torch.Generator().manual_seed(seed)
    return {k: torch.rand(p.shape, generator=g) * scale for k, p in model.named_parameters()}


def _train(method: Method, model, steps=5, prior=None, task=None):
    anchor = {k: p.detach().clone() for k, p in model.named_parameters()}
    method.start(model, anchor, prior, task)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    for i in range(steps):
        opt.zero_grad()
        _loss(model, _batch(i)).backward()
        method.augment_gradients()
        opt.step()
        method.after_step()
    method.finish(model)
    return anchor


def test_every_builtin_is_registered_in_order_with_declared_params():
    assert METHODS.names()[:7] == ["sft", "l2", "ewc", "sambar-uniform", "sambar", "sambar-norm", "sambar-post"]
    assert set(get_method_class("sambar").params()) == {"rho", "eps", "state_dtype"}
    assert set(get_method_class("lora").params()) == {"rank", "lora_alpha"}
    assert get_method_class("sft").params() == {}
    assert get_method("sambar").rho == get_method_class("sambar").params()["rho"].default == 0.02


def test_unknown_method_and_unknown_or_bad_parameter_are_errors():
    with pytest.raises(RegistryError, match="did you mean 'sambar-norm'"):
        get_method("sambar-nrom")
    with pytest.raises(ParameterError, match="sft: unknown parameter 'rho'"):
        get_method("sft", rho=0.1)
    with pytest.raises(ParameterError, match="sambar: rho must be > 0, got -1"):
        get_method("sambar", rho=-1)
    with pytest.raises(ParameterError, match="retain: alpha must be in \\[0, 1\\]"):
        get_method("retain", alpha=2)
    assert get_method("sambar", rho=None).rho == 0.02  # None = "not given"


def test_l2_pulls_toward_the_anchor_more_than_sft():
    drift = {}
    for name in ("sft", "l2"):
        model = _tiny()
        anchor = _train(get_method(name, **({"lam": 5.0} if name == "l2" else {})), model, steps=20)
        drift[name] = sum(float((p.detach() - anchor[k]).square().sum()) for k, p in model.named_parameters())
    assert 0 < drift["l2"] < drift["sft"]


def test_ewc_uses_the_prior_and_needs_one():
    model = _tiny()
    with pytest.raises(Exception, match="ewc needs importance"):
        _train(get_method("ewc"), model, prior=None)
    # F = 0 everywhere: EWC is plain SFT, step for step.
    a, b = _tiny(), _tiny()
    _train(get_method("ewc", lam=10.0), a, prior={k: torch.zeros_like(p) for k, p in a.named_parameters()})
    _train(get_method("sft"), b)
    assert all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters()))


def test_retain_interpolates_between_start_and_finetuned():
    a, b = _tiny(), _tiny()
    start = _train(get_method("sft"), a, steps=3)
    _train(get_method("retain", alpha=0.25), b, steps=3)
    for (k, pa), pb in zip(a.named_parameters(), b.parameters()):
        assert torch.allclose(pb, 0.75 * start[k] + 0.25 * pa, atol=1e-6)


def test_sambar_dual_grows_while_the_constraint_is_violated():
    model = _tiny()
    m = get_method("sambar", rho=0.5)
    _train(m, model, steps=10, prior=_importance(model, 10.0), task=_importance(model, 0.1, seed=3))
    metrics = m.metrics()
    assert metrics and all(v == v for v in metrics.values())  # finite metrics are reported
    assert any(float(u.abs().sum()) > 0 for u in m._sambar.u.values())


def test_sambar_norm_rescales_to_unit_mean():
    model = _tiny()
    m = get_method("sambar-norm")
    prior, task = _importance(model, 1e-6), _importance(model, 1e3, seed=4)
    _train(m, model, steps=1, prior=prior, task=task)
    # the anchor's weights w = Ω̄/(Ω̄ + Ω + ε) are not ≈ 0 once both are rescaled
    w = m._sambar.w
    assert w is not None and 0.2 < float(torch.cat([v.reshape(-1) for v in w.values()]).mean()) < 0.8


def test_update_statistics_eq11_by_default_and_refit_for_post():
    model = _tiny()
    prior, start, end = _importance(model), _importance(model, seed=5), _importance(model, seed=6)
    calls = []

    def refit():
        calls.append(1)
        return end

    got = get_method("sambar").update_statistics(prior, 3, start, refit)
    want = accumulate_importance(prior, 3, start)
    assert not calls and all(torch.equal(got[k], want[k]) for k in want)
    got = get_method("sambar-post").update_statistics(prior, 3, start, refit)
    want = accumulate_importance(prior, 3, end)
    assert calls == [1] and all(torch.equal(got[k], want[k]) for k in want)
    assert all(METHODS.get(n).statistics_rule == COUNT_WEIGHTED_MEAN for n in METHODS.names())


def test_lora_trains_adapters_only_and_merges_back_to_the_same_names():
    pytest.importorskip("peft")
    model = _tiny()
    names = list(model.state_dict())
    m = get_method("lora", rank=2, lora_alpha=4.0)
    tm = m.prepare(model)
    assert all("lora_" in k for k, p in tm.named_parameters() if p.requires_grad)
    opt = torch.optim.AdamW([p for p in tm.parameters() if p.requires_grad], lr=1e-2)
    for i in range(3):
        opt.zero_grad()
        _loss(tm, _batch(i)).backward()
        opt.step()
    with torch.no_grad():
        adapted = _loss(tm, _batch(9)).item()
    merged = m.finish(tm)
    assert list(merged.state_dict()) == names
    with torch.no_grad():
        assert _loss(merged, _batch(9)).item() == pytest.approx(adapted, rel=1e-5)


def test_method_state_round_trips_for_resume():
    model = _tiny()
    m = get_method("sambar")
    _train(m, model, steps=3, prior=_importance(model), task=_importance(model, seed=3))
    tensors, scalars = m.state_tensors(), m.state_scalars()
    m2 = get_method("sambar")
    m2.start(model, {k: p.detach().clone() for k, p in model.named_parameters()}, _importance(model), _importance(model, seed=3))
    m2.load_state(tensors, scalars)
    assert all(torch.equal(m2.state_tensors()[k], v) for k, v in tensors.items())


def test_docs_methods_table_is_the_generated_one():
    import re
    from pathlib import Path

    from sambar_artifacts.methods import methods_markdown

    text = (Path(__file__).resolve().parents[1] / "docs" / "methods.md").read_text()
    region = re.search(r"<!-- methods-table:[^>]*-->\n(.*?)\n<!-- /methods-table -->", text, re.S)
    assert region and region.group(1) == methods_markdown(), "regenerate with `sambar methods --markdown`"


def test_docs_training_table_is_the_generated_one():
    import re
    from pathlib import Path

    from sambar_artifacts.methods import training_markdown

    text = (Path(__file__).resolve().parents[1] / "docs" / "methods.md").read_text()
    region = re.search(r"<!-- training-table:[^>]*-->\n(.*?)\n<!-- /training-table -->", text, re.S)
    assert region and region.group(1) == training_markdown(), "regenerate with `sambar methods --markdown`"


def test_every_flag_sambar_methods_prints_is_a_finetune_flag():
    """`sambar methods` once told users `--fisher` for EWC; the flag is `--ewc-fisher`."""
    import json
    import re

    import typer.main
    from typer.testing import CliRunner

    from sambar_cli.main import app

    runner = CliRunner()
    text = runner.invoke(app, ["methods"], terminal_width=200).output
    printed = set(re.findall(r"^\s+(--[a-z0-9-]+) ", text, re.M))
    rows = json.loads(runner.invoke(app, ["methods", "--json"]).output)
    in_json = {p["flag"] for r in rows for p in r["params"]}
    cmd = typer.main.get_group(app).get_command(None, "finetune")
    real = {o for p in cmd.params for o in p.opts}
    assert "--ewc-fisher" in printed and "--fisher" not in printed
    assert printed == in_json and len(printed) >= 7
    assert printed <= real, printed - real
    # and every training flag is there, generated from TrainConfig's declarations
    from sambar_artifacts.params import declared
    from sambar_artifacts.training.config import TrainConfig

    assert {p.flag_for(n) for n, p in declared(TrainConfig).items()} <= real


def test_a_method_parameter_taking_a_training_flag_is_refused_at_registration():
    from dataclasses import dataclass
    from typing import ClassVar

    import typer.main

    from sambar_artifacts.constants import METHOD_ENTRY_POINT_GROUP
    from sambar_artifacts.errors import RegistryError
    from sambar_artifacts.methods import METHODS, Method, check_method_params, reserved_flags
    from sambar_artifacts.params import param
    from sambar_artifacts.registry import Registry
    from sambar_cli.main import app

    @dataclass
    class Seeded(Method):
        name: ClassVar[str] = "seeded"
        seed: int = param(0, "the method's own seed")

    @dataclass
    class Renamed(Method):
        name: ClassVar[str] = "renamed"
        seed: int = param(0, "the method's own seed", flag="renamed-seed")

    reg = Registry("method", METHOD_ENTRY_POINT_GROUP, validate=check_method_params)
    with pytest.raises(RegistryError, match=r"method 'seeded': parameter 'seed' would take the flag --seed of TrainConfig.seed"):
        reg.register()(Seeded)
    assert "seeded" not in reg
    reg.register()(Renamed)  # its own flag: accepted
    assert METHODS.validate is check_method_params
    # the reserved set is every non-method flag `sambar finetune` has, so it cannot drift
    cmd = typer.main.get_group(app).get_command(None, "finetune")
    method_flags = {p.flag_for(n) for name in METHODS.names() for n, p in METHODS.get(name).params().items()}
    stage_flags = {o for p in cmd.params for o in p.opts if o.startswith("--")} - method_flags
    assert stage_flags <= set(reserved_flags()), stage_flags - set(reserved_flags())


def _ramp_run(method: Method, steps: int, split: int | None = None) -> tuple[list[float], dict[str, torch.Tensor]]:
    """Train the tiny model ``steps`` steps under ``method`` (configured for a stage of ``steps``); ρ after
    every step. With ``split``, the method is rebuilt from its saved state after ``split`` steps (a resume)."""
    from sambar_artifacts.finetune import TrainConfig

    model = _tiny()
    prior, task = _importance(model, 10.0), _importance(model, 0.1, seed=3)
    anchor = {k: p.detach().clone() for k, p in model.named_parameters()}
    method.configure(TrainConfig(steps=steps))
    method.start(model, anchor, prior, task)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    rhos = []
    for i in range(steps):
        if split is not None and i == split:
            tensors, scalars = method.state_tensors(), method.state_scalars()
            fresh = type(method)(**method.hyperparameters())
            fresh.configure(TrainConfig(steps=steps))
            fresh.start(model, anchor, prior, task)
            fresh.load_state(tensors, scalars)
            method = fresh
        opt.zero_grad()
        _loss(model, _batch(i)).backward()
        method.augment_gradients()
        opt.step()
        method.after_step()
        rhos.append(method.metrics().get("rho", method.rho))
    return rhos, {k: p.detach().clone() for k, p in model.named_parameters()}


def test_sambar_ramp_raises_rho_at_checks_while_the_violation_does_not_fall_and_caps_it():
    rhos, _ = _ramp_run(get_method("sambar-ramp", rho=0.02, rho_max=0.1), steps=40)
    # ρ changes only at the checks (every 4th step of 40) and only upward, by 1.5, up to ρ_max
    changes = [i + 1 for i in range(1, 40) if rhos[i] != rhos[i - 1]]
    assert changes and all(step % 4 == 0 for step in changes)
    assert all(b in (min(0.1, 1.5 * a), a) for a, b in zip(rhos, rhos[1:]))
    assert rhos[-1] == pytest.approx(0.1) and rhos[0] == 0.02
    with pytest.raises(ParameterError, match=r"sambar-ramp: rho_max \(0.01\) must be >= rho \(0.02\)"):
        get_method("sambar-ramp", rho_max=0.01)


def test_sambar_ramp_capped_at_rho_is_algorithm_1_bit_for_bit_and_resumes_bit_identically():
    _, capped = _ramp_run(get_method("sambar-ramp", rho=0.05, rho_max=0.05), steps=30)
    _, plain = _ramp_run(get_method("sambar", rho=0.05), steps=30)
    assert all(torch.equal(capped[k], plain[k]) for k in plain)
    rhos, whole = _ramp_run(get_method("sambar-ramp", rho_max=5.0), steps=30)
    rhos_split, resumed = _ramp_run(get_method("sambar-ramp", rho_max=5.0), steps=30, split=17)
    assert rhos_split == rhos and rhos[-1] > rhos[0]
    assert all(torch.equal(whole[k], resumed[k]) for k in whole)
