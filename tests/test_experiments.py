"""The experiment harness: interval arithmetic against known values, and a 2-cell grid that runs
through the real CLIs, resumes without redoing finished cells, and never leaves a half cell."""

from __future__ import annotations

import json
import math

import pytest

from lerobot_trajfm.experiments import harness, report
from lerobot_trajfm.experiments.stats import bootstrap_mean_interval, paired_difference, wilson_interval


def test_wilson_interval_known_values():
    # Wilson 95% score intervals (z = 1.959964): 8/10 -> [0.4902, 0.9433]; 0/20 -> [0, 0.1611];
    # 50/100 -> [0.4038, 0.5962]
    assert wilson_interval(8, 10) == pytest.approx((0.49016, 0.94331), abs=1e-4)
    assert wilson_interval(0, 20) == pytest.approx((0.0, 0.16113), abs=1e-4)
    assert wilson_interval(50, 100) == pytest.approx((0.40383, 0.59617), abs=1e-4)
    low, high = wilson_interval(20, 20)
    assert high == 1.0 and low == pytest.approx(0.83887, abs=1e-4)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_bootstrap_and_paired_difference():
    assert bootstrap_mean_interval([2.0] * 10) == (2.0, 2.0)
    values = [0.0, 1.0] * 50
    low, high = bootstrap_mean_interval(values)
    se = 0.5 / math.sqrt(100)  # the normal-theory interval is mean +- 1.96 se
    assert low == pytest.approx(0.5 - 1.96 * se, abs=0.02) and high == pytest.approx(0.5 + 1.96 * se, abs=0.02)
    assert bootstrap_mean_interval(values, seed=3) == bootstrap_mean_interval(values, seed=3)
    d = paired_difference({1: 1, 2: 1, 3: 0, 9: 1}, {1: 0, 2: 1, 3: 0, 4: 1})
    assert d["n_pairs"] == 3 and d["mean"] == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="share no"):
        paired_difference({1: 1}, {2: 1})


def test_grid_definitions_are_consistent():
    for name, spec in harness.GRIDS.items():
        cells = harness.grid_cells(spec)
        assert len({c.name for c in cells}) == len(cells), name
    long = harness.grid_cells(harness.GRIDS["fr3_long_horizon_cpu"])
    assert sum(c.method in ("trajfm", "consistency_fm", "ddpm") for c in long) == 9
    assert harness.GRIDS["fr3_long_horizon_cpu"].eval_episodes >= 50
    # Euler ablations share the full model's training (same flags), they only change inference
    spec = harness.GRIDS["fr3_long_horizon_cpu"]
    key = lambda m: harness._train_key(spec, harness.Cell("microwave-kettle", m, 0, 20))  # noqa: E731
    assert key("euler_same_nfe") == key("trajfm") != key("no_vel")


def test_smoke_grid_runs_resumes_and_reports(tmp_path, monkeypatch):
    pytest.importorskip("metaworld")
    results, work = tmp_path / "results", tmp_path / "work"
    cfg = harness.ExperimentConfig(grid="smoke", results_dir=results, work_dir=work)
    status = harness.run(cfg)
    assert set(status.values()) == {"ran"} and len(status) == 2
    for name in status:
        cell = json.loads((results / f"{name}.json").read_text())
        assert len(cell["episodes"]) == 2 and [e["seed"] for e in cell["episodes"]] == [100000, 100001]
        assert cell["checkpoint_evaluated"] == "last" and cell["wall_clock_s"]["eval_s"] > 0
        assert cell["versions"]["lerobot"] and cell["machine"]["cpus"]
    # an interrupted cell (no JSON) is redone, a finished one is skipped
    (results / f"{next(iter(status))}.json").unlink()
    calls = []
    original = harness.run_cell
    monkeypatch.setattr(harness, "run_cell", lambda *a, **k: calls.append(a[1].name) or original(*a, **k))
    status2 = harness.run(cfg)
    assert calls == [next(iter(status))] and sorted(status2.values()) == ["finished earlier", "ran"]
    summary = report.run(report.ReportConfig(results_dir=results))
    rows = {r["method"]: r for r in summary["rows"]}
    assert set(rows) == {"trajfm", "consistency_fm"} and rows["consistency_fm"]["trajfm_minus_this_success_pct"]["n_pairs"] == 2
    assert (results / "report.md").exists() and (results / "success.png").stat().st_size > 1000
