"""Evaluation math against hand computations; the gate; records; the chart."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from sambar_artifacts.errors import SambarError
from sambar_artifacts.evaluate import (
    betainc,
    mean_ci,
    per_seed_rates,
    plot_task_success,
    result_record,
    retention_gate,
    suite_metrics,
    t_cdf,
    t_quantile,
    task_drops,
    task_rates,
    task_summary,
)


@pytest.mark.parametrize(
    "p, df, expected",
    [
        (0.975, 1, 12.7062),
        (0.975, 2, 4.3027),
        (0.975, 4, 2.7764),
        (0.975, 9, 2.2622),
        (0.975, 29, 2.0452),
        (0.95, 5, 2.0150),
        (0.995, 3, 5.8409),
        (0.975, 1000, 1.9623),
    ],
)
def test_t_quantile_known_values(p, df, expected):
    assert t_quantile(p, df) == pytest.approx(expected, abs=1e-4)


def test_t_distribution_identities():
    assert t_quantile(0.5, 3) == 0.0
    assert t_quantile(0.025, 4) == pytest.approx(-2.7764, abs=1e-4)
    # df = 1 is Cauchy: F(t) = 1/2 + atan(t)/pi
    for t in (-3.0, -0.5, 0.0, 0.7, 10.0):
        assert t_cdf(t, 1) == pytest.approx(0.5 + math.atan(t) / math.pi, abs=1e-12)
    # df = 2: F(t) = 1/2 + t / (2 sqrt(2 + t^2))
    for t in (-1.0, 0.3, 4.0):
        assert t_cdf(t, 2) == pytest.approx(0.5 + t / (2 * math.sqrt(2 + t * t)), abs=1e-12)
    assert betainc(2, 3, 0.4) == pytest.approx(0.5248, abs=1e-12)  # sum_{j=2..4} C(4,j) x^j (1-x)^(4-j)
    with pytest.raises(ValueError):
        t_quantile(1.0, 3)


def test_mean_ci_hand_computed():
    # values 0.6 0.7 0.8 0.9 1.0: mean 0.8, s = sqrt(0.025) = 0.158114, t_{.975,4} = 2.776445
    m = mean_ci([0.8, 0.9, 1.0, 0.7, 0.6])
    assert m.mean == pytest.approx(0.8)
    assert m.std == pytest.approx(math.sqrt(0.025))
    assert m.ci == pytest.approx(2.776445 * math.sqrt(0.025) / math.sqrt(5), rel=1e-5)
    assert m.ci == pytest.approx(0.196324, abs=1e-6)
    assert m.n == 5 and str(m) == "80.0 ± 19.6 %"
    one = mean_ci([0.5])
    assert one.ci is None and one.std is None and one.mean == 0.5
    assert mean_ci([0.3, 0.3, 0.3]).ci == 0.0
    # two seeds: t_{.975,1} = 12.7062, s = |a-b|/sqrt2, hw = t * s / sqrt2 = 12.7062 * |a-b| / 2
    assert mean_ci([0.4, 0.6]).ci == pytest.approx(12.7062 * 0.2 / 2, rel=1e-5)
    with pytest.raises(SambarError):
        mean_ci([])


RESULTS = {
    # task: seed -> outcomes (4 episodes)
    "reach-v3": {0: [True, True, True, True], 1: [True, True, True, False], 2: [True, True, False, False]},
    "push-v3": {0: [True, False, False, False], 1: [True, True, False, False], 2: [False, False, False, False]},
    "hammer-v3": {0: [True, True, True, False], 1: [True, True, False, False], 2: [True, True, True, True]},
}


def test_per_task_rates_and_summary():
    rates = per_seed_rates(RESULTS)
    assert rates["reach-v3"] == {0: 1.0, 1: 0.75, 2: 0.5}
    s = task_summary(RESULTS)["reach-v3"]
    assert s.mean == pytest.approx(0.75)
    assert s.ci == pytest.approx(4.302653 * 0.25 / math.sqrt(3), rel=1e-5)  # s = 0.25
    # JSON round trip turns seeds into strings; still the same seeds
    assert per_seed_rates(json.loads(json.dumps(RESULTS)))["reach-v3"] == rates["reach-v3"]


def test_suite_metrics_per_seed_then_ci():
    m = suite_metrics(RESULTS, pretrain_tasks=["reach-v3", "push-v3"], finetune_tasks=["hammer-v3"])
    # per seed: pre = mean(reach, push) = (1+.25)/2, (.75+.5)/2, (.5+0)/2 = .625 .625 .25
    pre = [0.625, 0.625, 0.25]
    ft = [0.75, 0.5, 1.0]
    wa = [(2 * p + 1 * f) / 3 for p, f in zip(pre, ft)]
    for key, vals in (("pretrain_sr", pre), ("finetune_sr", ft), ("weighted_avg_sr", wa)):
        mean = sum(vals) / 3
        s = math.sqrt(sum((v - mean) ** 2 for v in vals) / 2)
        assert m[key].mean == pytest.approx(mean), key
        assert m[key].ci == pytest.approx(4.302653 * s / math.sqrt(3), rel=1e-5), key
    only_pre = suite_metrics(RESULTS, ["reach-v3"])
    assert only_pre["finetune_sr"] is None
    assert only_pre["weighted_avg_sr"].mean == pytest.approx(only_pre["pretrain_sr"].mean)


def test_suite_metrics_errors():
    with pytest.raises(SambarError, match="both pretraining and finetuning"):
        suite_metrics(RESULTS, ["reach-v3"], ["reach-v3"])
    with pytest.raises(SambarError, match="no evaluation results for task"):
        suite_metrics(RESULTS, ["door-open-v3"])
    uneven = {**RESULTS, "push-v3": {0: [True], 1: [False]}}
    with pytest.raises(SambarError, match="same seeds"):
        suite_metrics(uneven, ["reach-v3", "push-v3"])


def test_retention_gate_violations():
    parent = {"reach-v3": 0.9, "push-v3": 0.8, "door-open-v3": 0.7}
    new = {"reach-v3": 0.85, "push-v3": 0.5, "hammer-v3": 0.6}
    assert task_drops(new, parent) == pytest.approx({"reach-v3": 5.0, "push-v3": 30.0})
    v = retention_gate(new, parent, max_drop=10, min_pretrain_sr=0.8, min_finetune_sr=0.7)
    checks = [(x.check, x.task) for x in v]
    assert checks == [
        ("max_drop", "push-v3"),
        ("missing_task", "door-open-v3"),
        ("min_pretrain_sr", None),
        ("min_finetune_sr", None),
    ]
    assert "push-v3" in v[0].message and "30.0 points" in v[0].message and v[0].value == pytest.approx(30.0)
    assert "door-open-v3" in v[2].message  # pretrain SR cannot be computed without it
    assert v[3].value == pytest.approx(0.6) and "hammer-v3" in v[3].message
    assert all("\n" not in str(x) for x in v)
    # passing gate, exactly at the limit
    assert retention_gate({"a": 0.8, "b": 1.0}, {"a": 0.9, "b": 1.0}, max_drop=10, min_pretrain_sr=0.9) == []
    # thresholds are fractions
    with pytest.raises(SambarError, match=r"fraction in \[0, 1\]"):
        retention_gate(new, parent, min_pretrain_sr=80)
    with pytest.raises(SambarError, match="parent"):
        retention_gate(new, None, max_drop=5)


def test_gate_accepts_raw_results_and_records():
    parent = result_record(RESULTS, suite="metaworld", date="2026-01-01T00:00:00Z")
    worse = {**RESULTS, "reach-v3": {s: [False] * 4 for s in (0, 1, 2)}}
    assert task_rates(parent)["reach-v3"] == pytest.approx(0.75)
    v = retention_gate(worse, parent, max_drop=20)
    assert [(x.check, x.task) for x in v] == [("max_drop", "reach-v3")]
    assert v[0].value == pytest.approx(75.0)


def test_result_record_is_json_and_complete():
    rec = result_record(
        RESULTS, suite="metaworld", finetune_tasks=["hammer-v3"], date="2026-01-02T03:04:05Z",
        extra={"policy_sha256": "ab" * 32},
    )
    rec2 = json.loads(json.dumps(rec, allow_nan=False))
    assert rec2 == rec
    assert rec["suite"] == "metaworld" and rec["tasks"] == ["reach-v3", "push-v3", "hammer-v3"]
    assert rec["pretrain_tasks"] == ["reach-v3", "push-v3"] and rec["finetune_tasks"] == ["hammer-v3"]
    assert rec["episodes"] == 4 and rec["seeds"] == [0, 1, 2] and rec["confidence"] == 0.95
    assert rec["per_task"]["push-v3"]["per_seed"] == {"0": 0.25, "1": 0.5, "2": 0.0}
    assert rec["per_task"]["push-v3"]["successes"] == 3 and rec["per_task"]["push-v3"]["episodes"] == 12
    assert set(rec["metrics"]) == {"pretrain_sr", "finetune_sr", "weighted_avg_sr"}
    assert rec["metrics"]["finetune_sr"]["mean"] == pytest.approx(0.75)
    assert rec["tool"]["name"] == "sambar-artifacts" and rec["tool"]["version"]
    assert rec["date"] == "2026-01-02T03:04:05Z" and rec["extra"]["policy_sha256"] == "ab" * 32


def test_single_seed_record_has_null_ci():
    rec = result_record({"reach-v3": {0: [True, False]}}, suite="metaworld")
    assert rec["metrics"]["pretrain_sr"] == {"mean": 0.5, "ci": None, "std": None, "n": 1}
    json.dumps(rec, allow_nan=False)


def test_plot_writes_png(tmp_path: Path):
    rec = result_record(RESULTS, suite="metaworld", finetune_tasks=["hammer-v3"])
    out = plot_task_success(rec, tmp_path / "charts" / "sr.png", title="MT3")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000
    out2 = plot_task_success(RESULTS, tmp_path / "raw.png")
    assert out2.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["charts", "raw.png"]  # no temp files left
