"""Importance (Algorithm 1 IMPORTANCE, eq. 10) and the eq. (11) update, against hand computations."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from sambar_artifacts.errors import TrainingError
from sambar_artifacts.importance import accumulate_importance, estimate_importance


def _linear_problem(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    model = nn.Linear(3, 2)
    with torch.no_grad():
        model.weight.copy_(torch.randn(2, 3, generator=g))
        model.bias.copy_(torch.randn(2, generator=g))
    x = torch.randn(12, 3, generator=g)
    y = torch.randn(12, 2, generator=g)
    return model, x, y


def _mse(model, batch):
    x, y = batch
    return ((model(x) - y) ** 2).sum(1).mean()


def _manual_grads(model, x, y):
    """Closed-form gradient of mean_i ||W x_i + b - y_i||^2 over the given rows."""
    W, b = model.weight.detach(), model.bias.detach()
    r = x @ W.T + b - y  # (n, 2)
    n = x.shape[0]
    return {"weight": 2 * r.T @ x / n, "bias": 2 * r.sum(0) / n}


def test_batch_fisher_matches_manual_computation():
    model, x, y = _linear_problem()
    batches = [(x[i : i + 4], y[i : i + 4]) for i in range(0, 12, 4)]
    omega = estimate_importance(model, _mse, batches, granularity="batch")
    expected = {k: torch.zeros_like(v) for k, v in model.named_parameters()}
    for bx, by in batches:
        for k, g in _manual_grads(model, bx, by).items():
            expected[k] += g**2
    for k in expected:
        torch.testing.assert_close(omega[k], expected[k] / 3, rtol=1e-5, atol=1e-7)
        assert omega[k].dtype == torch.float32


def test_sample_fisher_matches_manual_computation():
    model, x, y = _linear_problem(1)
    batches = [(x[:5], y[:5]), (x[5:], y[5:])]
    omega = estimate_importance(model, _mse, batches, granularity="sample")
    expected = {k: torch.zeros_like(v) for k, v in model.named_parameters()}
    for i in range(12):
        for k, g in _manual_grads(model, x[i : i + 1], y[i : i + 1]).items():
            expected[k] += g**2
    for k in expected:
        torch.testing.assert_close(omega[k], expected[k] / 12, rtol=1e-5, atol=1e-7)


def test_sample_fisher_with_dict_batches_and_frozen_params():
    model, x, y = _linear_problem(2)
    model.bias.requires_grad_(False)

    def loss(m, batch):
        return ((m(batch["x"]) - batch["y"]) ** 2).sum(1).mean()

    omega = estimate_importance(model, loss, [{"x": x, "y": y}], granularity="sample")
    assert set(omega) == {"weight"}  # frozen parameters get no importance
    by_batch = estimate_importance(model, loss, [{"x": x[i : i + 1], "y": y[i : i + 1]} for i in range(12)])
    torch.testing.assert_close(omega["weight"], by_batch["weight"], rtol=1e-5, atol=1e-7)


def test_bf16_model_accumulates_in_fp32():
    model, x, y = _linear_problem(3)
    model = model.to(torch.bfloat16)
    omega = estimate_importance(model, lambda m, b: _mse(m, (b[0].bfloat16(), b[1].bfloat16())).float(), [(x, y)])
    assert all(v.dtype == torch.float32 for v in omega.values())


def test_bad_inputs():
    model, x, y = _linear_problem()
    with pytest.raises(ValueError, match="granularity"):
        estimate_importance(model, _mse, [(x, y)], granularity="token")
    with pytest.raises(ValueError, match="no batches"):
        estimate_importance(model, _mse, [])
    with pytest.raises(TrainingError, match="loss is nan"):
        estimate_importance(model, lambda m, b: _mse(m, b) * float("nan"), [(x, y)])


def test_accumulate_importance_is_eq_11():
    prior = {"a": torch.tensor([1.0, 4.0]), "b": torch.tensor([[2.0]])}
    new = {"a": torch.tensor([3.0, 0.0]), "b": torch.tensor([[8.0]])}
    # m + i - 1 = 3 tasks so far, one new task: (3 * prior + new) / 4
    out = accumulate_importance(prior, 3, new)
    torch.testing.assert_close(out["a"], torch.tensor([1.5, 3.0]))
    torch.testing.assert_close(out["b"], torch.tensor([[3.5]]))
    # several new tasks at once (multi-task pretraining): counts weight both sides
    torch.testing.assert_close(accumulate_importance(prior, 1, new, new_count=3)["a"], torch.tensor([2.5, 1.0]))
    assert torch.equal(accumulate_importance(None, 0, new)["a"], new["a"])
    with pytest.raises(ValueError, match="keys differ"):
        accumulate_importance(prior, 1, {"a": new["a"]})
