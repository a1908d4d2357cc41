"""The train/inference-gap toy: trains both objectives and measures what it says it measures."""

from __future__ import annotations

import json

import pytest
import torch

from lerobot_trajfm.policy.configuration_trajfm import TrajFMConfig
from lerobot_trajfm.scripts import toy_integration_error as toy


def test_toy_objectives_are_the_papers_terms():
    g = torch.Generator().manual_seed(0)
    x1 = torch.randn(8, 1, 2, generator=g)
    x0 = torch.randn(8, 1, 2, generator=g)
    c = TrajFMConfig()
    assert set(toy.toy_objectives(x0, x1, "consistency_fm", c, g)[0]) == {"loss_cfm"}
    terms, weights = toy.toy_objectives(x0, x1, "trajfm", c, g)
    assert set(terms) == {"loss_cfm", "loss_rect", "loss_multistep", "loss_vel", "loss_action"}
    assert weights == c.loss_weights


@pytest.mark.parametrize("conditional", [True, False])
def test_toy_run_writes_json_and_png_and_errors_shrink_with_steps(tmp_path, conditional):
    cfg = toy.ToyConfig(output_dir=tmp_path, seeds=[0], train_steps=20, steps=[1, 4, 16], reference_steps=64,
                        eval_samples=100, conditional=conditional)  # fmt: skip
    result = toy.run(cfg)
    saved = json.loads((tmp_path / "toy_integration_error.json").read_text())
    assert saved["runs"].keys() == {"consistency_fm", "trajfm"}
    assert (tmp_path / "toy_integration_error.png").stat().st_size > 5000
    for objective in toy.OBJECTIVES:
        errors = result["runs"][objective][0]["errors"]
        for method, nfe_per_step in (("euler", 1), ("rk4", 4)):
            rows = errors[method]
            assert [r["nfe"] for r in rows] == [n * nfe_per_step for n in cfg.steps]
            assert rows[-1]["integration_error"] < rows[0]["integration_error"]  # the solver converges to its reference
