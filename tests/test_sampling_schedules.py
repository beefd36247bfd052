"""Inference schedules that match training (awam_dist/infer/sampler.py, flow.euler_schedule): the refinement
evaluates its first step at the time its state was noised to, the joint phase runs synchronised timesteps
by default, and the completed World is the predicted World that training makes."""

from __future__ import annotations

import pytest
import torch

from awam_dist.config import SamplerConfig, load_config
from awam_dist.infer.sampler import generate, refine
from awam_dist.model import flow
from tests.conftest import TOY, random_model
from tests.test_infer import inputs


def _record_action_calls(model) -> tuple[list, object]:
    """(calls, hook handle): per Action Expert call, its (noisy chunk, tau_A)."""
    calls = []
    handle = model.action.register_forward_hook(lambda m, args, out: calls.append((args[0].clone(), args[1].clone())))
    return calls, handle


@pytest.mark.parametrize("shift", [1.0, 3.0])
def test_refinement_evaluates_its_first_step_at_the_strength_it_noised_to(shift):
    model = random_model().eval()
    x = inputs(model)
    cfg = SamplerConfig(action_shift=shift, refine_strength=0.25, refine_steps=4)
    action = torch.randn(2, 12, 7, generator=torch.Generator().manual_seed(3))
    calls, handle = _record_action_calls(model)
    with torch.no_grad():
        refine(model, {k: torch.randn(2, *model.shapes()[k]) for k in model.world.streams}, x["history"], x["text"],
               x["text_mask"], x["state"], action, cfg, torch.Generator().manual_seed(5))
    handle.remove()
    noise = torch.randn(action.shape, generator=torch.Generator().manual_seed(5))
    first_state, first_tau = calls[0]
    torch.testing.assert_close(first_state, flow.interpolate(action, noise, torch.full((2,), 0.25)))
    assert first_tau.tolist() == [0.25, 0.25]  # today's shift 3 said shift_tau(0.25) = 0.5
    taus = [float(tau[0]) for _, tau in calls]
    assert len(taus) == 4 and all(a > b for a, b in zip(taus, taus[1:]))
    expected = flow.shift_tau(torch.linspace(float(flow.unshift_tau(torch.tensor(0.25), shift)), 0, 5), shift)
    assert taus == pytest.approx(expected[:4].tolist(), abs=1e-6)


@pytest.mark.parametrize("shift", [1.0, 3.0, 5.0])
def test_every_schedule_starts_where_it_is_told(shift):
    for start in (1.0, 0.6, 0.25):
        taus = flow.euler_schedule(8, shift, start)
        assert float(taus[0]) == pytest.approx(start, abs=1e-7) and float(taus[-1]) == 0.0
    torch.testing.assert_close(flow.unshift_tau(flow.shift_tau(torch.tensor([0.1, 0.5, 0.9]), shift), shift),
                               torch.tensor([0.1, 0.5, 0.9]))


def _joint_times(model, cfg: SamplerConfig) -> list[tuple[float, float]]:
    """(tau_W, tau_A) of every joint forward of one generation."""
    seen = []
    original = model.velocities

    def velocities(world, tau_w, *args, **kwargs):
        seen.append((float(tau_w[0]), float(kwargs["tau_a"][0])))
        return original(world, tau_w, *args, **kwargs)

    model.velocities = velocities
    try:
        generate(model, **inputs(model), cfg=cfg, generator=torch.Generator().manual_seed(0))
    finally:
        del model.velocities
    return seen


def test_inference_runs_the_synchronised_timesteps_that_training_emphasises():
    model = random_model().eval()
    default = SamplerConfig()
    assert default.timesteps == "shared" and load_config(TOY).sampler == default
    shared = _joint_times(model, SamplerConfig(world_steps=5, refine_steps=0))
    assert len(shared) == 5 and all(w == a for w, a in shared)  # tau_A = tau_W at every joint step
    assert [w for w, _ in shared] == pytest.approx(flow.euler_schedule(5, 5.0)[:5].tolist())
    separate = _joint_times(model, SamplerConfig(world_steps=5, action_steps=5, timesteps="separate",
                                                 refine_steps=0))
    assert [a for _, a in separate] == pytest.approx(flow.euler_schedule(5, 1.0)[:5].tolist())
    assert sum(w != pytest.approx(a) for w, a in separate) == 4  # only tau = 1 coincides


def test_the_completed_world_is_the_predicted_world_that_training_makes():
    """generate's World equals predict_world (the function training's predicted Worlds come from) on the same
    noise at the same schedule, and predict_world's default schedule is inference's."""
    model = random_model().eval()
    x = inputs(model)
    cfg = SamplerConfig(world_steps=6, refine_steps=0)
    out = generate(model, **x, cfg=cfg, generator=torch.Generator().manual_seed(11))
    g = torch.Generator().manual_seed(11)
    prior = {name: torch.randn(2, *model.shapes()[name], generator=g) for name in model.world.streams}
    predicted = model.predict_world(x["history"], x["text"], x["text_mask"], prior, cfg.world_steps, cfg.world_shift)
    for name in model.world.streams:
        torch.testing.assert_close(out.world[name], predicted[name], atol=1e-5, rtol=1e-5)
    default = model.predict_world(x["history"], x["text"], x["text_mask"], prior)
    full = generate(model, **x, cfg=SamplerConfig(refine_steps=0), generator=torch.Generator().manual_seed(11))
    for name in model.world.streams:
        torch.testing.assert_close(full.world[name], default[name], atol=1e-5, rtol=1e-5)
