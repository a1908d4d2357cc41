"""--policy.compile=true: the same losses and actions as eager, same checkpoint layout."""

from __future__ import annotations

import torch
from conftest import random_batch, tiny_config

from lerobot_trajfm import TrajFMPolicy


def test_compiled_and_eager_give_the_same_loss_and_actions(objective="trajfm"):
    # A tiny model and batch: inductor compiles each batched call size once (a few per objective).
    config = tiny_config(objective=objective, num_inference_steps=2, aux_batch_fraction=0.5)
    torch.manual_seed(0)
    eager = TrajFMPolicy(config)
    compiled = TrajFMPolicy(tiny_config(objective=objective, num_inference_steps=2, aux_batch_fraction=0.5, compile=True))
    compiled.load_state_dict(eager.state_dict())  # parameter names are unchanged by compile
    assert list(compiled.state_dict()) == list(eager.state_dict())
    batch = random_batch(config, batch=4)

    torch.manual_seed(1)
    loss_e, terms_e = eager.forward(batch)
    torch.manual_seed(1)
    loss_c, terms_c = compiled.forward(batch)
    torch.testing.assert_close(loss_c, loss_e, rtol=1e-4, atol=1e-5)
    assert terms_c.keys() == terms_e.keys()
    loss_e.backward()
    loss_c.backward()
    for (name, p_e), p_c in zip(eager.named_parameters(), compiled.parameters(), strict=True):
        if p_e.grad is not None:
            torch.testing.assert_close(p_c.grad, p_e.grad, rtol=1e-3, atol=1e-5, msg=name)

    observation = {k: v[:, -1] for k, v in batch.items() if k.startswith("observation.")}
    noise = torch.randn(4, config.horizon, config.output_features["action"].shape[0])
    eager.eval(), compiled.eval()
    torch.testing.assert_close(
        compiled.predict_action_chunk(observation, noise=noise),
        eager.predict_action_chunk(observation, noise=noise),
        rtol=1e-4,
        atol=1e-4,
    )
