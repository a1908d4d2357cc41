"""The experiment harness: interval arithmetic against known values, and a 2-cell grid that runs
through the real CLIs, resumes without redoing finished cells, and never leaves a half cell."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
import sys
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lerobot_trajfm.experiments import harness, report
from lerobot_trajfm.experiments.stats import (
    bootstrap_mean_interval,
    cluster_bootstrap_mean_interval,
    paired_difference,
    paired_ratio_of_means,
    wilson_interval,
)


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


def test_cluster_bootstrap_carries_the_variation_between_training_seeds():
    # one cluster: exactly the ordinary bootstrap
    values = [0.0, 1.0, 1.0, 0.0, 1.0]
    assert cluster_bootstrap_mean_interval([values]) == bootstrap_mean_interval(values)
    # two seeds that disagree completely (0/50 and 50/50): a resample draws seed A twice with
    # probability 1/4 (mean 0) and seed B twice with 1/4 (mean 1), so the 95% interval is [0, 1];
    # pooling the 100 episodes as independent gives about 0.5 +- 0.1 instead
    a, b = [0.0] * 50, [1.0] * 50
    assert cluster_bootstrap_mean_interval([a, b]) == (0.0, 1.0)
    low, high = bootstrap_mean_interval(a + b)
    assert 0.35 < low < 0.45 and 0.55 < high < 0.65
    # seeds that agree: about the pooled interval
    same = [[0.0, 1.0] * 25, [1.0, 0.0] * 25]
    c_low, c_high = cluster_bootstrap_mean_interval(same)
    p_low, p_high = bootstrap_mean_interval(same[0] + same[1])
    assert c_low == pytest.approx(p_low, abs=0.03) and c_high == pytest.approx(p_high, abs=0.03)
    with pytest.raises(ValueError, match="empty"):
        cluster_bootstrap_mean_interval([[1.0], []])
    # paired differences clustered by the key's first element (the training seed)
    d = paired_difference({(0, 1): 1, (0, 2): 1, (1, 1): 0, (1, 2): 0}, {(0, 1): 0, (0, 2): 0, (1, 1): 0, (1, 2): 0},
                          cluster=lambda k: k[0])  # fmt: skip
    assert d["mean"] == 0.5 and d["n_clusters"] == 2 and (d["low"], d["high"]) == (0.0, 1.0)
    assert "n_clusters" not in paired_difference({1: 1}, {1: 0})


def test_paired_ratio_of_means_known_values():
    # two pairs (2, 1) and (4, 1): ratio 6 / 2 = 3; a resample draws pair 1 twice (ratio 2), pair 2
    # twice (4) or one of each (3), each pure draw with probability 1/4 > 2.5%: interval [2, 4]
    r = paired_ratio_of_means({1: 2.0, 2: 4.0, 7: 9.0}, {1: 1.0, 2: 1.0})
    assert r["ratio"] == 3.0 and r["n_pairs"] == 2 and (r["low"], r["high"]) == (2.0, 4.0)
    # clustered by training seed: seed 0 at ratio 1, seed 1 at ratio 3 -> 2, interval [1, 3]
    a = {(0, 1): 1.0, (0, 2): 1.0, (1, 1): 3.0, (1, 2): 3.0}
    b = dict.fromkeys(a, 1.0)
    r = paired_ratio_of_means(a, b, cluster=lambda k: k[0])
    assert r["ratio"] == 2.0 and r["n_clusters"] == 2 and (r["low"], r["high"]) == (1.0, 3.0)
    assert paired_ratio_of_means({1: 1.0}, {1: 0.0}) is None  # no ratio against a zero reward
    with pytest.raises(ValueError, match="share no"):
        paired_ratio_of_means({1: 1.0}, {2: 1.0})


def test_report_with_training_seeds_and_phases(tmp_path):
    """Two training seeds per method: per-seed success and the two-stage interval; a phased task
    (S1): the paired S1 difference next to the overall one, from hand-computed values."""
    cells = [
        _fake_cell("trajfm", 800, [True, True, False, False], seed=0),
        _fake_cell("trajfm", 800, [True, True, True, True], seed=1),
        _fake_cell("ddpm", 800, [False, False, False, False], seed=0),
        _fake_cell("ddpm", 800, [True, False, False, False], seed=1),
    ]
    s1 = [[True, True, True, False], [True, True, True, True], [True, False, False, False], [True, True, False, False]]
    for cell, flags in zip(cells, s1, strict=True):
        cell["cell"]["task"] = "microwave-kettle"
        for episode, flag in zip(cell["episodes"], flags, strict=True):
            episode["s1_success"] = flag
            episode["progress"] = 0.5 * flag + 0.1  # graded progress (FR3 cells since it exists)
    for i, cell in enumerate(cells):
        (tmp_path / f"{i}.json").write_text(json.dumps(cell))
    summary = report.run(report.ReportConfig(results_dir=tmp_path))
    rows = {r["method"]: r for r in summary["rows"]}
    # a phased task gets an S1 panel next to overall success (which may be 0 for everyone)
    assert report._panels(summary["rows"], ["microwave-kettle"]) == [("microwave-kettle", "success"),
                                                                     ("microwave-kettle", "s1")]  # fmt: skip
    assert (tmp_path / "success.png").stat().st_size > 1000
    assert rows["trajfm"]["success_pct_by_seed"] == {"0": 50.0, "1": 100.0}
    # seeds at 50% and 100%: the two-stage interval reaches down to 25% (seed 0 drawn twice, then
    # its 8 episodes resampled), well below the pooled Wilson interval of 6/8, [40.9, 92.9]
    assert rows["trajfm"]["success_ci_seeds_pct"] == pytest.approx([25.0, 100.0])
    assert rows["trajfm"]["success_ci_pct"] == pytest.approx([40.93, 92.85], abs=0.01)
    # trajfm - ddpm, success: seed 0 (1,1,0,0)-(0,0,0,0), seed 1 (1,1,1,1)-(1,0,0,0) -> 5/8 = 62.5
    # S1: seed 0 (1,1,1,0)-(1,0,0,0) -> 2/4, seed 1 (1,1,1,1)-(1,1,0,0) -> 2/4: 50
    d, d1 = rows["ddpm"]["trajfm_minus_this_success_pct"], rows["ddpm"]["trajfm_minus_this_s1_pct"]
    assert d["mean"] == pytest.approx(62.5) and d["n_clusters"] == 2 and d["n_pairs"] == 8
    assert d1["mean"] == pytest.approx(50.0) and d1["n_clusters"] == 2
    # progress: trajfm 0.1 + 0.5 * 7/8, and its paired difference half the S1 one (25 points)
    assert rows["trajfm"]["progress_mean"] == pytest.approx(0.1 + 0.5 * 7 / 8)
    assert rows["ddpm"]["trajfm_minus_this_progress_pct"]["mean"] == pytest.approx(25.0)
    text = (tmp_path / "report.md").read_text()
    assert "success % per seed" in text and "trajfm - this, S1 points" in text and "progress x 100" in text
    # per-seed S1 next to per-seed success, each interval after a semicolon
    assert rows["trajfm"]["s1_pct_by_seed"] == {"0": 75.0, "1": 100.0}
    assert rows["ddpm"]["s1_pct_by_seed"] == {"0": 25.0, "1": 50.0}
    assert "S1 % per seed" in text and "| 75, 100; [" in text and "| 25, 50; [" in text
    assert "| 50, 100; [" in text and "+62 [" in text and "(8 pairs, 2 seeds) | +50 [" in text
    assert "| 53.8 [" in text and text.count("(8 pairs, 2 seeds)") == 3 + 3  # main table and the pairs table
    # reward = success here: trajfm 6 of 8, ddpm 1 of 8 -> ratio 6
    assert rows["ddpm"]["trajfm_over_this_reward_ratio"]["ratio"] == pytest.approx(6.0)
    (pair,) = summary["pairs"]
    assert (pair["a"], pair["b"], pair["minus_this_success_pct"]["mean"]) == ("trajfm", "ddpm", pytest.approx(62.5))
    assert "## Every pair of methods" in text and "| microwave-kettle | 800 | trajfm | ddpm | +62 [" in text
    assert "| 6.00 [" in text
    # each training seed alone: seed 0 (1,1,0,0)-(0,0,0,0) = +50, seed 1 (1,1,1,1)-(1,0,0,0) = +75, each an
    # ordinary paired bootstrap over that seed's 4 evaluation seeds; reward ratio 4/1 at seed 1, none at
    # seed 0 (ddpm's reward there is 0)
    seed0, seed1 = pair["by_training"]
    assert (seed0["a"], seed0["b"], seed1["a"], seed1["b"]) == ("0", "0", "1", "1")
    alone = paired_difference(dict(enumerate([1, 1, 1, 1])), dict(enumerate([1, 0, 0, 0])))
    assert {k: seed1["minus_this_success_pct"][k] for k in alone} == pytest.approx(
        {k: (v if k.startswith("n_") else 100 * v) for k, v in alone.items()}
    )
    assert seed1["minus_this_success_pct"]["low"] == pytest.approx(25.0)
    assert seed0["minus_this_success_pct"]["mean"] == pytest.approx(50.0)
    assert seed0["minus_this_s1_pct"]["mean"] == seed1["minus_this_s1_pct"]["mean"] == pytest.approx(50.0)
    assert "over_this_reward_ratio" not in seed0 and seed1["over_this_reward_ratio"]["ratio"] == pytest.approx(4.0)
    assert "## Every pair of methods, per training seed" in text
    assert "| microwave-kettle | 800 | trajfm | ddpm | 1 | +75 [+25, +100] (4 pairs) |" in text
    assert "| microwave-kettle | 800 | trajfm | ddpm | 0 | +50 [" in text
    # every training on 4 episodes: the episodes column is the total alone
    assert "| 2 | 8 |" in text and "| 8 (" not in text
    # trainings evaluated on different numbers of episodes: each one's count after the total
    (tmp_path / "grown").mkdir()
    for i, flags in enumerate([[True, False], [True, True, True, False]]):
        (tmp_path / "grown" / f"{i}.json").write_text(json.dumps(_fake_cell("trajfm", 800, flags, seed=i)))
    grown = report.run(report.ReportConfig(results_dir=tmp_path / "grown", plot=False))
    assert grown["rows"][0]["episodes_by_seed"] == {"0": 2, "1": 4}
    assert "| 2 | 6 (2, 4) | 67 [" in (tmp_path / "grown" / "report.md").read_text()
    # one seed and no phases: neither extra column
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "a.json").write_text(json.dumps(_fake_cell("trajfm", 800, [True])))
    report.run(report.ReportConfig(results_dir=tmp_path / "x", plot=False))
    head = (tmp_path / "x" / "report.md").read_text().splitlines()[0]
    assert "per seed" not in head and "S1" not in head


def test_training_curve_reads_lerobot_train_log_lines():
    log = (
        "Training:   5%|5         | 40/800 [00:11<02:54,  4.36step/s]INFO 2026-12-15 16:09:57 ot_train.py:641 "
        "step:40 smpl:1K ep:14 epch:1.43 loss:0.376 grdn:2.588 lr:4.1e-05 updt_s:0.257 data_s:0.021 smp/s:115 "
        "loss_ddpm:0.376\nINFO ... Checkpoint policy after step 800\n"
        "INFO x step:2K smpl:64K ep:2K epch:57 loss:0.012 grdn:0.1 lr:1.0e-06 loss_cfm:0.01 loss_multistep:0.002\n"
    )
    # lerobot prints step 80 as "80" and 2400 as "2K": the step comes from the line's index
    assert harness.training_curve(log, log_freq=40) == [
        {"step": 40, "loss": 0.376, "grdn": 2.588, "lr": 4.1e-05, "loss_ddpm": 0.376},
        {"step": 80, "loss": 0.012, "grdn": 0.1, "lr": 1.0e-06, "loss_cfm": 0.01, "loss_multistep": 0.002},
    ]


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


def test_num_demos_override_gets_its_own_data_and_trainings():
    spec = harness.GRIDS["fr3_long_horizon_cpu"]
    cell = harness.Cell("microwave-kettle", "trajfm", 0, 20)
    more = replace(spec, num_demos=20)
    # the default keeps the names earlier runs used; another count never shares data or a training
    assert harness._data_name(spec, "microwave-kettle") == "microwave-kettle"
    assert harness._data_name(more, "microwave-kettle") == "microwave-kettle__20demos_seed0"
    assert harness._data_name(replace(spec, demo_seed=5), "microwave-kettle") == "microwave-kettle__10demos_seed5"
    assert harness._train_key(more, cell) != harness._train_key(spec, cell)
    assert harness._train_key(replace(spec, steps=spec.steps), cell) == harness._train_key(spec, cell)
    with pytest.raises(ValueError, match="--num_demos"):
        harness.run(harness.ExperimentConfig(grid="fr3_long_horizon_cpu", num_demos=0, dry_run=True))
    for name in ("steps", "eval_episodes", "batch_size"):
        with pytest.raises(ValueError, match=f"--{name} must be >= 1"):
            harness.run(harness.ExperimentConfig(grid="smoke", dry_run=True, **{name: 0}))


def test_paper_size_overrides_get_their_own_clouds_and_trainings(tmp_path):
    """--num_points builds other clouds from the same demos (never reusing the 256-point ones),
    --aux_batch_fraction and --preset=paper reach lerobot-train, each is its own training, and a
    results dir of another budget is refused with the field named."""
    spec = harness.GRIDS["metaworld_cpu"]
    cell = harness.Cell("assembly-v3", "trajfm", 0, 50)
    paper = replace(spec, num_points=512, aux_batch_fraction=1.0, preset="paper", batch_size=64)
    assert harness._clouds_name(spec) == "demos_pointclouds" and harness._clouds_name(paper) == "demos_pointclouds_512pts"
    assert harness._data_name(paper, "assembly-v3") == harness._data_name(spec, "assembly-v3")  # the same demos
    keys = {harness._train_key(s, cell) for s in (spec, replace(spec, num_points=512), replace(spec, aux_batch_fraction=1.0))}
    assert len(keys) == 3
    clouds = harness.data_dir(paper, "assembly-v3", tmp_path) / harness._clouds_name(paper)
    _, cmd = harness.train_command(paper, cell, clouds, tmp_path, "cuda")
    assert "--policy.aux_batch_fraction=1.0" in cmd and "--policy.preset=paper" in cmd and "--batch_size=64" in cmd
    assert f"--dataset.root={clouds}" in cmd and not any("scheduler_warmup_steps" in a for a in cmd)
    _, cpu_cmd = harness.train_command(spec, cell, clouds, tmp_path, "cpu")
    assert "--policy.scheduler_warmup_steps=50" in cpu_cmd and "--policy.aux_batch_fraction=0.25" in cpu_cmd
    for flags, message in (({"num_points": 0}, "--num_points must be >= 1"),
                           ({"aux_batch_fraction": 0.0}, "--aux_batch_fraction must lie in"),
                           ({"aux_batch_fraction": 1.5}, "--aux_batch_fraction must lie in")):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            harness.run(harness.ExperimentConfig(grid="metaworld_cpu", dry_run=True, **flags))
    results = tmp_path / "results"
    results.mkdir()
    recorded = {"cell": {"eval_episodes": 50}, "grid": json.loads(json.dumps(asdict(spec)))}
    (results / f"{cell.name}.json").write_text(json.dumps(recorded))
    status = harness.run(harness.ExperimentConfig(grid="metaworld_cpu", cells=[cell.name], results_dir=results, dry_run=True))
    assert status == {cell.name: "finished earlier"}
    with pytest.raises(ValueError, match="num_points: recorded 256, asked 512.*aux_batch_fraction: recorded 0.25, asked 1.0"):
        harness.run(harness.ExperimentConfig(grid="metaworld_cpu", cells=[cell.name], results_dir=results, dry_run=True,
                                             num_points=512, aux_batch_fraction=1.0))  # fmt: skip


def test_seeds_override_the_grids_training_seeds_and_move_the_ablations():
    status = harness.run(harness.ExperimentConfig(grid="fr3_long_horizon_cpu", seeds=[3, 1], dry_run=True))
    assert "microwave-kettle__ddpm__seed3" in status and "microwave-kettle__trajfm__seed1" in status
    assert not any("seed0" in name or "seed2" in name for name in status)
    assert "microwave-kettle__no_vel__seed3" in status and "microwave-kettle__no_vel__seed1" not in status
    for bad in ([], [1, 1], [-1]):
        with pytest.raises(ValueError, match=r"--seeds must be distinct training seeds >= 0"):
            harness.run(harness.ExperimentConfig(grid="fr3_long_horizon_cpu", seeds=bad, dry_run=True))


def test_eval_checkpoints_add_cells_and_save_what_they_evaluate():
    spec = replace(harness.GRIDS["fr3_long_horizon_cpu"], steps=2400, eval_checkpoints=(1600, 800))
    names = [c.name for c in harness.grid_cells(spec) if c.method == "trajfm" and c.seed == 0]
    assert names == ["microwave-kettle__trajfm__seed0__step800", "microwave-kettle__trajfm__seed0__step1600",
                     "microwave-kettle__trajfm__seed0"]  # fmt: skip
    assert not any(c.checkpoint for c in harness.grid_cells(spec) if c.method == "no_vel")  # ablations: last only
    assert harness._save_freq(spec) == 800 and harness._save_freq(replace(spec, eval_checkpoints=(1000,))) == 200
    cell = harness.Cell("microwave-kettle", "trajfm", 0, 20)
    plain = replace(spec, eval_checkpoints=())
    assert harness._save_freq(plain) == 2400 and harness._train_key(spec, cell) != harness._train_key(plain, cell)
    for bad in ((2400,), (0,), (3000,)):
        with pytest.raises(ValueError, match="eval_checkpoints"):
            harness.grid_cells(replace(spec, eval_checkpoints=bad))


def test_sampler_variants_share_the_training_and_change_only_inference():
    spec = harness.GRIDS["metaworld_cpu"]
    key = lambda m: harness._train_key(spec, harness.Cell("assembly-v3", m, 0, 20))  # noqa: E731
    assert key("trajfm@rk4_1") == key("trajfm@euler_4") == key("trajfm") != key("consistency_fm@rk4_1")
    assert key("ddpm@ddim_4") == key("ddpm") and key("flowpolicy") != key("consistency_fm")
    assert harness.method_flags("trajfm@euler_4")[1] == ("--policy.solver=euler", "--policy.num_inference_steps=4")
    assert harness.method_flags("ddpm@ddim_2")[1] == ("--policy.solver=ddim", "--policy.num_inference_steps=2")
    for bad, message in (("trajfm@rk4", "rk4_1"), ("trajfm@ddim_4", "ddim samples"), ("ddpm@euler_4", "ddim samples"),
                         ("dp3@rk4_1", "unknown method 'dp3'"), ("trajfm@rk4_0", "rk4_1")):  # fmt: skip
        with pytest.raises(ValueError, match=message):
            harness.method_flags(bad)
    # --methods swaps the grid's methods; an unknown one fails before anything runs
    with pytest.raises(ValueError, match="trajfm@heun_4"):
        harness.run(harness.ExperimentConfig(grid="metaworld_cpu", methods=["trajfm@heun_4"], dry_run=True))
    status = harness.run(harness.ExperimentConfig(
        grid="metaworld_cpu", methods=["trajfm@rk4_1"], cells=["assembly-v3__trajfm@rk4_1__seed0"], dry_run=True,
        results_dir=Path("/nonexistent/results"),
    ))  # fmt: skip
    assert status == {"assembly-v3__trajfm@rk4_1__seed0": "to do"}


def test_cells_record_which_cpu_ran_them(tmp_path):
    """The CPU id of the first processor block: family, model, stepping and a digest of its flags
    (their order does not matter); None without x86 fields."""
    from lerobot_trajfm.scripts.benchmark import _cpu_id

    block = "processor\t: {i}\ncpu family\t: 26\nmodel\t\t: {m}\nmodel name\t: AMD EPYC\nstepping\t: 1\nflags\t\t: {f}\n"
    info = tmp_path / "cpuinfo"
    info.write_text(block.format(i=0, m=2, f="fpu avx2 avx512f") + "\n" + block.format(i=1, m=9, f="fpu"))
    flags = hashlib.sha256(b"avx2 avx512f fpu").hexdigest()[:8]
    assert _cpu_id(info) == f"family 26 model 2 stepping 1 flags {flags}"
    info.write_text(block.format(i=0, m=2, f="avx512f fpu avx2"))
    assert _cpu_id(info) == f"family 26 model 2 stepping 1 flags {flags}"
    info.write_text(block.format(i=0, m=1, f="avx512f fpu avx2"))
    assert _cpu_id(info) != f"family 26 model 2 stepping 1 flags {flags}"
    info.write_text("processor\t: 0\nBogoMIPS\t: 50.00\n")  # e.g. an ARM machine
    assert _cpu_id(info) is None and _cpu_id(tmp_path / "missing") is None


def test_smoke_grid_runs_resumes_and_reports(tmp_path, monkeypatch):
    pytest.importorskip("metaworld")
    results, work = tmp_path / "results", tmp_path / "work"
    cfg = harness.ExperimentConfig(grid="smoke", results_dir=results, work_dir=work)
    status = harness.run(cfg)
    assert set(status.values()) == {"ran"} and len(status) == 2
    prints, weights = set(), {}
    for name in status:
        cell = json.loads((results / f"{name}.json").read_text())
        # the weights it evaluated, as lerobot-train saved them
        out = Path(next(a for a in cell["commands"]["train"] if a.startswith("--output_dir=")).split("=", 1)[1])
        saved = (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").read_bytes()
        weights[name] = cell["checkpoint_sha256"]
        assert weights[name] == hashlib.sha256(saved).hexdigest()[:16]
        prints.add(json.dumps(cell["data_fingerprint"], sort_keys=True))
        assert len(cell["episodes"]) == 2 and [e["seed"] for e in cell["episodes"]] == [100000, 100001]
        assert cell["checkpoint_evaluated"] == "last" and cell["wall_clock_s"]["eval_s"] > 0
        assert cell["versions"]["lerobot"] and cell["machine"]["cpus"] and cell["machine"]["torch_cpu_capability"]
        held = cell["held_out"]  # 2 demos (seeds 0, 1), 2 evaluation episodes (100000, 100001)
        assert held["distinct_eval_initial_states"] == 2 and held["eval_states_equal_to_a_demo"] == 0
        assert cell["demo_seeds"] == [0, 1] and held["min_distance_to_a_demo"] > 0
        curve = cell["train_curve"]  # 4 steps logged every step
        assert [r["step"] for r in curve] == [1, 2, 3, 4] and all(r["loss"] > 0 for r in curve)
    # both cells trained on the same demos: one fingerprint, of both tables; it changes with the
    # data, and not with the file's metadata (the HF writer's random fingerprint: a re-recording)
    assert len(prints) == 1
    assert len(set(weights.values())) == 2  # two methods, two trainings, two policies
    assert json.loads(next(iter(prints))).keys() == {
        "demos_rgbd", "demos_pointclouds", "fingerprint_of", "demos_rgbd_columns", "demos_pointclouds_channels"}
    data = next((work / "data").iterdir())  # the one task's demos
    clouds = harness._clouds_name(harness.GRIDS["smoke"])  # 64 points: demos_pointclouds_64pts
    fingerprint = lambda: harness.data_fingerprint(data, clouds)  # noqa: E731
    before = fingerprint()
    assert before == json.loads(next(iter(prints)))
    columns_before = harness.column_fingerprints(data / clouds)
    path = next((data / clouds / "data").rglob("*.parquet"))
    saved = path.read_bytes()
    original = pq.read_table(path)
    assert b'"fingerprint": "' in original.schema.metadata[b"huggingface"]
    hf = original.schema.metadata[b"huggingface"].replace(b'"fingerprint": "', b'"fingerprint": "f00d')
    pq.write_table(original.replace_schema_metadata({**original.schema.metadata, b"huggingface": hf}), path)
    assert path.read_bytes() != saved and fingerprint() == before
    column = original.column_names.index("observation.state")
    field = original.schema.field(column)
    state = pa.array([[v + 1e-3 for v in row] for row in original["observation.state"].to_pylist()], field.type)
    pq.write_table(original.set_column(column, field, state), path)
    assert fingerprint()["demos_pointclouds"] != before["demos_pointclouds"]
    assert fingerprint()["demos_rgbd"] == before["demos_rgbd"]
    # the column fingerprints say which column changed, and by how much its mean moved
    columns_after = harness.column_fingerprints(data / clouds)
    changed = [name for name in columns_before if columns_before[name]["sha256"] != columns_after[name]["sha256"]]
    assert changed == ["observation.state"]
    shift = [a - b for a, b in zip(columns_after["observation.state"]["mean"], columns_before["observation.state"]["mean"])]
    assert shift == pytest.approx([1e-3] * len(shift), rel=1e-3, abs=1e-5)
    # the channel fingerprints tell a change of the clouds' colour from one of their geometry
    channels = before["demos_pointclouds_channels"]
    assert channels.keys() == {k for k in original.column_names if k.startswith("observation.point_cloud.")} != set()
    name = next(iter(channels))
    assert channels[name].keys() == {"xyz", "rgb"} and len(channels[name]["rgb"]["mean"]) == 3
    column, field = original.column_names.index(name), original.schema.field(name)
    recoloured = [[[*p[:3], *(c * 0.5 for c in p[3:])] for p in frame] for frame in original[name].to_pylist()]
    storage = pa.array(recoloured, getattr(field.type, "storage_type", field.type))
    array = pa.ExtensionArray.from_storage(field.type, storage) if isinstance(field.type, pa.ExtensionType) else storage
    pq.write_table(original.set_column(column, field, array), path)
    after = harness.cloud_channel_fingerprints(data / clouds)
    assert {k: v for k, v in after.items() if k != name} == {k: v for k, v in channels.items() if k != name}
    assert after[name]["xyz"] == channels[name]["xyz"] and after[name]["rgb"]["sha256"] != channels[name]["rgb"]["sha256"]
    total_before = sum(channels[name]["rgb"]["mean"])  # the colour halved in one frame table: its mean falls
    assert 0 < sum(after[name]["rgb"]["mean"]) < total_before
    path.write_bytes(saved)
    with pytest.raises(FileNotFoundError, match="no frame tables"):  # a wrong directory is no fingerprint
        harness.data_fingerprint(data)
    # an interrupted cell (no JSON) is redone, a finished one is skipped; the redone cell reuses the
    # finished training and still reports that training's own wall-clock and curve
    first = json.loads((results / f"{next(iter(status))}.json").read_text())
    (results / f"{next(iter(status))}.json").unlink()
    calls = []
    original = harness.run_cell
    monkeypatch.setattr(harness, "run_cell", lambda *a, **k: calls.append(a[1].name) or original(*a, **k))
    status2 = harness.run(cfg)
    assert calls == [next(iter(status))] and sorted(status2.values()) == ["finished earlier", "ran"]
    again = json.loads((results / f"{next(iter(status))}.json").read_text())
    assert again["train_shared_with_earlier_cell"] and not first["train_shared_with_earlier_cell"]
    assert again["wall_clock_s"]["train_s"] == first["wall_clock_s"]["train_s"] > 0
    assert again["train_curve"] == first["train_curve"]
    summary = report.run(report.ReportConfig(results_dir=results))
    rows = {r["method"]: r for r in summary["rows"]}
    assert set(rows) == {"trajfm", "consistency_fm"} and rows["consistency_fm"]["trajfm_minus_this_success_pct"]["n_pairs"] == 2
    assert (results / "report.md").exists() and (results / "success.png").stat().st_size > 1000
    # an intermediate checkpoint (--eval_checkpoints): its own cell, from a training that saved it
    name = "drawer-open-v3__trajfm__seed0__step2"
    cfg = harness.ExperimentConfig(grid="smoke", results_dir=results, work_dir=work, eval_checkpoints=[2], cells=[name])
    assert harness.run(cfg) == {name: "ran"}
    cell = json.loads((results / f"{name}.json").read_text())
    policy_path = next(a for a in cell["commands"]["eval"] if a.startswith("--policy.path="))
    assert cell["checkpoint_evaluated"] == 2 and policy_path.endswith("checkpoints/000002/pretrained_model")
    assert "--save_freq=2" in cell["commands"]["train"] and not cell["train_shared_with_earlier_cell"]
    done = json.loads((Path(policy_path.split("=", 1)[1]).parents[2] / "trajfm_train_done.json").read_text())
    assert cell["wall_clock_s"]["train_s"] == pytest.approx(done["seconds"] / 2)
    rows = {(r["method"], r["train_steps"], r["run_steps"]) for r in report.run(report.ReportConfig(results_dir=results))["rows"]}
    assert ("trajfm", 2, 4) in rows and ("trajfm", 4, 4) in rows


def test_initial_state_comparison_known_values():
    from lerobot_trajfm.experiments.initial_states import compare_initial_states

    demos = np.array([[0.0, 0.0], [1.0, 0.0]])
    evals = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 2.0], [1.0, 0.3]])
    r = compare_initial_states(demos, evals)
    assert r["eval_initial_states"] == 4 and r["distinct_eval_initial_states"] == 3
    assert r["eval_states_equal_to_a_demo"] == 2 and r["min_distance_to_a_demo"] == 0.0
    assert r["median_distance_to_closest_demo"] == pytest.approx(0.15)


def test_what_the_seeds_randomise_is_what_is_compared():
    """assembly-v3 keeps its nut in place and moves its peg: the nut alone would call all seeds
    equal (the 0.0 mm the main job's old check printed); the random vector tells them apart."""
    pytest.importorskip("metaworld")
    from lerobot_trajfm.envs.metaworld_rgbd import MetaworldRGBDEnv
    from lerobot_trajfm.experiments.initial_states import held_out_report, initial_state_vectors

    env = MetaworldRGBDEnv("assembly-v3", image_size=16, cameras=("corner2",))
    try:
        nuts = []
        for seed in (0, 1):
            env.reset(seed=seed)
            nuts.append(env.last_raw_obs[4:7].copy())
    finally:
        env.close()
    assert np.allclose(nuts[0], nuts[1])
    vectors = initial_state_vectors("assembly-v3", [0, 1, 0])
    assert not np.allclose(vectors[0], vectors[1]) and np.array_equal(vectors[0], vectors[2])
    report = held_out_report("assembly-v3", [0, 1], [1, 5, 6])
    assert report["eval_states_equal_to_a_demo"] == 1 and report["distinct_eval_initial_states"] == 3
    fr3 = initial_state_vectors("microwave-kettle", [0, 1])
    assert fr3.shape == (2, 5) and not np.allclose(fr3[0], fr3[1])


def _fake_cell(method: str, steps: int, successes: list[bool], seed: int = 0, curve: bool = True) -> dict:
    return {
        "cell": {"task": "assembly-v3", "method": method, "seed": seed, "eval_episodes": len(successes)},
        "grid": {"steps": steps},
        "wall_clock_s": {"train_s": 60.0 * steps / 800},
        "train_curve": [{"step": s, "loss": 1.0 / s} for s in (steps // 2, steps)] if curve else [],
        "episodes": [{"seed": 100000 + i, "sum_reward": float(ok), "max_reward": 1.0, "success": ok}
                     for i, ok in enumerate(successes)],
    }  # fmt: skip


def test_intermediate_checkpoints_are_rows_of_their_own(tmp_path):
    """A checkpoint at step 800 of a 2400-step run is not a run of 800 steps: separate rows, paired
    differences only between rows of the same kind, a dashed curve along the run."""
    out = tmp_path / "r"
    out.mkdir()
    cells = {
        "t800": _fake_cell("trajfm", 800, [True, False]),
        "d800": _fake_cell("ddpm", 800, [True, True]),
        "t2400": _fake_cell("trajfm", 2400, [True, True]),
        "t2400_800": _fake_cell("trajfm", 2400, [False, False]) | {"checkpoint_evaluated": 800},
        "d2400_800": _fake_cell("ddpm", 2400, [True, False]),
    }
    for name in ("t2400_800", "d2400_800"):
        cells[name]["cell"]["checkpoint"] = 800
        cells[name]["wall_clock_s"]["train_s"] = 20.0  # pro rata, as the harness writes it
    for name, cell in cells.items():
        (out / f"{name}.json").write_text(json.dumps(cell))
    summary = report.run(report.ReportConfig(results_dir=out))
    rows = {(r["method"], r["train_steps"], r["run_steps"]): r for r in summary["rows"]}
    assert set(rows) == {("trajfm", 800, 800), ("ddpm", 800, 800), ("trajfm", 2400, 2400), ("trajfm", 800, 2400),
                         ("ddpm", 800, 2400)}  # fmt: skip
    # trajfm - ddpm at 800 of 2400: (0 - 1, 0 - 0) -> -50; at a run of 800: (1 - 1, 0 - 1) -> -50 too,
    # but from its own pairs
    assert rows[("ddpm", 800, 2400)]["trajfm_minus_this_success_pct"]["mean"] == pytest.approx(-50)
    assert rows[("ddpm", 800, 800)]["trajfm_minus_this_success_pct"]["mean"] == pytest.approx(-50)
    assert rows[("trajfm", 800, 2400)]["successes"] == 0 and rows[("trajfm", 800, 800)]["successes"] == 1
    assert "| assembly-v3 | trajfm | 800 of 2400 | 0.3 |" in (out / "report.md").read_text()
    # across budgets: step 800 of the run is paired with its end, never with the other 800-step run
    got = {(p["method"], p["a"]["train_steps"], p["a"]["run_steps"], p["b"]["train_steps"], p["b"]["run_steps"])
           for p in summary["budget_pairs"]}  # fmt: skip
    assert got == {("trajfm", 2400, 2400, 800, 800), ("trajfm", 2400, 2400, 800, 2400)}
    lines = report._step_series([r for r in summary["rows"] if r["task"] == "assembly-v3"], "trajfm")
    assert [(label, [r["train_steps"] for r in line], curve) for label, line, curve in lines] == [
        ("trajfm", [800, 2400], False), ("trajfm, checkpoints of one 2400-step run", [800, 2400], True)]  # fmt: skip
    assert (out / "success_vs_steps.png").stat().st_size > 1000
    with pytest.raises(ValueError, match=r"steps=800 \(of 2400\)"):
        report.summarise([cells["t2400_800"], cells["t2400_800"]])


def test_budget_sweep_report_keeps_budgets_apart(tmp_path):
    """Cells of the same task/method at two budgets (two results dirs) are two rows; the paired
    difference pairs trajfm with the other method at the same budget only."""
    low, high, out = tmp_path / "800", tmp_path / "2400", tmp_path / "sweep"
    cells = {
        low / "a__trajfm.json": _fake_cell("trajfm", 800, [True, False, False, False]),
        low / "a__ddpm.json": _fake_cell("ddpm", 800, [True, True, True, False]),
        high / "a__trajfm.json": _fake_cell("trajfm", 2400, [True, True, True, True]),
        high / "a__ddpm.json": _fake_cell("ddpm", 2400, [True, True, False, False], curve=False),
    }
    for path, cell in cells.items():
        path.parent.mkdir(exist_ok=True)
        path.write_text(json.dumps(cell))
    summary = report.run(report.ReportConfig(results_dir=out, include=[low, high]))
    rows = {(r["method"], r["train_steps"]): r for r in summary["rows"]}
    assert set(rows) == {("trajfm", 800), ("ddpm", 800), ("trajfm", 2400), ("ddpm", 2400)}
    assert rows[("trajfm", 2400)]["successes"] == 4 and rows[("ddpm", 800)]["successes"] == 3
    assert rows[("ddpm", 800)]["trajfm_minus_this_success_pct"]["mean"] == pytest.approx(-50)
    assert rows[("ddpm", 2400)]["trajfm_minus_this_success_pct"]["mean"] == pytest.approx(50)
    assert rows[("ddpm", 2400)]["train_curves"] == {} and len(rows[("trajfm", 800)]["train_curves"]["0"]) == 2
    assert "| assembly-v3 | ddpm | 2400 | 3.0 |" in (out / "report.md").read_text()
    for png in ("success.png", "success_vs_steps.png", "train_loss.png"):
        assert (out / png).stat().st_size > 1000
    # the same training reported twice would count its episodes twice: refused, naming both files
    (out / "again.json").write_text(json.dumps(cells[low / "a__ddpm.json"]))
    with pytest.raises(ValueError, match="method=ddpm steps=800 seed=0.*again.json"):
        report.run(report.ReportConfig(results_dir=out, include=[low, high]))
    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- trajfm-benchmark:experiments -->\nold\n<!-- /trajfm-benchmark:experiments -->\nrest\n")
    (out / "again.json").unlink()
    report.run(report.ReportConfig(results_dir=out, include=[low, high], readme=readme, plot=False))
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("rest\n") and "old" not in text
    assert "| assembly-v3 | trajfm | 2400 |" in text and str(high) in text
    readme.write_text("no markers\n")
    with pytest.raises(ValueError, match="trajfm-benchmark:experiments"):
        report.run(report.ReportConfig(results_dir=out, include=[low, high], readme=readme, plot=False))
    assert readme.read_text() == "no markers\n"
    with pytest.raises(FileNotFoundError, match="no results directory"):
        report.run(report.ReportConfig(results_dir=out, include=[tmp_path / "missing"]))


def test_cells_on_other_demos_are_rows_of_their_own(tmp_path):
    """Cells trained on 20 and on 50 demos are different budgets: their own rows (not a duplicate
    training), methods paired only on the same demos, and each method against itself across
    budgets in a table of its own, from hand-computed values."""

    def cell(method, steps, demos, successes, demo_seed=0):
        c = _fake_cell(method, steps, successes)
        c["grid"].update(num_demos=demos, demo_seed=demo_seed)
        return c

    a = cell("ddpm", 2400, 20, [False, False, True, False])
    b = cell("trajfm", 2400, 20, [True, False, False, False])
    c = cell("ddpm", 2400, 50, [True, True, True, False])
    d = cell("ddpm", 4800, 50, [True, True, True, True])
    for i, x in enumerate((a, b, c, d)):
        (tmp_path / f"{i}.json").write_text(json.dumps(x))
    summary = report.run(report.ReportConfig(results_dir=tmp_path))
    rows = {(r["method"], r["train_steps"], r["num_demos"]): r for r in summary["rows"]}
    assert set(rows) == {("ddpm", 2400, 20), ("trajfm", 2400, 20), ("ddpm", 2400, 50), ("ddpm", 4800, 50)}
    # trajfm - ddpm on 20 demos: (1 - 0, 0, 0 - 1, 0) -> 0; ddpm on 50 demos has no trajfm to pair with
    assert rows[("ddpm", 2400, 20)]["trajfm_minus_this_success_pct"]["mean"] == pytest.approx(0)
    assert "trajfm_minus_this_success_pct" not in rows[("ddpm", 2400, 50)]
    assert [(p["a"], p["b"], p["num_demos"]) for p in summary["pairs"]] == [("trajfm", "ddpm", 20)]
    # ddpm at its budgets, the larger first: 50/2400 - 20/2400 = (1, 1, 0, 0) -> +50,
    # 50/4800 - 20/2400 = (1, 1, 0, 1) -> +75, 50/4800 - 50/2400 = (0, 0, 0, 1) -> +25
    got = {(p["a"]["num_demos"], p["a"]["train_steps"], p["b"]["num_demos"], p["b"]["train_steps"]):
           p["minus_this_success_pct"]["mean"] for p in summary["budget_pairs"]}  # fmt: skip
    assert got == {(50, 2400, 20, 2400): pytest.approx(50), (50, 4800, 20, 2400): pytest.approx(75),
                   (50, 4800, 50, 2400): pytest.approx(25)}  # fmt: skip
    assert {p["method"] for p in summary["budget_pairs"]} == {"ddpm"}
    text = (tmp_path / "report.md").read_text()
    assert "| train steps | demos |" in text and "| assembly-v3 | ddpm | 2400 | 50 | 3.0 |" in text
    assert "| assembly-v3 | 2400, 20 demos | trajfm | ddpm | +0 [" in text
    assert "## Each method at two budgets" in text
    assert "| assembly-v3 | ddpm | 4800, 50 demos | 2400, 20 demos | +75 [" in text
    # a line of the budget curve never joins cells trained on other demos
    lines = report._step_series(summary["rows"], "ddpm")
    assert [(label, [r["train_steps"] for r in line]) for label, line, _ in lines] == [
        ("ddpm, 20 demos", [2400]), ("ddpm, 50 demos", [2400, 4800])]  # fmt: skip
    for png in ("success.png", "success_vs_steps.png", "train_loss.png"):
        assert (tmp_path / png).stat().st_size > 1000
    assert report._demos_label({"num_demos": 20, "demo_seed": 5}) == "20 (demo seed 5)"
    assert report._demos_label({"num_demos": 0, "demo_seed": 0}) == "?"  # a cell that did not record it
    # the same training on the same demos twice is still refused
    (tmp_path / "again.json").write_text(json.dumps(c))
    with pytest.raises(ValueError, match="method=ddpm steps=2400 seed=0 demos=50.*again.json"):
        report.summarise(report.load_cells(tmp_path))


def test_cells_on_another_recording_of_the_demos_are_flagged(tmp_path):
    """Two recordings of the same demo seeds whose tables differ (e.g. recorded on another CPU):
    the report still pairs their cells (same seeds) but names both recordings, their cells and
    CPUs; one recording, or cells with the old byte hash, give no warning."""

    def cell(method, seed, rgbd, processor, of="table content", cpu_id=None):
        c = _fake_cell(method, 2400, [True, False, True], seed=seed)
        c["grid"].update(num_demos=50, demo_seed=0)
        c["data_fingerprint"] = {"demos_rgbd": rgbd, "demos_pointclouds": rgbd[::-1], "fingerprint_of": of}
        c["machine"] = {"processor": processor, **({"cpu_id": cpu_id} if cpu_id else {})}
        return c

    # two VMs of one CPU name, told apart by the CPU id that newer cells record
    cells = {"ddpm_s0": cell("ddpm", 0, "aaaa", "AMD EPYC"),
             "trajfm_s0": cell("trajfm", 0, "aaaa", "AMD EPYC", cpu_id="family 26 model 2 stepping 1 flags 78b0b3f3"),
             "trajfm_s1": cell("trajfm", 1, "bbbb", "Intel(R) Xeon(R) Processor")}  # fmt: skip
    for name, c in cells.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(c))
    summary = report.run(report.ReportConfig(results_dir=tmp_path, plot=False))
    [group] = summary["demo_recordings"]
    assert (group["task"], group["num_demos"]) == ("assembly-v3", 50)
    assert [(r["demos_rgbd"], r["cells"], r["processors"]) for r in group["recordings"]] == [
        ("aaaa", ["ddpm_s0", "trajfm_s0"], ["AMD EPYC", "AMD EPYC family 26 model 2 stepping 1 flags 78b0b3f3"]),
        ("bbbb", ["trajfm_s1"], ["Intel(R) Xeon(R) Processor"])]
    text = (tmp_path / "report.md").read_text()
    assert "## Demo recordings" in text and "2 recordings of the same demo seeds" in text
    assert "rgbd bbbb, clouds bbbb (on Intel(R) Xeon(R) Processor): 1 cells (trajfm_s1)" in text
    assert summary["pairs"], "cells on both recordings are still compared"
    # clouds of another point count from the same demos are not another recording
    cells["trajfm_s1"]["data_fingerprint"]["demos_rgbd"] = "aaaa"
    for name, points in (("ddpm_s0", 256), ("trajfm_s0", 256), ("trajfm_s1", 512)):
        cells[name]["grid"]["num_points"] = points
        (tmp_path / f"{name}.json").write_text(json.dumps(cells[name]))
    assert report.summarise(report.load_cells(tmp_path))["demo_recordings"] == []
    # ... but clouds of the same point count with other content are another build: named, with the
    # channels that differ where both builds record them
    xyz, rgb = {"sha256": "x1", "mean": [0.0, 0.0, 0.5]}, {"sha256": "r1", "mean": [0.5, 0.5, 0.5]}
    cells["trajfm_s1"]["grid"]["num_points"] = 256
    cells["trajfm_s1"]["data_fingerprint"]["demos_pointclouds_channels"] = {"observation.point_cloud.top": {"xyz": xyz, "rgb": rgb}}
    (tmp_path / "trajfm_s1.json").write_text(json.dumps(cells["trajfm_s1"]))
    summary = report.run(report.ReportConfig(results_dir=tmp_path, plot=False))
    [group] = summary["demo_recordings"]
    [recording] = group["recordings"]
    assert recording["cloud_builds"] == [{"num_points": 256, "builds": [
        {"demos_pointclouds": "aaaa", "cells": ["ddpm_s0", "trajfm_s0"]}, {"demos_pointclouds": "bbbb", "cells": ["trajfm_s1"]}],
        "differing_channels": None, "channels_compared": 1}]  # fmt: skip
    text = (tmp_path / "report.md").read_text()
    assert "one recording whose clouds were built more than once with other content" in text
    assert ("256 points, 2 builds: clouds aaaa: 2 cells (ddpm_s0, trajfm_s0); clouds bbbb: 1 cells (trajfm_s1); "
            "channels not compared (1 of the builds record channel fingerprints") in text
    cells["ddpm_s0"]["data_fingerprint"]["demos_pointclouds_channels"] = {
        "observation.point_cloud.top": {"xyz": xyz, "rgb": {**rgb, "sha256": "r2"}}}
    (tmp_path / "ddpm_s0.json").write_text(json.dumps(cells["ddpm_s0"]))
    summary = report.run(report.ReportConfig(results_dir=tmp_path, plot=False))
    assert summary["demo_recordings"][0]["recordings"][0]["cloud_builds"][0]["differing_channels"] == [
        "observation.point_cloud.top rgb"]
    assert "channels that differ: observation.point_cloud.top rgb" in (tmp_path / "report.md").read_text()
    # one recording: no warning; a byte-hashed (pre-2026-12-17) cell is not taken for another recording
    cells["trajfm_s1"]["data_fingerprint"] = {"demos_rgbd": "cccc", "demos_pointclouds": "dddd"}
    (tmp_path / "trajfm_s1.json").write_text(json.dumps(cells["trajfm_s1"]))
    summary = report.run(report.ReportConfig(results_dir=tmp_path, plot=False))
    assert summary["demo_recordings"] == [] and "## Demo recordings" not in (tmp_path / "report.md").read_text()


def test_report_says_which_columns_two_recordings_differ_in(tmp_path):
    """With column fingerprints (cells from 2026-12-19 on), the warning names the differing
    columns and how far apart their means are; columns with equal hashes are not listed; a
    recording without column fingerprints is left out of the verdict (which then names the
    recordings it compared), and with fewer than two that have them there is none."""

    def cell(method, seed, rgbd, columns):
        c = _fake_cell(method, 2400, [True, False], seed=seed)
        c["data_fingerprint"] = {"demos_rgbd": rgbd, "demos_pointclouds": rgbd[::-1], "fingerprint_of": "table content"}
        if columns is not None:
            c["data_fingerprint"]["demos_rgbd_columns"] = columns
        return c

    a = {"action": {"sha256": "a1", "mean": [0.5, -0.25]}, "observation.state": {"sha256": "s1", "mean": [1.0]},
         "observation.images.top_depth": {"sha256": "d1"}, "index": {"sha256": "i1", "mean": [9.5]}}  # fmt: skip
    b = {**a, "action": {"sha256": "a2", "mean": [0.5, -0.2]}, "observation.images.top_depth": {"sha256": "d2"}}
    cells = {"trajfm_s0": cell("trajfm", 0, "aaaa", a), "ddpm_s0": cell("ddpm", 0, "bbbb", b)}
    for name, c in cells.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(c))
    summary = report.run(report.ReportConfig(results_dir=tmp_path, plot=False))
    [group] = summary["demo_recordings"]
    assert group["differing_columns"].keys() == {"action", "observation.images.top_depth"}
    assert group["differing_columns"]["action"] == pytest.approx(0.05)
    assert group["differing_columns"]["observation.images.top_depth"] is None
    assert all("columns" not in r for r in group["recordings"])  # the verdict, not the raw hashes
    text = (tmp_path / "report.md").read_text()
    assert "columns that differ: action (means up to 0.05 apart), observation.images.top_depth" in text
    assert "columns_compared_between" not in group
    # a third recording whose cell predates column fingerprints: the verdict is between the two that
    # have them, and says so
    (tmp_path / "flowpolicy_s0.json").write_text(json.dumps(cell("flowpolicy", 0, "cccc", None)))
    summary = report.run(report.ReportConfig(results_dir=tmp_path, plot=False))
    [group] = summary["demo_recordings"]
    assert len(group["recordings"]) == 3
    assert group["differing_columns"].keys() == {"action", "observation.images.top_depth"}
    assert group["columns_compared_between"] == ["aaaa", "bbbb"]
    assert ("columns that differ (between the 2 recordings with column fingerprints, rgbd aaaa, bbbb; the others' "
            "cells predate them): action (means up to 0.05 apart)") in (tmp_path / "report.md").read_text()
    # only one recording with column fingerprints: nothing to compare them with
    (tmp_path / "ddpm_s0.json").write_text(json.dumps(cell("ddpm", 0, "bbbb", None)))  # an older cell
    summary = report.run(report.ReportConfig(results_dir=tmp_path, plot=False))
    assert summary["demo_recordings"][0]["differing_columns"] is None
    assert "columns_compared_between" not in summary["demo_recordings"][0]
    assert "columns that differ" not in (tmp_path / "report.md").read_text()


def test_a_recordings_column_file_stands_for_its_cells_without_columns(tmp_path):
    """An older recording made again on another machine with the same table fingerprint: its
    ``demos_columns.json`` gives the columns its cells lack, in the results dir or an --include'd
    one; a column file that is not one is an error naming it."""

    def cell(method, rgbd, columns=None):
        c = _fake_cell(method, 2400, [True, False], seed=0)
        c["data_fingerprint"] = {"demos_rgbd": rgbd, "demos_pointclouds": rgbd[::-1], "fingerprint_of": "table content"}
        if columns is not None:
            c["data_fingerprint"]["demos_rgbd_columns"] = columns
        return c

    a = {"action": {"sha256": "a1", "mean": [0.5, -0.25]}, "observation.state": {"sha256": "s1", "mean": [1.0]}}
    b = {**a, "action": {"sha256": "a2", "mean": [0.5, -0.2]}, "observation.state": {"sha256": "s2", "mean": [1.0]}}
    old, new = tmp_path / "old", tmp_path / "new"
    old.mkdir(), new.mkdir()
    (old / "trajfm_s0.json").write_text(json.dumps(cell("trajfm", "aaaa")))  # predates column fingerprints
    (new / "ddpm_s0.json").write_text(json.dumps(cell("ddpm", "bbbb", b)))
    cfg = report.ReportConfig(results_dir=new, include=[old], plot=False)
    assert report.run(cfg)["demo_recordings"][0]["differing_columns"] is None  # no columns for aaaa yet
    fp = {"demos_rgbd": "aaaa", "demos_pointclouds": "aaaa"[::-1], "fingerprint_of": "table content", "demos_rgbd_columns": a}
    (old / "demos_columns.json").write_text(json.dumps({"what": "aaaa recorded again", "data_fingerprint": fp}))
    [group] = report.run(cfg)["demo_recordings"]
    assert group["differing_columns"] == {"action": pytest.approx(0.05), "observation.state": 0.0}
    assert "columns_compared_between" not in group
    assert ("columns that differ: action (means up to 0.05 apart), observation.state (means equal to the 6 digits "
            "recorded)") in (new / "report.md").read_text()
    # a column file for a recording no cell trained on changes nothing
    (new / "demos_columns.json").write_text(json.dumps({"data_fingerprint": {**fp, "demos_rgbd": "cccc"}}))
    assert report.run(cfg)["demo_recordings"] == [group]
    (old / "demos_columns.json").write_text(json.dumps({"data_fingerprint": {"demos_rgbd": "aaaa"}}))
    with pytest.raises(ValueError, match=r"old/demos_columns.json: no data_fingerprint with demos_rgbd"):
        report.run(cfg)


def test_one_training_seed_on_two_recordings_is_two_trainings(tmp_path):
    """A method trained at seed 0 on the AMD recording and again on the Intel one: two trainings
    (both counted, labelled by recording), not the same training twice; each is paired with the
    other method's training on the same recording, else on the same CPU make, else the only one
    left; the same training twice is still refused."""

    def cell(method, seed, rgbd, processor, successes):
        c = _fake_cell(method, 2400, successes, seed=seed)
        c["grid"].update(num_demos=50, demo_seed=0)
        c["data_fingerprint"] = {"demos_rgbd": rgbd, "demos_pointclouds": rgbd[::-1], "fingerprint_of": "table content"}
        c["machine"] = {"processor": processor}
        return c

    amd, intel = "AMD EPYC 7B13", "Intel(R) Xeon(R) Processor"
    cells = {
        "ddpm_s0_amd": cell("ddpm", 0, "aaaaaaaaaa", amd, [True, True, False, False]),
        "ddpm_s0_intel": cell("ddpm", 0, "bbbbbbbbbb", intel, [False, False, False, False]),
        "trajfm_s0": cell("trajfm", 0, "aaaaaaaaaa", amd, [False, False, False, False]),
        "trajfm_s1": cell("trajfm", 1, "bbbbbbbbbb", intel, [True, True, True, True]),
        "ddpm_s1": cell("ddpm", 1, "aaaaaaaaaa", amd, [True, False, False, False]),
        "cfm_s0": cell("consistency_fm", 0, "cccccccccc", amd, [True, True, True, True]),
    }
    for name, c in cells.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(c))
    summary = report.run(report.ReportConfig(results_dir=tmp_path, plot=False))
    rows = {r["method"]: r for r in summary["rows"]}
    ddpm = rows["ddpm"]
    assert ddpm["episodes"] == 12 and ddpm["successes"] == 3
    assert ddpm["trainings"] == ["0 (demos aaaaaaaa)", "0 (demos bbbbbbbb)", "1"]
    assert ddpm["success_pct_by_seed"] == {"0 (demos aaaaaaaa)": 50.0, "0 (demos bbbbbbbb)": 0.0, "1": 25.0}
    pairs = {(p["a"], p["b"]): p for p in summary["pairs"]}
    # trajfm seed 0 meets ddpm seed 0 on its own recording (0 - 50), seed 1 the only ddpm seed 1
    # (100 - 25, across recordings): 8 pairs, mean (-2 + 3) / 8
    d = pairs[("trajfm", "ddpm")]
    assert d["minus_this_success_pct"]["n_pairs"] == 8
    assert d["minus_this_success_pct"]["mean"] == pytest.approx(100 * (-2 + 3) / 8)
    assert d["trainings_paired"] == {"0": "0 (demos aaaaaaaa)", "1": "1"}
    # consistency_fm's seed 0 is on a third recording: the AMD ddpm training (same CPU make) is its partner
    c = pairs[("consistency_fm", "ddpm")]
    assert c["minus_this_success_pct"]["n_pairs"] == 4 and c["minus_this_success_pct"]["mean"] == pytest.approx(50.0)
    text = (tmp_path / "report.md").read_text()
    assert "| 2 (3 trainings) | 12 |" in text and "50 (seed 0, demos aaaaaaaa), 0 (seed 0, demos bbbbbbbb), 25 (seed 1); [" in text
    # the same training (same seed, same recording) in two files is still counted once, refused
    (tmp_path / "ddpm_s0_amd_again.json").write_text(json.dumps(cells["ddpm_s0_amd"]))
    with pytest.raises(ValueError, match=r"two results for .*method=ddpm .*seed=0 .*recording aaaaaaaaaa"):
        report.summarise(report.load_cells(tmp_path))


