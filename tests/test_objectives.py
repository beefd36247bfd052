"""The training objectives beyond the joint flow loss: codec calibration, the predicted World, the fixed-World
path on a predicted World, and Stage II adaptation on a frozen World."""

from __future__ import annotations

import pytest
import torch

from awam_dist.model import flow
from tests.conftest import random_model


def _grad_parts(model) -> set[str]:
    return {name.split(".")[0] for name, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}


def test_calibration_trains_the_codec_alone(generator):
    model = random_model()
    calls = []
    model.world.register_forward_hook(lambda *_: calls.append("world"))
    batch = model.example_batch(2, generator=generator)
    terms = model(batch, objective="calibration")
    terms["loss"].backward()
    assert set(terms) == {"loss", "loss_rec", "rec_zero", "afd_latent_rms"} and calls == []
    # the latent's deviation from the empty field's code (the target, at scale 1 until measured): the scale the trainer stores
    deviation = model.codec.encode(batch["afd"]) - model.codec.encode(torch.zeros_like(batch["afd"][:1]))
    torch.testing.assert_close(terms["afd_latent_rms"], deviation.pow(2).mean().sqrt())
    assert _grad_parts(model) == {"codec"}
    assert torch.allclose(terms["rec_zero"], (batch["afd"].float() ** 2).mean()) and terms["rec_zero"] > 0
    empty = {**batch, "afd": torch.zeros_like(batch["afd"])}
    assert model(empty, objective="calibration")["rec_zero"] == 0  # an empty field: an all-zero output is exact


def test_predicted_world_integrates_the_world_expert_without_gradient(generator):
    model = random_model()
    batch = model.example_batch(2, generator=generator)
    history = batch["rgb"][:, :, :2]
    noise = model.draw_noise(2, torch.Generator().manual_seed(3))
    prior = {k: noise[f"prior_{k}"] for k in model.world.streams}
    calls = []
    model.world.register_forward_hook(lambda *_: calls.append(1))
    world = model.predict_world(history, batch["text"], batch["text_mask"], prior, steps=3)
    assert len(calls) == 3 and sorted(world) == sorted(model.world.streams)
    assert all(not v.requires_grad and v.shape == prior[k].shape for k, v in world.items())
    # one Euler step from pure noise is the noise minus the velocity at tau = 1
    one = model.predict_world(history, batch["text"], batch["text_mask"], prior, steps=1)
    velocity, _ = model.world(prior, torch.ones(2), history, batch["text"], batch["text_mask"], keep_kv=False)
    torch.testing.assert_close(one["rgb"], prior["rgb"] - velocity["rgb"].detach())
    again = model.predict_world(history, batch["text"], batch["text_mask"], prior, steps=3)
    assert all(torch.equal(world[k], again[k]) for k in world)


def test_fixed_path_on_a_predicted_world_keeps_the_action_loss_out_of_the_world(generator):
    model = random_model()
    batch = model.example_batch(2, generator=generator)
    noise = model.draw_noise(2, torch.Generator().manual_seed(5))
    terms = model(batch, noise=noise, action_path="fixed", condition="predicted", predicted_world_steps=2,
                  lambda_action=1.0)
    assert "predicted_world_s" in terms and terms["predicted_world_s"] > 0
    model.zero_grad(set_to_none=True)
    terms["loss_action"].backward()
    assert _grad_parts(model) == {"action"}  # the condition World is detached
    clean = model(batch, noise=noise, action_path="fixed", condition="clean")
    assert "predicted_world_s" not in clean and not torch.equal(clean["loss_action"], terms["loss_action"])


