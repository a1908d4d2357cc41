"""Checkpoint compatibility (issue 9, item 4): a checkpoint written by release 0.1.0 keeps loading.

tests/data/frozen_0.1.0 was written by 0.1.0's code (tests/data/make_frozen_checkpoint.py says
how). Its config.json lacks every field added since, its model.safetensors lacks every buffer
added since (the training-RNG state): both must take their defaults, and the policy must give
the actions it gave then.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import lerobot_trajfm  # noqa: F401
from lerobot_trajfm import TrajFMConfig
from lerobot_trajfm.policy.modeling_trajfm import TrajFMPolicy

FROZEN = Path(__file__).parent / "data" / "frozen_0.1.0"
# The network's actions match the reference up to float32 rounding: the reference was computed on
# another CPU (an Intel Xeon VM), and convolution and matmul kernels round differently on other CPUs
# (an AMD EPYC with AVX2: 1.2e-7 apart). Loading the wrong weights or defaults moves them by orders of magnitude more
# (checked against a freshly initialised policy below). The processors' elementwise arithmetic stays exact.
NETWORK_TOL = {"rtol": 1e-5, "atol": 1e-5}


def reference() -> dict[str, torch.Tensor]:
    return load_file(FROZEN / "reference.safetensors")


def act(policy: TrajFMPolicy, ref: dict) -> torch.Tensor:
    obs = {k.removeprefix("processed."): v for k, v in ref.items() if k.startswith("processed.")}
    return policy.predict_action_chunk(obs, noise=ref["noise"])


def test_frozen_checkpoint_is_small_and_from_0_1_0():
    assert sum(p.stat().st_size for p in FROZEN.iterdir()) < 400_000
    assert "train_step" not in load_file(FROZEN / "model.safetensors")  # written before the RNG buffers


def test_0_1_0_checkpoint_loads_and_gives_the_same_actions():
    ref = reference()
    policy = TrajFMPolicy.from_pretrained(FROZEN).eval()
    assert int(policy.ema.n_averaged) == 2
    assert int(policy.train_step) == 2  # the step count is recovered from the EMA's counter
    torch.testing.assert_close(act(policy, ref), ref["actions"], **NETWORK_TOL)
    torch.manual_seed(0)
    untrained = TrajFMPolicy(TrajFMConfig.from_pretrained(FROZEN)).eval()
    assert (act(untrained, ref) - ref["actions"]).abs().max() > 100 * NETWORK_TOL["atol"]  # the tolerance can fail


def test_0_1_0_processors_load_and_give_the_same_inputs_and_actions():
    from lerobot.policies.factory import make_pre_post_processors

    ref = reference()
    config = TrajFMConfig.from_pretrained(FROZEN)
    pre, post = make_pre_post_processors(config, pretrained_path=str(FROZEN))
    raw = {k.removeprefix("raw."): v for k, v in ref.items() if k.startswith("raw.")}
    processed = pre(dict(raw))
    for key in raw:
        torch.testing.assert_close(processed[key], ref[f"processed.{key}"], rtol=0, atol=0)
    torch.testing.assert_close(post(ref["actions"]), ref["unnormalized"], rtol=0, atol=0)


def _edited_copy(tmp_path: Path, edit) -> Path:
    copy = tmp_path / "ckpt"
    shutil.copytree(FROZEN, copy)
    config = json.loads((copy / "config.json").read_text())
    edit(config)
    (copy / "config.json").write_text(json.dumps(config))
    return copy


def test_a_field_missing_from_an_old_config_takes_its_default(tmp_path):
    """What a newer release sees: its new field (here: any field, removed) is absent from config.json."""
    assert "compile" not in json.loads((FROZEN / "config.json").read_text())  # added after 0.1.0
    copy = _edited_copy(tmp_path, lambda c: [c.pop("aux_batch_fraction"), c.pop("ema_min_decay")])
    policy = TrajFMPolicy.from_pretrained(copy).eval()
    defaults = TrajFMConfig()
    assert policy.config.compile is defaults.compile and policy.config.aux_batch_fraction == defaults.aux_batch_fraction
    assert policy.config.ema_min_decay == defaults.ema_min_decay
    ref = reference()
    torch.testing.assert_close(act(policy, ref), ref["actions"], **NETWORK_TOL)


def test_an_unknown_field_in_config_is_an_error_naming_it(tmp_path):
    """A checkpoint of a newer release with a field this version does not know: refused, by name."""
    copy = _edited_copy(tmp_path, lambda c: c.update(some_future_field=3))
    with pytest.raises(Exception, match="some_future_field"):
        TrajFMPolicy.from_pretrained(copy)


def test_an_invalid_value_in_config_is_an_error_naming_the_field(tmp_path):
    """draccus wraps the config's ValueError in its ParsingError; the ValueError names the field."""
    copy = _edited_copy(tmp_path, lambda c: c.update(objective="flow"))
    with pytest.raises(Exception) as info:
        TrajFMPolicy.from_pretrained(copy)
    causes, error = [], info.value
    while error is not None:
        causes.append(error)
        error = error.__cause__
    assert any(isinstance(e, ValueError) and "policy.objective" in str(e) for e in causes), causes


def test_weights_of_another_size_are_an_error_not_random_weights(tmp_path):
    copy = _edited_copy(tmp_path, lambda c: c.update(down_dims=[16, 32]))
    with pytest.raises(RuntimeError, match="does not match the trajfm configuration"):
        TrajFMPolicy.from_pretrained(copy)