def test_a_training_with_two_candidate_partners_is_compared_with_their_mean(tmp_path):
    """trajfm seed 1 on an Intel recording, ddpm seed 1 on two AMD recordings: neither ddpm
    training is its partner (no shared recording or CPU make), so trajfm's episodes meet the mean of
    both ddpm trainings on each evaluation seed, as one cluster, instead of leaving seed 1 out of
    the comparison; the pairs of seed 0 (one recording) stay one to one."""

    def cell(method, seed, rgbd, processor, successes, rewards):
        c = _fake_cell(method, 2400, successes, seed=seed)
        c["grid"].update(num_demos=50, demo_seed=0)
        c["data_fingerprint"] = {"demos_rgbd": rgbd, "demos_pointclouds": rgbd[::-1], "fingerprint_of": "table content"}
        c["machine"] = {"processor": processor}
        for e, r in zip(c["episodes"], rewards, strict=True):
            e["sum_reward"] = r
        return c

    amd, intel = "AMD EPYC", "Intel(R) Xeon(R) Processor"
    cells = {
        "trajfm_s0": cell("trajfm", 0, "aaaaaaaaaa", amd, [False, False], [1.0, 1.0]),
        "ddpm_s0": cell("ddpm", 0, "aaaaaaaaaa", amd, [True, False], [2.0, 2.0]),
        "trajfm_s1": cell("trajfm", 1, "bbbbbbbbbb", intel, [True, True], [3.0, 3.0]),
        "ddpm_s1_a": cell("ddpm", 1, "aaaaaaaaaa", amd, [True, False], [4.0, 2.0]),
        "ddpm_s1_c": cell("ddpm", 1, "cccccccccc", amd, [False, False], [2.0, 0.0]),
    }
    for name, c in cells.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(c))
    summary = report.run(report.ReportConfig(results_dir=tmp_path, plot=False))
    d = {(p["a"], p["b"]): p for p in summary["pairs"]}[("trajfm", "ddpm")]
    # seed 0: 0 - 1 and 0 - 0; seed 1 against ddpm's mean per evaluation seed: 1 - 0.5 and 1 - 0
    assert d["minus_this_success_pct"]["n_pairs"] == 4 and d["minus_this_success_pct"]["n_clusters"] == 2
    assert d["minus_this_success_pct"]["mean"] == pytest.approx(100 * (-1 + 0 + 0.5 + 1) / 4)
    # rewards: trajfm 1, 1, 3, 3 against ddpm 2, 2, (4 + 2) / 2, (2 + 0) / 2
    assert d["over_this_reward_ratio"]["ratio"] == pytest.approx(8 / 8)
    assert d["trainings_paired"] == {"0": "0", "1": "1 (demos aaaaaaaa) + 1 (demos cccccccc)"}
    # the main table's trajfm column is the same comparison
    rows = {r["method"]: r for r in summary["rows"]}
    assert rows["ddpm"]["trainings"] == ["0", "1 (demos aaaaaaaa)", "1 (demos cccccccc)"]
    assert rows["ddpm"]["trajfm_minus_this_success_pct"]["mean"] == pytest.approx(d["minus_this_success_pct"]["mean"])


