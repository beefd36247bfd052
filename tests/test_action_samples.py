"""``model.loss.action_samples``: R (tau_A, chunk noise) draws per robot clip, the World run once per clip. Each
objective's action loss must equal the mean of R single-draw losses, its gradients the mean of theirs, and its
World terms must not change."""

from __future__ import annotations

import pytest
import torch

from awam_dist.config import ConfigError
from tests.conftest import random_model, toy_config

R = 3


def _models():
    """The same random weights with one draw per clip and with R draws."""
    one, many = random_model(), random_model(f"model.loss.action_samples={R}")
    many.load_state_dict(one.state_dict())
    return one, many


def _single(noise: dict, r: int) -> dict:
    """The one-draw noise of draw ``r`` of a many-draw noise (draw 0 is the one-draw model's own)."""
    single = {k: v for k, v in noise.items() if not k.endswith("_more")}
    if r:
        single["tau_a"], single["action"] = noise["tau_a_more"][:, r - 1], noise["action_more"][:, r - 1]
    return single


def _grads(model) -> dict:
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def test_extra_draws_come_after_the_single_draws(generator):
    one, many = _models()
    a, b = one.draw_noise(2, torch.Generator().manual_seed(4)), many.draw_noise(2, torch.Generator().manual_seed(4))
    assert set(b) - set(a) == {"tau_a_more", "action_more"}
    assert all(torch.equal(a[k], b[k]) for k in a)  # action_samples does not change the run's other draws
    assert b["tau_a_more"].shape == (2, R - 1) and b["action_more"].shape == (2, R - 1, *a["action"].shape[1:])
    tau, noise = many.action_draws(b)
    assert torch.equal(tau[R:2 * R], torch.cat([b["tau_a"][1:], b["tau_a_more"][1]]))  # clip 1's draws, in a row
    assert torch.equal(noise[R + 2], b["action_more"][1, 1])
    assert torch.equal(many.action_draws(b, sync_with=b["tau_w"])[0], b["tau_w"].repeat_interleave(R))


@pytest.mark.parametrize("kwargs", [
    {"action_path": "joint"},
    {"action_path": "joint", "sync_tau": True},
    {"action_path": "fixed"},
    {"objective": "adaptation"},
    {"objective": "adaptation", "predicted_samples": 1, "predicted_world_steps": 2},
], ids=["joint", "joint-sync", "fixed", "stage2", "stage2-predicted"])
def test_r_draws_average_r_single_draw_losses_and_gradients(generator, kwargs):
    one, many = _models()
    if kwargs.get("objective") == "adaptation":
        for model in (one, many):
            model.world.requires_grad_(False)
            model.codec.requires_grad_(False)
    batch = many.example_batch(2, generator=generator)
    noise = many.draw_noise(2, torch.Generator().manual_seed(7))
    terms = many(batch, noise=noise, lambda_action=1.0, **kwargs)
    terms["loss"].backward()
    grads = _grads(many)

    singles = []
    for r in range(R):
        one.zero_grad(set_to_none=True)
        single = one(batch, noise=_single(noise, r), lambda_action=1.0, **kwargs)
        single["loss_action"].backward()
        singles.append((single, _grads(one)))
    mean_action = sum(s["loss_action"] for s, _ in singles) / R
    torch.testing.assert_close(terms["loss_action"], mean_action, rtol=1e-5, atol=1e-7)
    for name in terms:
        if name.startswith("loss_") and name != "loss_action":  # the World's terms: one World forward, unchanged
            torch.testing.assert_close(terms[name], singles[0][0][name], rtol=1e-6, atol=1e-7)
    one.zero_grad(set_to_none=True)
    world_only = one(batch, noise=_single(noise, 0), lambda_action=0.0, **kwargs)
    if world_only["loss"].requires_grad:
        world_only["loss"].backward()
    world_grads = _grads(one)
    assert grads.keys() == set().union(*(g.keys() for _, g in singles), world_grads.keys())
    for name, grad in grads.items():
        expected = sum(g.get(name, 0) for _, g in singles) / R + world_grads.get(name, 0)
        torch.testing.assert_close(grad, expected, rtol=1e-4, atol=1e-6, msg=name)


def test_action_samples_below_one_is_refused():
    with pytest.raises(ConfigError, match="action_samples"):
        toy_config("model.loss.action_samples=0")