def test_adaptation_trains_only_the_action_expert_and_splits_by_sample(generator):
    model = random_model()
    for part in (model.world, model.codec):
        part.requires_grad_(False)
    batch = model.example_batch(4, generator=generator)
    noise = model.draw_noise(4, torch.Generator().manual_seed(9))
    terms = model(batch, objective="adaptation", noise=noise, predicted_samples=1, predicted_world_steps=2)
    assert set(terms) == {"loss", "loss_action", "predicted_world_s", "predicted_world_samples"}
    assert terms["predicted_world_samples"] == 1  # the World is predicted for the sample that reads it only
    terms["loss"].backward()
    assert _grad_parts(model) == {"action"}

    # The last sample read the predicted World at tau = 0; the others their noisy clean World at tau_W:
    # so the first three samples' actions do not depend on the predicted World, the last one's does.
    seen = []
    hook = model.world.register_forward_hook(lambda m, args, out: seen.append(args[1].clone()))
    model(batch, objective="adaptation", noise=noise, predicted_samples=1, predicted_world_steps=2)
    hook.remove()
    tau_last_call = seen[-1]
    assert torch.equal(tau_last_call[:3], noise["tau_w"][:3]) and tau_last_call[3] == 0

    without_labels = {k: v for k, v in batch.items() if k not in ("afd", "heat")}
    filled = model(without_labels, objective="adaptation", noise=noise, predicted_samples=0, predicted_world_steps=2,
                   fill_affordance=True)
    assert torch.isfinite(filled["loss"]) and filled["predicted_world_samples"] == 4  # every sample's labels
    with pytest.raises(ValueError, match="fill_affordance"):
        model(without_labels, objective="adaptation", noise=noise, predicted_world_steps=2)


def test_adaptation_without_predicted_samples_matches_the_joint_action_loss_on_a_frozen_world(generator):
    """With no predicted samples, Stage II's action loss is the joint path's, read through detached features."""
    model = random_model()
    batch = model.example_batch(3, generator=generator)
    noise = model.draw_noise(3, torch.Generator().manual_seed(2))
    stage2 = model(batch, objective="adaptation", noise=noise, lambda_action=1.0)
    joint = model(batch, noise=noise, action_path="joint", lambda_action=1.0)
    torch.testing.assert_close(stage2["loss_action"], joint["loss_action"], rtol=1e-5, atol=1e-6)


def test_stage2_encodes_the_afd_targets_without_the_codec_decoder(generator):
    model = random_model()
    model.requires_grad_(False)
    batch = model.example_batch(2, generator=generator)
    noise = model.draw_noise(2, torch.Generator().manual_seed(6))
    decoded = []
    model.codec.decoder.register_forward_hook(lambda *_: decoded.append(1))
    model(batch, objective="adaptation", noise=noise)
    assert decoded == []  # Stage II throws the reconstruction away: it is not computed
    latent, rec = model.codec(batch["afd"], reconstruct=False)
    full = model.codec(batch["afd"])
    assert rec is None and torch.equal(latent, full[0]) and decoded == [1]


def test_stage2_trains_the_action_times_that_inference_evaluates(generator):
    """``refinement``: noisy-World samples take tau_A = tau_W, predicted-World ones the refinement's range."""
    model = random_model("model.loss.tau_shift=5.0", "model.loss.action_samples=2")
    model.requires_grad_(False)
    batch = model.example_batch(4, generator=generator)
    noise = model.draw_noise(4, torch.Generator().manual_seed(4))
    seen, original = [], model.action_velocity
    model.action_velocity = lambda reads, noisy, tau, *rest: seen.append(tau) or original(reads, noisy, tau, *rest)
    drawn = model(batch, objective="adaptation", noise=noise, predicted_samples=1, predicted_world_steps=2)
    matched = model(batch, objective="adaptation", noise=noise, predicted_samples=1, predicted_world_steps=2,
                    refinement=(0.25, 1.0))
    independent, inference = seen
    torch.testing.assert_close(independent, model.action_draws(noise)[0])
    torch.testing.assert_close(inference[:6], noise["tau_w"][:3].repeat_interleave(2))  # the joint phase's grid
    uniform = flow.unshift_tau(independent[6:], 5.0)
    torch.testing.assert_close(inference[6:], 0.25 * uniform)  # the refinement's (0, 0.25] at shift 1
    assert not torch.equal(drawn["loss_action"], matched["loss_action"])

    # over many draws the predicted-World times spread over the refinement's range as its schedule does
    tau_a = flow.sample_tau(20000, 5.0, torch.Generator().manual_seed(0))
    tau_w = torch.full((10000,), 0.5)
    times = model._inference_action_times(tau_a, tau_w, 0, 0.25, 1.0)
    assert float(times.max()) <= 0.25 and abs(float(times.mean()) - 0.125) < 0.003
    shifted = model._inference_action_times(tau_a, tau_w, 0, 0.25, 3.0)  # at shift 3: the schedule's own times
    schedule = flow.euler_schedule(1000, 3.0, 0.25)[:-1]
    assert float(shifted.max()) <= 0.25 and abs(float(shifted.mean()) - float(schedule.mean())) < 0.003
    assert float(model._inference_action_times(tau_a, tau_w, 10000, 0.25, 1.0).sub(0.5).abs().max()) == 0
    pipeline = random_model("model.loss.tau_shift=5.0", "model.loss.action_samples=2",
                            "model.streams.independent_pipeline=true")
    assert torch.equal(pipeline._inference_action_times(tau_a, tau_w, 10000, 0.25, 1.0), tau_a)  # completed Worlds