def test_report_leaves_out_other_json_files_and_names_a_broken_cell(tmp_path):
    """A results dir may hold JSON that is not a cell (a recording's column fingerprints, notes):
    the report leaves it out; a cell file without what every cell has is an error naming the file."""
    (tmp_path / "trajfm.json").write_text(json.dumps(_fake_cell("trajfm", 2400, [True, False, True])))
    columns = {"demos_rgbd": "aaaa", "fingerprint_of": "table content",
               "demos_rgbd_columns": {"observation.state": {"sha256": "ab", "mean": [0.1]}}}  # fmt: skip
    (tmp_path / "demos_columns.json").write_text(json.dumps({"what": "a recording's columns", "data_fingerprint": columns}))
    (tmp_path / "notes.json").write_text(json.dumps(["a list"]))
    cells = report.load_cells(tmp_path)
    assert [Path(c["_path"]).name for c in cells] == ["trajfm.json"]
    summary = report.run(report.ReportConfig(results_dir=tmp_path, plot=False))
    assert [r["method"] for r in summary["rows"]] == ["trajfm"]
    broken = _fake_cell("ddpm", 2400, [True])
    del broken["grid"]
    (tmp_path / "ddpm.json").write_text(json.dumps(broken))
    with pytest.raises(ValueError, match=r"ddpm.json: a cell result without \['grid'\]"):
        report.load_cells(tmp_path)
    (tmp_path / "ddpm.json").write_text('{"cell": ')
    with pytest.raises(ValueError, match=r"ddpm.json: not readable as JSON"):
        report.load_cells(tmp_path)


def test_single_budget_report_draws_no_budget_curve(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps(_fake_cell("trajfm", 800, [True, False], curve=False)))
    report.run(report.ReportConfig(results_dir=tmp_path))
    assert (tmp_path / "success.png").exists()
    assert not (tmp_path / "success_vs_steps.png").exists() and not (tmp_path / "train_loss.png").exists()


def test_training_loss_that_logs_as_zero_still_draws(tmp_path):
    """lerobot-train logs 3 decimals, so a small loss reads 0.000: the loss panel must not drop it
    or warn about a log axis with no positive values (it goes linear below 1e-3)."""
    import warnings

    cell = _fake_cell("ddpm", 800, [True])
    cell["train_curve"] = [{"step": 400, "loss": 0.0}, {"step": 800, "loss": 0.0}]
    (tmp_path / "a.json").write_text(json.dumps(cell))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        summary = report.summarise(report.load_cells(tmp_path))
        assert report.plot_training_loss(summary, tmp_path / "loss.png").stat().st_size > 1000


def test_resuming_with_another_budget_is_refused(tmp_path):
    """A finished cell is skipped only if it ran with the budget asked now: a results dir of 2400-step
    cells resumed with --steps=800 would otherwise report 2400-step numbers as this run's."""
    from dataclasses import asdict

    spec = harness.GRIDS["smoke"]
    name = f"{spec.tasks[0]}__{spec.methods[0]}__seed{spec.seeds[0]}"
    cell = {"grid": asdict(spec), "cell": {"eval_episodes": spec.eval_episodes}, "episodes": []}
    (tmp_path / f"{name}.json").write_text(json.dumps(cell))
    cfg = harness.ExperimentConfig(grid="smoke", results_dir=tmp_path, work_dir=tmp_path / "work", dry_run=True)
    assert harness.run(cfg)[name] == "finished earlier"
    with pytest.raises(ValueError, match=rf"{name} \(steps: recorded {spec.steps}, asked 8\).*--results_dir"):
        harness.run(replace(cfg, steps=8))
    with pytest.raises(ValueError, match="eval_episodes: recorded 2, asked 5"):
        harness.run(replace(cfg, eval_episodes=5))
    # a cell written before a field existed is not compared on it
    del cell["grid"]["aux_batch_fraction"]
    (tmp_path / f"{name}.json").write_text(json.dumps(cell))
    assert harness.resume_conflicts(tmp_path / f"{name}.json", replace(spec, aux_batch_fraction=0.5),
                                    harness.grid_cells(spec)[0]) == []  # fmt: skip
    (tmp_path / f"{name}.json").write_text("{not json")
    with pytest.raises(ValueError, match="cannot be read"):
        harness.run(cfg)
    assert (tmp_path / f"{name}.json").read_text() == "{not json"  # left as it was
    (tmp_path / f"{name}.json").write_text("[]")
    with pytest.raises(ValueError, match="not a cell result"):
        harness.run(cfg)