def _record_predictions(model) -> list[tuple[int, float]]:
    """(steps, shift) of every predict_world call from now on."""
    calls, original = [], model.predict_world

    def predict_world(history, text, text_mask, prior, steps=None, shift=None):
        calls.append((steps, shift))
        return original(history, text, text_mask, prior, steps, shift)

    model.predict_world = predict_world
    return calls


def test_training_predicts_worlds_with_the_inference_world_schedule_by_default(generator):
    from awam_dist.config import SamplerConfig

    model = random_model()
    batch = model.example_batch(2, generator=generator)
    noise = model.draw_noise(2, torch.Generator().manual_seed(5))
    calls = _record_predictions(model)
    model(batch, noise=noise, action_path="fixed", condition="predicted")
    model(batch, objective="adaptation", noise=noise, predicted_samples=1)
    inference = SamplerConfig()
    assert calls == [(inference.world_steps, inference.world_shift)] * 2 == [(35, 5.0)] * 2


def test_the_independent_pipeline_in_stage2_reads_completed_worlds_only(generator):
    model = random_model("model.streams.independent_pipeline=true")
    model.requires_grad_(False)
    batch = model.example_batch(4, generator=generator)
    noise = model.draw_noise(4, torch.Generator().manual_seed(9))
    assert bool((noise["tau_w"] > 0.05).all())
    seen = []
    hook = model.world.register_forward_hook(lambda m, args, out: seen.append(args[1].clone()))
    model(batch, objective="adaptation", noise=noise, predicted_samples=1, predicted_world_steps=2)
    hook.remove()
    assert torch.equal(seen[-1], torch.zeros(4))  # the clean World and the predicted one, both at tau = 0
    terms = model(batch, objective="adaptation", noise=noise, predicted_samples=0)
    world = {"rgb": batch["rgb"][:, :, 2:], "afd": model.codec(batch["afd"])[0], "heat": batch["heat"]}
    fixed = model.action_velocity_fixed_world(world, batch["rgb"][:, :, :2], batch["text"], batch["text_mask"],
                                              flow.interpolate(batch["action"], noise["action"], noise["tau_a"]),
                                              noise["tau_a"], batch["state"])
    expected = flow.flow_loss(fixed, flow.velocity_target(batch["action"], noise["action"]))
    torch.testing.assert_close(terms["loss_action"], expected, rtol=1e-5, atol=1e-6)


def test_stage2_without_predicted_samples_on_labelled_data_predicts_no_world(generator):
    from awam_dist.config import load_config
    from awam_dist.train import schedule as S
    from awam_dist.train.step import loss_kwargs
    from tests.launch import REPO

    cfg = load_config([REPO / "configs" / "stage2_toy.yaml", REPO / "configs" / "ablations" /
                       "no_predicted_world_stage2.yaml"])
    plan = S.micro_plan(cfg.schedule, S.step_plan(cfg.schedule, 0), 0, 0, 0, "robot", 2, 2)
    assert plan.predicted_samples == 0
    model = random_model()
    model.requires_grad_(False)
    batch = model.example_batch(2, generator=generator)
    noise = model.draw_noise(2, torch.Generator().manual_seed(1))
    calls = _record_predictions(model)
    world_calls = []
    model.world.register_forward_hook(lambda *_: world_calls.append(1))
    terms = model(batch, noise=noise, **loss_kwargs(plan, cfg))
    assert calls == [] and len(world_calls) == 1 and "predicted_world_s" not in terms  # one frozen-World read