def test_training_marker_is_trusted_only_when_whole(tmp_path, monkeypatch):
    """A finished training is reused through its marker; a marker that does not parse (a write cut
    short by an older version) means the training is done again, never a crash or a reused half."""
    spec = harness.GRIDS["smoke"]
    cell = harness.grid_cells(spec)[0]
    runs = []

    def fake_run(cmd, log, watch=None):  # stands in for lerobot-train: a checkpoint and a log with one loss line
        out = Path(next(a for a in cmd if a.startswith("--output_dir=")).split("=", 1)[1])
        (out / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
        log.parent.mkdir(parents=True, exist_ok=True)
        log.write_text("INFO x step:1 smpl:8 loss:0.5\n")
        runs.append(out)
        return 1.5

    monkeypatch.setattr(harness, "_run", fake_run)
    checkpoint, record, _ = harness.train(spec, cell, tmp_path / "clouds", tmp_path, "cpu")
    assert (record["reused"], record["seconds"], len(runs)) == (False, 1.5, 1)
    done = checkpoint.parents[2] / "trajfm_train_done.json"
    assert json.loads(done.read_text())["seconds"] == 1.5
    assert [p.name for p in done.parent.iterdir() if p.name.startswith(".")] == []  # no temporary left
    assert harness.train(spec, cell, tmp_path / "clouds", tmp_path, "cpu")[1]["reused"] is True
    assert len(runs) == 1
    done.write_text('{"seconds": 1.5, "comm')  # cut short
    checkpoint, record, _ = harness.train(spec, cell, tmp_path / "clouds", tmp_path, "cpu")
    assert (record["reused"], len(runs)) == (False, 2)
    assert json.loads(done.read_text())["curve"] == [{"step": max(1, spec.steps // 20), "loss": 0.5}]


def _fake_lerobot(monkeypatch, runs: list) -> None:
    """Stands in for lerobot-train (a checkpoint and one loss line) and lerobot-eval (episode i of
    ``--seed=S`` succeeds iff S + i is even, its reward S + i), recording each command."""

    def fake_run(cmd, log, watch=None):
        args = dict(a[2:].split("=", 1) for a in cmd[1:] if a.startswith("--") and "=" in a)
        out = Path(args["output_dir"])
        log.parent.mkdir(parents=True, exist_ok=True)
        runs.append(cmd)
        if Path(cmd[0]).name == "lerobot-train":
            (out / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
            log.write_text("INFO x step:1 smpl:8 loss:0.5\n")
            return 2.0
        seeds = range(int(args["seed"]), int(args["seed"]) + int(args["eval.n_episodes"]))
        metrics = {"sum_rewards": [float(s) for s in seeds], "max_rewards": [1.0 for _ in seeds],
                   "successes": [s % 2 == 0 for s in seeds]}  # fmt: skip
        out.mkdir(parents=True)
        overall = {"n_episodes": len(seeds), "pc_success": 0.0}
        (out / "eval_info.json").write_text(json.dumps({"per_task": [{"metrics": metrics}], "overall": overall}))
        return 3.0

    monkeypatch.setattr(harness, "_run", fake_run)
    monkeypatch.setattr(harness, "prepare_data",
                        lambda spec, task, work: (harness.data_dir(spec, task, work) / harness._clouds_name(spec), {}))  # fmt: skip
    monkeypatch.setattr(harness, "data_fingerprint", lambda data, clouds="demos_pointclouds": {"fake": "0"})
    from lerobot_trajfm.scripts import main_job

    monkeypatch.setattr(main_job, "kept_demo_seeds", lambda root, task: [0, 1])


def test_growing_a_cell_adds_only_the_missing_episodes(tmp_path, monkeypatch):
    """--grow_eval=true: a finished 2-episode cell asked for 5 gets episodes 2-4 (seeds 100002..)
    from its kept checkpoint; episodes 0-1 are kept, not evaluated again; nothing is retrained; a cell
    whose checkpoint is gone, or a grow that fails, leaves the JSON as it was."""
    runs = []
    _fake_lerobot(monkeypatch, runs)
    from lerobot_trajfm.scripts import benchmark

    monkeypatch.setattr(benchmark, "_cpu_id", lambda: "family 6 model 85 stepping 7 flags 00000000")
    results, work = tmp_path / "results", tmp_path / "work"
    name = "drawer-open-v3__trajfm__seed0"
    cfg = harness.ExperimentConfig(grid="smoke", results_dir=results, work_dir=work, cells=[name])
    assert harness.run(cfg) == {name: "ran"}
    first = json.loads((results / f"{name}.json").read_text())
    assert [e["seed"] for e in first["episodes"]] == [100000, 100001] and len(runs) == 2
    assert first["machine"]["cpu_id"] == "family 6 model 85 stepping 7 flags 00000000"
    with pytest.raises(ValueError, match=r"eval_episodes: recorded 2, asked 5.*--grow_eval=true"):
        harness.run(replace(cfg, eval_episodes=5))  # without the flag: another budget
    grow = replace(cfg, eval_episodes=5, grow_eval=True)
    assert harness.run(replace(grow, dry_run=True)) == {name: "to grow (2 of 5 episodes; from its checkpoint here)"}
    assert len(runs) == 2
    assert harness.run(grow) == {name: "grew"}
    assert len(runs) == 3 and Path(runs[-1][0]).name == "lerobot-eval"  # one evaluation, no training
    assert "--seed=100002" in runs[-1] and "--eval.n_episodes=3" in runs[-1]
    grown = json.loads((results / f"{name}.json").read_text())
    assert [e["seed"] for e in grown["episodes"]] == [100000 + i for i in range(5)]
    assert grown["episodes"][:2] == first["episodes"]
    assert [e["success"] for e in grown["episodes"]] == [True, False, True, False, True]
    assert grown["cell"]["eval_episodes"] == 5 and grown["overall"]["n_episodes"] == 5
    assert grown["overall"]["pc_success"] == 60.0 and grown["overall"]["avg_sum_reward"] == 100002.0
    assert grown["wall_clock_s"]["eval_s"] == 6.0 and grown["wall_clock_s"]["train_s"] == first["wall_clock_s"]["train_s"]
    assert [(r["first_seed"], r["episodes"]) for r in grown["evaluations"]] == [(100000, 2), (100002, 3)]
    assert grown["evaluations"][0]["command"] == first["commands"]["eval"] and grown["commands"] == first["commands"]
    assert grown["held_out"]["eval_initial_states"] == 5
    # grown cells count as finished at their new size, and can grow again
    assert harness.run(grow) == {name: "finished earlier"} and len(runs) == 3
    # how an evaluation runs reaches lerobot-eval: one process and observation-frame videos by
    # default, the flags' values when given
    assert {"--eval.use_async_envs=false", "--env.video_from_observation=true"} <= set(runs[1])
    grow_other = replace(grow, eval_episodes=6, eval_async_envs=True, eval_video_from_observation=False)
    assert harness.run(grow_other) == {name: "grew"}
    assert {"--eval.use_async_envs=true", "--env.video_from_observation=false"} <= set(runs[-1])
    again = json.loads((results / f"{name}.json").read_text())
    assert [(r["first_seed"], r["episodes"]) for r in again["evaluations"]] == [(100000, 2), (100002, 3), (100005, 1)]
    with pytest.raises(ValueError, match="eval_episodes: recorded 6, asked 3"):  # never shrinks
        harness.run(replace(grow, eval_episodes=3))
    # another training than the one recorded (here: other steps would be refused as a budget; a
    # changed save_freq is not a budget field, but names another training directory)
    saved = (results / f"{name}.json").read_text()
    with pytest.raises(ValueError, match="from another training.*--eval_checkpoints"):
        harness.run(replace(grow, eval_episodes=8, eval_checkpoints=[2]))
    (said,) = harness.run(replace(grow, eval_episodes=8, eval_checkpoints=[2], dry_run=True)).values()
    assert said.startswith("to grow (6 of 8 episodes; refused: ") and "from another training" in said
    # its checkpoint gone (another machine, or outputs removed): refused, the JSON untouched
    for path in (work / "train").rglob("trajfm_train_done.json"):
        path.unlink()
    with pytest.raises(FileNotFoundError, match=rf"{name}: cannot add episodes.*another --results_dir"):
        harness.run(replace(grow, eval_episodes=8))
    assert (results / f"{name}.json").read_text() == saved and len(runs) == 4
    # the dry run says so, and whether a retraining here is expected to reproduce it (same CPU model)
    (said,) = harness.run(replace(grow, eval_episodes=8, dry_run=True)).values()
    assert said.startswith("to grow (6 of 8 episodes; its checkpoint is not here: pass --grow_retrain=true")
    assert said.endswith("it trained on this CPU model (family 6 model 85 stepping 7 flags 00000000): a retraining "
                         "here is expected to reproduce it)")  # fmt: skip
    monkeypatch.setattr(benchmark, "_cpu_id", lambda: "family 25 model 1 stepping 1 flags 11111111")
    (said,) = harness.run(replace(grow, eval_episodes=8, dry_run=True)).values()
    assert said.endswith("this machine is family 25 model 1 stepping 1 flags 11111111: retrainings on another CPU "
                         "model have not reproduced a cell so far)")  # fmt: skip
    assert len(runs) == 4


def test_a_grow_finds_the_recorded_training_dir_given_relative_or_absolute(tmp_path, monkeypatch):
    """A cell recorded with the harness's relative default (``outputs/experiments/...``) grows from
    the same directory given as an absolute ``--work_dir`` (and the other way round); another
    directory is still another training."""
    runs = []
    _fake_lerobot(monkeypatch, runs)
    monkeypatch.chdir(tmp_path)
    name = "drawer-open-v3__trajfm__seed0"
    cfg = harness.ExperimentConfig(grid="smoke", results_dir=tmp_path / "results", work_dir=Path("work"), cells=[name])
    assert harness.run(cfg) == {name: "ran"}
    recorded = json.loads((tmp_path / "results" / f"{name}.json").read_text())
    assert any(a.startswith("--output_dir=work/") for a in recorded["commands"]["train"])
    grow = replace(cfg, eval_episodes=3, grow_eval=True, work_dir=tmp_path / "work")
    assert harness.run(replace(grow, dry_run=True)) == {name: "to grow (2 of 3 episodes; from its checkpoint here)"}
    assert harness.run(grow) == {name: "grew"} and len(runs) == 3  # no retraining
    back = replace(grow, eval_episodes=4, work_dir=Path("work"))
    assert harness.run(back) == {name: "grew"} and len(runs) == 4
    with pytest.raises(ValueError, match="from another training"):
        harness.run(replace(grow, eval_episodes=5, work_dir=tmp_path / "elsewhere"))
    assert len(runs) == 4


def test_a_trajfm_cell_trained_before_its_training_reproduced_itself_is_not_retrained(tmp_path, monkeypatch):
    """Before TRAJFM_REPRODUCIBLE_SINCE a trajfm-objective training differed from its own rerun on
    one CPU, so such a cell is refused before anything runs (dry run and grow alike); cells of the
    other objectives, and trajfm cells from that commit on, go to the checks."""
    import subprocess

    since = harness.TRAJFM_REPRODUCIBLE_SINCE
    parent = subprocess.run(["git", "rev-parse", f"{since}^"], cwd=Path(harness.__file__).resolve().parents[2],
                            capture_output=True, text=True)  # fmt: skip
    if parent.returncode != 0:
        pytest.skip("needs this project's git history")
    before, after = {"git_commit": parent.stdout.strip()}, {"git_commit": f"{since}-dirty"}
    for method in ("trajfm", "merged_cloud", "no_vel", "trajfm_flowpolicy_cfm", "euler_same_nfe", "trajfm@rk4_1"):
        assert f"before {since[:7]}" in harness.retraining_refusal(method, before), method
        assert harness.retraining_refusal(method, after) is None
    for method in ("consistency_fm", "flowpolicy", "flowpolicy_code", "ddpm", "ddpm@ddim_4"):
        assert harness.retraining_refusal(method, before) is None, method
    assert harness.retraining_refusal("trajfm", {"git_commit": "0" * 40}) is None  # unknown here: the checks decide
    assert harness.retraining_refusal("trajfm", {}) is None

    runs = []
    _fake_lerobot(monkeypatch, runs)
    names = ["drawer-open-v3__trajfm__seed0", "drawer-open-v3__consistency_fm__seed0"]
    cfg = harness.ExperimentConfig(grid="smoke", results_dir=tmp_path / "results", work_dir=tmp_path / "work", cells=names)
    assert harness.run(cfg) == dict.fromkeys(names, "ran")
    for name in names:  # as if recorded before the fix, their checkpoints gone with their VM
        path = tmp_path / "results" / f"{name}.json"
        path.write_text(json.dumps({**json.loads(path.read_text()), **before}))
    shutil.rmtree(tmp_path / "work" / "train")
    retrain = replace(cfg, eval_episodes=3, grow_eval=True, grow_retrain=True)
    said = harness.run(replace(retrain, dry_run=True))
    assert said[names[0]].startswith(f"to grow (2 of 3 episodes; refused: it trained at {before['git_commit'][:7]}, before")
    assert said[names[1]].startswith("to grow (2 of 3 episodes; retrained first, and checked")
    saved, n = (tmp_path / "results" / f"{names[0]}.json").read_text(), len(runs)
    with pytest.raises(ValueError, match="did not reproduce itself on CPU"):
        harness.run(replace(retrain, cells=names[:1]))
    assert len(runs) == n and (tmp_path / "results" / f"{names[0]}.json").read_text() == saved
    # --grow_supersede=true: the refused one is trained anew, the other still retrained and checked
    said = harness.run(replace(retrain, grow_supersede=True, dry_run=True))
    assert said[names[0]].startswith("to supersede (2 of 3 episodes; no retraining can reproduce it: it trained at")
    assert said[names[1]].startswith("to grow (2 of 3 episodes; retrained first, and checked")
    assert harness.run(replace(retrain, grow_supersede=True, cells=names[:1])) == {names[0]: "superseded"}
    new = json.loads((tmp_path / "results" / f"{names[0]}.json").read_text())
    assert len(new["episodes"]) == 3 and new["supersedes"]["git_commit"] == before["git_commit"]
    assert "did not reproduce itself" in new["supersedes"]["why"] and "--grow_supersede" not in new["supersedes"]["why"]


def test_a_cell_that_cannot_grow_here_is_superseded_by_a_new_training_and_its_old_file_kept(tmp_path, monkeypatch):
    """--grow_supersede=true: a 2-episode cell asked for 3 whose training is gone (and not retrained)
    is trained anew and evaluated on all 3 episodes; its old file is kept byte for byte under
    superseded/ (copied before anything runs, once), the new cell names it, and the report lists
    both. A cell of the same training (an inference variant) then finds another training kept here:
    it is not grown from it, only superseded by it. Without the flag nothing changes."""
    runs = []
    _fake_lerobot(monkeypatch, runs)
    fake, trainings = harness._run, []

    def run_with_losses(cmd, log, watch=None):  # each training logs its own loss: two trainings differ
        seconds = fake(cmd, log, watch)
        if Path(cmd[0]).name == "lerobot-train":
            trainings.append(cmd)
            log.write_text(f"INFO x step:1 smpl:8 loss:{0.5 + 0.1 * len(trainings)}\n")
        elif "--seed=100000" in cmd and fail_eval:
            raise RuntimeError("interrupted")
        return seconds

    fail_eval = False
    monkeypatch.setattr(harness, "_run", run_with_losses)
    results, work = tmp_path / "results", tmp_path / "work"
    names = ["drawer-open-v3__trajfm__seed0", "drawer-open-v3__trajfm@rk4_1__seed0"]
    cfg = harness.ExperimentConfig(grid="smoke", results_dir=results, work_dir=work, cells=names,
                                   methods=["trajfm", "trajfm@rk4_1"])  # fmt: skip
    assert harness.run(cfg) == dict.fromkeys(names, "ran") and len(trainings) == 1  # one shared training
    old = {n: (results / f"{n}.json").read_bytes() for n in names}
    shutil.rmtree(work / "train")  # its training gone with its machine
    grow = replace(cfg, eval_episodes=3, grow_eval=True, cells=names[:1])
    with pytest.raises(FileNotFoundError, match="--grow_supersede=true trains it anew"):
        harness.run(grow)
    supersede = replace(grow, grow_supersede=True)
    with pytest.raises(ValueError, match="--grow_supersede=true .* pass it with --grow_eval=true"):
        harness.run(replace(supersede, grow_eval=False))
    (said,) = harness.run(replace(supersede, dry_run=True)).values()
    assert said == ("to supersede (2 of 3 episodes; its training is not on this machine and --grow_retrain is off: "
                    "trained anew and evaluated on all 3, the old cell kept under superseded/)")  # fmt: skip
    assert not (results / "superseded").exists() and len(runs) == 3
    # interrupted in its evaluation: the old cell stays whole, its copy is made once
    fail_eval = True
    with pytest.raises(RuntimeError, match="interrupted"):
        harness.run(supersede)
    assert (results / f"{names[0]}.json").read_bytes() == old[names[0]]
    # resumed on the finished new training: the supersede keeps the reason it began with, not "the
    # training kept here is another one" (that training is its own)
    (said,) = harness.run(replace(supersede, dry_run=True)).values()
    assert said.startswith("to supersede (2 of 3 episodes; its training is not on this machine and --grow")
    fail_eval = False
    assert harness.run(supersede) == {names[0]: "superseded"}
    (kept,) = (results / "superseded").iterdir()
    assert kept.read_bytes() == old[names[0]] and kept.name.startswith(f"{names[0]}__")
    new = json.loads((results / f"{names[0]}.json").read_text())
    assert [e["seed"] for e in new["episodes"]] == [100000, 100001, 100002] and new["cell"]["eval_episodes"] == 3
    assert new["supersedes"]["file"] == f"superseded/{kept.name}" and new["supersedes"]["episodes"] == 2
    assert new["supersedes"]["successes"] == 1 and new["supersedes"]["seeds"] == [100000, 100001]
    assert new["supersedes"]["why"] == "its training is not on this machine and --grow_retrain is off"
    assert new["train_curve"][0]["loss"] != json.loads(old[names[0]])["train_curve"][0]["loss"]
    assert harness.run(supersede) == {names[0]: "finished earlier"}
    # the variant of that training: the training here is the new one, not the one it was evaluated from
    variant = replace(supersede, cells=names[1:])
    n_trainings = len(trainings)
    with pytest.raises(FileNotFoundError, match="another one than the cell was evaluated from"):
        harness.run(replace(variant, grow_supersede=False))
    assert (results / f"{names[1]}.json").read_bytes() == old[names[1]]
    (said,) = harness.run(replace(variant, dry_run=True)).values()
    assert said.startswith("to supersede (2 of 3 episodes; the training kept here is another one")
    assert "no retraining can reproduce" not in said  # its own training reproduces: only not kept here
    assert harness.run(variant) == {names[1]: "superseded"} and len(trainings) == n_trainings  # evaluated, not trained
    assert json.loads((results / f"{names[1]}.json").read_text())["train_curve"] == new["train_curve"]
    assert len(list((results / "superseded").iterdir())) == 2
    # the report counts only the new trainings and lists what they replaced
    summary = report.run(report.ReportConfig(results_dir=results, plot=False))
    assert {r["method"]: r["episodes"] for r in summary["rows"]} == {"trajfm": 3, "trajfm@rk4_1": 3}
    assert [(r["cell"], r["now"], r["then"], r["shared_seeds"]) for r in summary["superseded"]] == [
        (names[1], [2, 3], [1, 2], 2), (names[0], [2, 3], [1, 2], 2)]
    text = (results / "report.md").read_text()
    assert "## Superseded cells" in text and f"kept as `superseded/{kept.name}`" in text


def test_the_dry_run_says_whether_a_retraining_here_can_reproduce_a_cell():
    """Training reproduces on one CPU model, not across models: a cell trained (or retrained and
    checked) on this machine's model is expected to reproduce; one of another model is not; one that
    predates recorded CPU models names its processor and leaves it to the checks."""
    here, other = "family 23 model 1 stepping 2 flags 45436f8d", "family 26 model 2 stepping 0 flags 0f1e2d3c"
    cell = {"machine": {"processor": "AMD EPYC", "cpu_id": here}}
    assert harness.retraining_outlook(cell, here) == (
        f"it trained on this CPU model ({here}): a retraining here is expected to reproduce it")
    assert harness.retraining_outlook(cell, other) == (
        f"it trained on {here}, this machine is {other}: retrainings on another CPU model have not reproduced a cell so far")
    assert "this machine is of unknown CPU model" in harness.retraining_outlook(cell, None)
    old = {"machine": {"processor": "AMD EPYC"}}
    assert harness.retraining_outlook(old, here) == (
        "it trained on 'AMD EPYC' before CPU models were recorded: only a retraining's checks can tell")
    # a retraining that passed the checks on this model counts as one more model that gives the weights
    retrained = {**old, "retrainings": [{"machine": {"cpu_id": here}, "checks": ["loss curve: 20 logged lines equal"]}]}
    assert harness.retraining_outlook(retrained, here).startswith(f"it trained on this CPU model ({here})")
    both = {**cell, "retrainings": [{"machine": {"cpu_id": other}}]}
    assert f"it trained on {here} and {other}, this machine is" in harness.retraining_outlook(both, "family 25")


def test_ablation_cells_grow_with_their_own_episode_flag(tmp_path, monkeypatch, caplog):
    """Ablation cells take --ablation_eval_episodes, not --eval_episodes: a 2-episode ablation cell
    is left alone (and told how to grow) by --eval_episodes=5 --grow_eval=true, grows with
    --ablation_eval_episodes=5, is refused as another budget without --grow_eval, and the flag is
    checked like the others."""
    runs = []
    _fake_lerobot(monkeypatch, runs)
    monkeypatch.setitem(harness.GRIDS, "smoke", replace(harness.GRIDS["smoke"], ablations=("no_vel",), ablation_eval_episodes=2))
    results, work = tmp_path / "results", tmp_path / "work"
    name = "drawer-open-v3__no_vel__seed0"
    cfg = harness.ExperimentConfig(grid="smoke", results_dir=results, work_dir=work, cells=[name])
    assert harness.run(cfg) == {name: "ran"} and len(runs) == 2
    assert "--policy.lambda_vel=0" in runs[0]
    saved = (results / f"{name}.json").read_text()
    with caplog.at_level(logging.INFO, logger=harness.logger.name):
        assert harness.run(replace(cfg, eval_episodes=5, grow_eval=True)) == {name: "finished earlier"} and len(runs) == 2
    assert f"{name} is an ablation cell" in caplog.text and "pass --ablation_eval_episodes=5 to grow it" in caplog.text
    with pytest.raises(ValueError, match=r"eval_episodes \(--ablation_eval_episodes\): recorded 2, asked 5.*--grow_eval=true"):
        harness.run(replace(cfg, ablation_eval_episodes=5))
    assert (results / f"{name}.json").read_text() == saved
    grow = replace(cfg, ablation_eval_episodes=5, grow_eval=True)
    assert harness.run(replace(grow, dry_run=True)) == {name: "to grow (2 of 5 episodes; from its checkpoint here)"}
    assert harness.run(grow) == {name: "grew"}
    assert len(runs) == 3 and Path(runs[-1][0]).name == "lerobot-eval" and "--seed=100002" in runs[-1]
    grown = json.loads((results / f"{name}.json").read_text())
    assert [e["seed"] for e in grown["episodes"]] == [100000 + i for i in range(5)]
    assert grown["cell"]["eval_episodes"] == 5 and grown["cell"]["method"] == "no_vel"
    with pytest.raises(ValueError, match="--ablation_eval_episodes must be >= 1"):
        harness.run(harness.ExperimentConfig(grid="fr3_long_horizon_cpu", ablation_eval_episodes=0, dry_run=True))


def test_growing_a_cell_whose_checkpoint_is_gone_retrains_it_and_proves_it_is_the_same(tmp_path, monkeypatch):
    """--grow_retrain=true: a cell whose checkpoint went with another machine is trained again, and
    episodes are added only if the new checkpoint is the cell's own: the same demos, the same loss
    curve, and the same weights (sha256) or, for cells that predate the digest, the same first
    evaluation batch. Any difference is refused with what differs, the cell's JSON untouched."""
    runs = []
    _fake_lerobot(monkeypatch, runs)
    fake = {"weights": b"w0", "loss": "0.5", "reward": 0.0}

    def fake_run(cmd, log, watch=None):  # lerobot-train: weights and a loss line; lerobot-eval as in _fake_lerobot
        args = dict(a[2:].split("=", 1) for a in cmd[1:] if a.startswith("--") and "=" in a)
        out = Path(args["output_dir"])
        log.parent.mkdir(parents=True, exist_ok=True)
        runs.append(cmd)
        if Path(cmd[0]).name == "lerobot-train":
            log.write_text(f"INFO x step:1 smpl:8 loss:{fake['loss']} grdn:1.5\n")
            if watch is not None and (stop := watch(log.read_text())):  # what _run does while it trains
                raise RuntimeError(stop)
            (out / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
            (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").write_bytes(fake["weights"])
            return 2.0
        seeds = range(int(args["seed"]), int(args["seed"]) + int(args["eval.n_episodes"]))
        metrics = {"sum_rewards": [s + fake["reward"] for s in seeds], "max_rewards": [1.0 for _ in seeds],
                   "successes": [s % 2 == 0 for s in seeds]}  # fmt: skip
        out.mkdir(parents=True)
        (out / "eval_info.json").write_text(json.dumps({"per_task": [{"metrics": metrics}], "overall": {}}))
        return 3.0

    monkeypatch.setattr(harness, "_run", fake_run)
    results, work = tmp_path / "results", tmp_path / "work"
    name = "drawer-open-v3__trajfm__seed0"
    cfg = harness.ExperimentConfig(grid="smoke", results_dir=results, work_dir=work, cells=[name])
    assert harness.run(cfg) == {name: "ran"}
    path = results / f"{name}.json"
    first = json.loads(path.read_text())
    assert first["checkpoint_sha256"] == hashlib.sha256(b"w0").hexdigest()[:16]

    def checkpoint_gone():
        shutil.rmtree(work / "train", ignore_errors=True)

    def trainings():
        return sum(Path(c[0]).name == "lerobot-train" for c in runs)

    grow = replace(cfg, eval_episodes=5, grow_eval=True)
    # the cell's own training, but its weights changed since: refused by a plain grow
    (weights,) = (work / "train").rglob("model.safetensors")
    weights.write_bytes(b"w2")
    with pytest.raises(RuntimeError, match=r"has other weights than the cell recorded"):
        harness.run(grow)
    checkpoint_gone()
    with pytest.raises(FileNotFoundError, match="--grow_retrain=true"):
        harness.run(grow)
    with pytest.raises(ValueError, match="with --grow_eval=true"):
        harness.run(replace(cfg, grow_retrain=True))
    retrain = replace(grow, grow_retrain=True)
    saved = path.read_text()
    n = len(runs)
    (said,) = harness.run(replace(retrain, dry_run=True)).values()
    assert said.startswith("to grow (2 of 5 episodes; retrained first, and checked, after its demos are recorded here; "
                           "it trained on this CPU model")  # fmt: skip
    spec = harness.GRIDS["smoke"]
    (harness.data_dir(spec, "drawer-open-v3", work) / harness._clouds_name(spec)).mkdir(parents=True)
    (said,) = harness.run(replace(retrain, dry_run=True)).values()
    assert said.startswith("to grow (2 of 5 episodes; retrained first, and checked; it trained on this CPU model")
    assert len(runs) == n
    # other weights, other loss curve: refused, nothing added; the new training is kept for a rerun elsewhere
    fake["weights"] = b"w1"
    with pytest.raises(RuntimeError, match=rf"{name}: retrained, but its weights' sha256 .* the cell is left as it was"):
        harness.run(retrain)
    assert path.read_text() == saved and (work / "train").is_dir()
    (said,) = harness.run(replace(retrain, dry_run=True)).values()
    assert said.startswith("to grow (2 of 5 episodes; from the retraining kept here, checked again first; ")
    # the kept retraining is never used unchecked, with or without the flag
    with pytest.raises(RuntimeError, match="weights' sha256"):
        harness.run(grow)
    assert path.read_text() == saved
    checkpoint_gone()
    fake["weights"], fake["loss"] = b"w0", "0.51"
    with pytest.raises(RuntimeError, match=r"loss curve differs from the cell's at step 1 .*'loss': 0.5.*'loss': 0.51"):
        harness.run(retrain)
    assert path.read_text() == saved and not list((work / "train").rglob("trajfm_train_done.json"))  # stopped: nothing kept
    # the same training: one retraining, then only the missing episodes (the digest is the check)
    checkpoint_gone()
    fake["loss"] = "0.5"
    n = len(runs)
    assert harness.run(retrain) == {name: "grew"}
    assert [Path(c[0]).name for c in runs[n:]] == ["lerobot-train", "lerobot-eval"] and "--seed=100002" in runs[-1]
    grown = json.loads(path.read_text())
    assert [e["seed"] for e in grown["episodes"]] == [100000 + i for i in range(5)]
    assert grown["episodes"][:2] == first["episodes"] and grown["wall_clock_s"]["train_s"] == first["wall_clock_s"]["train_s"]
    (again,) = grown["retrainings"]
    assert again["checks"] == ["loss curve: 1 logged lines equal", f"weights: sha256 {first['checkpoint_sha256']} equal"]
    assert again["train_s"] == 2.0 and again["train_reused"] is False and "first_batch_eval" not in again
    # a cell that predates the digest: its first evaluation batch (2 episodes, --eval.batch_size=2) is
    # evaluated again and must give the same episodes
    old = {k: v for k, v in grown.items() if k not in ("checkpoint_sha256", "retrainings")}
    path.write_text(json.dumps(old))
    checkpoint_gone()
    fake["reward"] = 1e-9
    with pytest.raises(RuntimeError, match=r"first evaluation batch differs at seed 100000"):
        harness.run(replace(retrain, eval_episodes=6))
    assert json.loads(path.read_text()) == old
    fake["reward"] = 0.0
    n = len(runs)
    assert harness.run(replace(retrain, eval_episodes=6)) == {name: "grew"}  # the kept retraining, reused
    assert [Path(c[0]).name for c in runs[n:]] == ["lerobot-eval", "lerobot-eval"]
    assert "--seed=100000" in runs[n] and "--eval.n_episodes=2" in runs[n] and "--eval.batch_size=2" in runs[n]
    assert "--seed=100005" in runs[n + 1] and "--eval.n_episodes=1" in runs[n + 1]
    grown = json.loads(path.read_text())
    (again,) = grown["retrainings"]
    assert again["checks"] == ["loss curve: 1 logged lines equal", "first evaluation batch: 2 episodes equal"]
    assert again["train_reused"] is True and again["first_batch_eval"]["episodes"] == 2
    assert grown["checkpoint_sha256"] == first["checkpoint_sha256"] and len(grown["episodes"]) == 6
    # demos recorded here with other content than the cell trained on: refused before any training
    grown["data_fingerprint"] = {"demos_rgbd": "a", "demos_pointclouds": "b", "fingerprint_of": "table content"}
    path.write_text(json.dumps(grown))
    monkeypatch.setattr(harness, "table_fingerprint", lambda dataset: "c")
    checkpoint_gone()
    n = trainings()
    with pytest.raises(ValueError, match=r"the demos on this machine .*'c'.* are not the ones it trained on .*'a'"):
        harness.run(replace(retrain, eval_episodes=7))
    assert trainings() == n and json.loads(path.read_text()) == grown
    # a cell that recorded its clouds' channels: the refusal says which channels differ (here colour only)
    cam = "observation.point_cloud.cam"
    grown["data_fingerprint"]["demos_pointclouds_channels"] = {cam: {"xyz": {"sha256": "x"}, "rgb": {"sha256": "r"}}}
    path.write_text(json.dumps(grown))
    monkeypatch.setattr(harness, "cloud_channel_fingerprints", lambda d: {cam: {"xyz": {"sha256": "x"}, "rgb": {"sha256": "s"}}})
    with pytest.raises(ValueError, match=r"\(clouds differ in: observation\.point_cloud\.cam rgb\)"):
        harness.run(replace(retrain, eval_episodes=7))
    assert trainings() == n and json.loads(path.read_text()) == grown


def test_a_watched_command_is_stopped_at_the_first_line_its_watcher_refuses(tmp_path, monkeypatch):
    """_run(watch=...) looks at the complete lines logged so far while the command runs, and stops it
    at the first the watcher refuses: a retraining that differs from its cell does not run to the end."""
    monkeypatch.setattr(harness, "_WATCH_EVERY_S", 0.05)
    script = "import time\nfor i in range(200):\n    print(f'INFO step:{i} loss:0.5', flush=True)\n    time.sleep(0.02)\n"
    seen = []

    def watch(text):
        seen.append(text)
        return "differs at step 5" if "step:5 " in text else None

    log = tmp_path / "log.txt"
    with pytest.raises(RuntimeError, match=r"differs at step 5 \(stopped python.* early; log .*log.txt\)"):
        harness._run([sys.executable, "-c", script], log, watch=watch)
    assert all(t == "" or t.endswith("\n") for t in seen)  # complete lines only
    assert "step:5 " in log.read_text() and "step:199 " not in log.read_text()  # stopped, not run to the end
    # without a refusal it runs to the end, and without a watcher as before
    assert harness._run([sys.executable, "-c", "print('INFO step:1 loss:0.5')"], log, watch=lambda text: None) > 0
    assert harness._run([sys.executable, "-c", "print('ok')"], log) > 0 and log.read_text() == "ok\n"


def test_sim_table_wrapper_passes_the_paper_settings_to_the_harness(tmp_path):
    """examples/reproduce_sim_table.sh is a thin wrapper of the harness: its paper-size flags parse,
    and a dry run lists the grid's 27 cells (3 tasks x 3 methods x 3 seeds) into its own results dir."""
    root = Path(__file__).resolve().parents[1]
    if not (root / ".venv" / "bin" / "lerobot-trajfm-experiment").exists():
        pytest.skip("needs the project's .venv (bash examples/bootstrap.sh)")
    import os
    import subprocess

    out = tmp_path / "results"
    env = {**os.environ, "OUT": str(out)}
    run = subprocess.run(["bash", str(root / "examples" / "reproduce_sim_table.sh"), "--dry_run=true",
                          f"--work_dir={tmp_path / 'work'}"], env=env, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    lines = [line for line in run.stdout.splitlines() if line.endswith(": to do")]
    assert len(lines) == 27 and "assembly-v3__trajfm__seed2: to do" in lines
    assert not out.exists()  # a dry run writes nothing, and no report of nothing
    bad = subprocess.run(["bash", str(root / "examples" / "reproduce_sim_table.sh"), "--dry_run=true"],
                         env={**env, "AUX": "2"}, capture_output=True, text=True, timeout=600)  # fmt: skip
    assert bad.returncode != 0 and "--aux_batch_fraction must lie in (0, 1], got 2.0" in bad.stderr


def test_git_commit_is_dirty_for_changed_code_not_for_the_results_the_harness_writes(tmp_path):
    """A cell run after another one (whose JSON replaced a tracked file) runs clean code; a changed
    source file, or a results dir that is the checkout itself, still makes it "-dirty"."""
    import subprocess

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    results = tmp_path / "docs" / "results" / "grid"
    results.mkdir(parents=True)
    (tmp_path / "code.py").write_text("x = 1\n")
    (results / "cell.json").write_text("{}\n")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "init")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    assert harness.git_commit(results, root=tmp_path) == head
    (results / "cell.json").write_text('{"episodes": []}\n')  # the previous cell's result
    assert harness.git_commit(results, root=tmp_path) == head
    assert harness.git_commit(root=tmp_path) == f"{head}-dirty"  # no results dir: every tracked change
    assert harness.git_commit(tmp_path, root=tmp_path) == f"{head}-dirty"  # results dir = the checkout
    assert harness.git_commit(tmp_path / "elsewhere", root=tmp_path) == f"{head}-dirty"
    (tmp_path / "code.py").write_text("x = 2\n")
    git("checkout", "-q", "--", "docs")
    assert harness.git_commit(results, root=tmp_path) == f"{head}-dirty"  # the code changed
