"""The model's forward modes, objective, ablation switches, codec, flow and sizes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from awam_dist.config import ConfigError, load_config
from awam_dist.model import AffordanceWAM, flow
from awam_dist.model.action import frame_time
from awam_dist.model.joint import action_attention, world_attention
from awam_dist.model.wan import embed_time, merge_heads, rope_angles, rope_head_split
from tests.conftest import CONFIGS, random_model, toy_config

WAN_TI2V_5B_PARAMETERS = 4_999_787_712


def _count_calls(module):
    calls = []
    module.register_forward_hook(lambda *_: calls.append(1))
    return calls


def _world_grads(model, loss):
    model.zero_grad(set_to_none=True)
    loss.backward()
    return [p.grad for p in model.world.parameters() if p.grad is not None and p.grad.abs().sum() > 0]


def test_velocity_shapes(generator):
    model = random_model()
    inputs = model.example_inputs(3, generator)
    out = model.velocities(**inputs)
    for stream, x in inputs["world"].items():
        assert out[stream].shape == x.shape
    assert out["action"].shape == (3, 12, 7)


def test_human_batch_never_calls_the_action_expert(generator):
    model = random_model()
    calls = _count_calls(model.action)
    terms = model.loss(model.example_batch(2, robot=False, generator=generator), generator)
    assert not calls and "loss_action" not in terms
    terms = model.loss(model.example_batch(2, generator=generator), generator)
    assert calls and "loss_action" in terms


def test_total_is_the_weighted_sum(generator):
    model = random_model("model.loss.afd=0.3")
    t = model.loss(model.example_batch(2, generator=generator), generator, lambda_action=0.4)
    expected = t["loss_rgb"] + 0.3 * t["loss_afd"] + 0.5 * t["loss_heat"] + 0.1 * t["loss_rec"] + 0.4 * t["loss_action"]
    torch.testing.assert_close(t["loss"], expected)


def test_joint_path_trains_the_world_through_the_action_loss(generator):
    model = random_model()
    t = model.loss(model.example_batch(2, generator=generator), generator, action_path="joint")
    assert _world_grads(model, t["loss_action"])


@pytest.mark.parametrize("detach", [True, False])
def test_fixed_world_path(generator, detach):
    model = random_model()
    calls = _count_calls(model.world)
    batch = model.example_batch(2, generator=generator)
    t = model.loss(batch, generator, action_path="fixed", detach_fixed_world=detach)
    assert len(calls) == 2  # the noisy World for L_W and the completed World at tau = 0
    assert bool(_world_grads(model, t["loss_action"])) is (not detach)


def test_fixed_world_reads_a_world_at_tau_zero(generator):
    model = random_model()
    inputs = model.example_inputs(2, generator)
    fixed = model.action_velocity_fixed_world(inputs["world"], inputs["history"], inputs["text"], None,
                                              inputs["action"], inputs["tau_a"], inputs["state"])
    joint = model.velocities(**{**inputs, "tau_w": torch.zeros(2), "text_mask": None})["action"]
    torch.testing.assert_close(fixed, joint, atol=1e-6, rtol=0)


@pytest.mark.parametrize("sync", [True, False])
def test_sync_tau_uses_the_world_time(generator, monkeypatch, sync):
    model = random_model()
    taus = {}
    real = flow.interpolate

    def recording(y0, noise, tau):
        taus["action" if y0.dim() == 3 else "world"] = tau
        return real(y0, noise, tau)

    monkeypatch.setattr(flow, "interpolate", recording)
    model.loss(model.example_batch(2, generator=generator), generator, sync_tau=sync)
    assert torch.equal(taus["action"], taus["world"]) is sync


def _trains(model, generator):
    terms = model.loss(model.example_batch(2, generator=generator), generator)
    terms["loss"].backward()
    assert torch.isfinite(terms["loss"])
    return terms


def test_ablation_no_affordance(generator):
    model = random_model("model.streams.afd=false", "model.streams.heat=false")
    assert model.world.streams == ["rgb"] and model.codec is None
    assert not any(n.startswith(("world.afd_", "world.heat_")) for n, _ in model.named_parameters())
    assert set(_trains(model, generator)) == {"loss", "loss_rgb", "loss_action"}


def test_ablation_no_heat(generator):
    model = random_model("model.streams.heat=false")
    assert model.world.streams == ["rgb", "afd"]
    assert set(_trains(model, generator)) == {"loss", "loss_rgb", "loss_afd", "loss_rec", "loss_action"}


def test_ablation_heat_to_action_reads_heat_keys(generator):
    model = random_model("model.streams.heat_to_action=true")
    inputs = model.example_inputs(2, generator)
    _, kv = model.world(inputs["world"], inputs["tau_w"], inputs["history"], inputs["text"], None)
    assert model.action_reads(kv)[0][0].shape[2] == model.world.num_tokens
    default = random_model()
    assert default.action_reads(kv)[0][0].shape[2] == default.world.layout.action_keys < model.world.num_tokens
    _trains(model, generator)


def test_ablation_late_fusion_reads_the_last_world_layer(generator):
    model = random_model("model.streams.late_fusion=true", "model.action.num_layers=3")
    inputs = model.example_inputs(2, generator)
    _, kv = model.world(inputs["world"], inputs["tau_w"], inputs["history"], inputs["text"], None)
    reads = model.action_reads(kv)  # one fusion point: the last Action block reads the last World layer
    assert len(reads) == 3 and reads[:2] == [None, None]
    assert torch.equal(reads[-1][0], kv[-1][0][:, :, :reads[-1][0].shape[2]])
    _trains(model, generator)


def test_ablation_independent_pipeline_keeps_the_world_out_of_the_action_loss(generator):
    model = random_model("model.streams.independent_pipeline=true")
    batch = model.example_batch(2, generator=generator)
    t = model.loss(batch, generator, action_path="joint")
    assert not _world_grads(model, t["loss_action"])
    inputs = model.example_inputs(2, generator)
    assert not _world_grads(model, model.velocities(**inputs)["action"].square().mean())


def test_without_action_expert(generator):
    model = random_model("model.action.enabled=false")
    assert model.action is None and not any(n.startswith("action.") for n, _ in model.named_parameters())
    assert "loss_action" not in _trains(model, generator)


def test_parameter_names_start_with_the_submodules():
    prefixes = {n.split(".")[0] for n, _ in random_model().named_parameters()}
    assert prefixes == {"world", "action", "codec"}


def test_codec_round_trip_and_training():
    torch.manual_seed(0)
    cfg = toy_config().model
    codec = AffordanceWAM(cfg).codec
    fields = torch.zeros(2, 12, cfg.image_height, cfg.image_width)
    fields[:, :, 20:40, 10:30] = 1.0
    latent = codec.encode(fields)
    assert latent.shape == (2, cfg.codec.latent_channels, 3, cfg.latent_height, cfg.latent_width)
    plain = AffordanceWAM(toy_config("model.codec.centre_and_scale=false").model).codec
    plain.load_state_dict(codec.state_dict())  # the RMS-normalised latent, before centring: unit RMS per position
    normalised = plain.encode(fields)
    torch.testing.assert_close(normalised.pow(2).mean(1), torch.ones_like(normalised[:, 0]), atol=1e-4, rtol=0)
    decoded = codec.decode(latent)
    assert decoded.shape == fields.shape and 0 <= decoded.min() and decoded.max() <= 1
    opt = torch.optim.Adam(codec.parameters(), lr=3e-3)
    first = codec(fields)[1].item()
    for _ in range(40):
        opt.zero_grad()
        loss = codec(fields)[1]
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first


def test_toy_model_learns(generator):
    torch.manual_seed(0)
    model = AffordanceWAM(toy_config().model)
    batch = model.example_batch(2, generator=generator)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for step in range(25):
        terms = model.loss(batch, torch.Generator().manual_seed(step % 5))
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
        losses.append(terms["loss"].item())
    assert sum(losses[-5:]) < 0.8 * sum(losses[:5])


def test_flow_matching_pieces():
    y0, eps = torch.randn(3, 4), torch.randn(3, 4)
    torch.testing.assert_close(flow.interpolate(y0, eps, torch.zeros(3)), y0)
    torch.testing.assert_close(flow.interpolate(y0, eps, torch.ones(3)), eps)
    tau = torch.linspace(0, 1, 11)
    shifted = flow.shift_tau(tau, 3.0)
    assert shifted[0] == 0 and shifted[-1] == 1 and (shifted >= tau).all() and (shifted.diff() > 0).all()
    sched = flow.euler_schedule(8, shift=5.0)
    assert sched[0] == 1 and sched[-1] == 0 and (sched.diff() < 0).all()
    # On the straight path the exact velocity is constant, so Euler recovers y0 from eps.
    v = flow.velocity_target(y0, eps)
    torch.testing.assert_close(flow.euler_integrate(lambda y, t: v, eps, steps=7, shift=3.0), y0)
    # Refinement from strength 0.25 starts from the re-noised point and also lands on y0.
    start = flow.interpolate(y0, eps, torch.full((3,), 0.25))
    torch.testing.assert_close(flow.euler_integrate(lambda y, t: v, start, steps=8, start=0.25), y0)
    assert flow.flow_loss(v, v) == 0


def test_action_rope_times_follow_the_future_frames():
    assert frame_time(torch.tensor(6.5), 4) == 2.0  # the centre of frames 5-8 is latent slot 2
    model = random_model()
    pos = model.action.positions("cpu")
    assert pos.shape == (13, 3) and (pos[:, 1:] == 0.5).all() and (pos[:, 0].diff() > 0).all()  # 2 x 2 grid centre
    assert pos[1, 0] == frame_time(torch.tensor(5.0), 4)


def test_action_tokens_sit_where_no_image_region_is_favoured():
    """At the grid centre the spatial offsets to the World patches are symmetric under both reflections of the
    grid, so the RoPE score of an action query against a patch's content does not depend on which corner the patch
    is in (the earlier (-1, -1) was the top-left patch's neighbour)."""
    cfg = load_config(CONFIGS / "model" / "awam_5b.yaml", ["model.world.num_layers=1", "model.action.num_layers=1"])
    with torch.device("meta"):
        model = AffordanceWAM(cfg.model)
    pos, grid = model.action.positions(), model.world.positions()[:80]  # one slot of the 8 x 10 patch grid
    assert (pos[:, 1] == 3.5).all() and (pos[:, 2] == 4.5).all()
    offsets = grid[:, 1:] - pos[0, 1:]  # [80, 2] (dh, dw)
    as_set = {tuple(o) for o in offsets.tolist()}
    assert as_set == {(-h, w) for h, w in as_set} == {(h, -w) for h, w in as_set}
    assert not (offsets == 0).all(-1).any()  # no patch shares the action tokens' position


def test_forward_copies_nothing_from_the_host():
    """World and Action forward on the meta device: no op receives a CPU tensor (a host-to-device copy or a
    host value read on a GPU), neither in training's forward nor under inference mode."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils._pytree import tree_flatten

    host_inputs = []

    class HostTensors(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            host = [t for t in tree_flatten((args, kwargs))[0] if isinstance(t, torch.Tensor) and t.device.type == "cpu"]
            if host:
                host_inputs.append((str(func), [tuple(t.shape) for t in host]))
            return func(*args, **(kwargs or {}))

    with torch.device("meta"):
        model = AffordanceWAM(toy_config().model)
    inputs = model.example_inputs(2, device="meta")
    for context in (torch.enable_grad, torch.inference_mode):
        with context(), HostTensors():
            out = model.velocities(**inputs)
            model.action_velocity(model.world_features(inputs["world"], inputs["history"], inputs["text"]),
                                  inputs["action"], inputs["tau_a"], inputs["state"], inputs["text"], None)
        assert out["action"].is_meta
    assert not host_inputs, host_inputs[:5]


def test_full_size_builds_on_meta():
    cfg = load_config(CONFIGS / "model" / "awam_5b.yaml").model
    with torch.device("meta"):
        model = AffordanceWAM(cfg)
    backbone = sum(p.numel() for n, p in model.world.named_parameters() if not n.startswith(("afd_", "heat_")))
    assert backbone == WAN_TI2V_5B_PARAMETERS
    assert model.world.num_tokens == 880 and model.world.layout.action_keys == 640
    assert sum(p.numel() for p in model.action.parameters()) == 768_930_823
    assert all(p.is_meta for p in model.parameters())


def test_rope_split_is_wans():
    assert rope_head_split(128) == (44, 42, 42)


def test_bf16_forward_tracks_fp32(generator):
    """Under FSDP the parameters are bf16; the residual stream, norms and modulation stay fp32."""
    model = random_model()
    inputs = model.example_inputs(2, generator)
    stream_dtypes = []
    for block in (model.world.blocks[0], model.action.blocks[-1]):
        block.register_forward_hook(lambda m, args, out: stream_dtypes.append((args[0].dtype, out[0].dtype)))
    with torch.no_grad():
        ref = model.velocities(**inputs)
        out = model.to(torch.bfloat16).velocities(**inputs)
    assert stream_dtypes[-2:] == [(torch.float32, torch.float32)] * 2
    for key in ref:
        assert out[key].dtype == torch.bfloat16
        assert (out[key].float() - ref[key]).abs().mean() < 0.02 * ref[key].abs().mean()


def test_meta_build_then_materialise_and_init():
    """The engine's path: build on meta, allocate with to_empty, then init_weights fills every parameter and each
    module with buffers resets its own (to_empty leaves them as whatever the memory held: a NaN here)."""
    cfg = toy_config().model
    with torch.device("meta"):
        model = AffordanceWAM(cfg)
    model.to_empty(device="cpu")
    with torch.no_grad():
        for t in [*model.parameters(), *model.buffers()]:
            t.fill_(float("nan"))
    model.init_weights()
    for module in model.modules():
        if next(module.buffers(recurse=False), None) is not None:
            module.reset_buffers()
    assert all(torch.isfinite(t).all() for t in [*model.parameters(), *model.buffers()])
    assert model.codec.latent_scale() == 1.0  # not measured yet
    norm = model.world.blocks[0].norm3
    assert torch.equal(norm.weight, torch.ones_like(norm.weight))
    terms = model.loss(model.example_batch(2, generator=torch.Generator().manual_seed(0)))
    assert torch.isfinite(terms["loss"])


def test_codec_latent_scale_centres_on_the_empty_code_and_decodes_the_same():
    """The afd target is (latent - empty field's latent) / scale, the scale measured (a buffer, 1 until measured)
    or overridden by model.codec.latent_scale; decode inverts it exactly; the weights carry the measured scale."""
    torch.manual_seed(0)
    plain = AffordanceWAM(toy_config("model.codec.centre_and_scale=false").model).codec
    measured = AffordanceWAM(toy_config().model).codec
    overridden = AffordanceWAM(toy_config("model.codec.latent_scale=0.4").model).codec
    for codec in (measured, overridden):
        codec.load_state_dict(plain.state_dict())
    fields = torch.rand(3, 12, plain.field_size[0], plain.field_size[1]) ** 8
    empty = torch.zeros_like(fields[:1])
    centred = plain.encode(fields) - plain.encode(empty)
    torch.testing.assert_close(measured.encode(fields), centred, atol=1e-5, rtol=0)  # not measured yet: scale 1
    measured.set_measured_scale(torch.tensor(0.25, dtype=torch.float64))
    for codec, scale in ((measured, 0.25), (overridden, 0.4)):
        latent, rec = codec(fields)
        torch.testing.assert_close(latent, centred / scale, atol=1e-5, rtol=0)
        assert codec.encode(empty).abs().max() < 1e-5  # an empty field is the zero latent
        torch.testing.assert_close(rec, plain(fields)[1], atol=1e-6, rtol=1e-5)  # reconstruction unchanged
        torch.testing.assert_close(codec.decode(latent), plain.decode(plain.encode(fields)), atol=1e-5, rtol=0)
    state = AffordanceWAM(toy_config().model).state_dict()
    state["codec.measured_scale"] = torch.tensor(0.25)
    from awam_dist.infer.policy import model_from_params

    served = model_from_params(toy_config(), state, "cpu")  # how a policy loads exported weights
    assert float(served.codec.latent_scale()) == 0.25
    with pytest.raises(ConfigError, match="latent_scale"):
        toy_config("model.codec.latent_scale=0")
    with pytest.raises(ConfigError, match="centre_and_scale"):
        toy_config("model.codec.latent_scale=0.4", "model.codec.centre_and_scale=false")


@pytest.mark.slow
def test_codec_learns_where_a_small_peak_is():
    """Mostly empty fields with one small Gaussian (what the data set holds): the reconstruction keeps the peak.

    A sigmoid output collapses to an empty field here (peak error ~ the frame size); see codec.py.
    """
    from awam_dist.data.targets import FrameAnnotation, rasterize
    from awam_dist.train.validation import peak_errors

    torch.manual_seed(0)
    cfg = toy_config().model
    codec = AffordanceWAM(cfg).codec
    rng = np.random.default_rng(0)
    h, w = cfg.image_height, cfg.image_width

    def clips(n):  # a peak moving along a random straight line over the 12 frames of each clip
        start, end = rng.uniform(8, [w - 8, h - 8], (n, 2)), rng.uniform(8, [w - 8, h - 8], (n, 2))
        return torch.tensor(np.stack([[rasterize(FrameAnnotation(time=t, points=(a + (b - a) * t / 11)[None]), h, w)
                                       for t in range(12)] for a, b in zip(start, end)]), dtype=torch.float32)

    train, val = clips(32), clips(4)
    opt = torch.optim.AdamW(codec.parameters(), lr=2e-3)
    for _ in range(200):
        loss = codec(train[torch.randint(0, 32, (2,))])[1]
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        decoded = codec.decode(codec.encode(val))
    errors = [e for i in range(4) for e in peak_errors(decoded[i].numpy(), val[i].numpy(), cfg.frames_per_slot)]
    assert np.mean(errors) < 4.0, errors  # an empty reconstruction is about 40 px off


# ----------------------------------------------------------------------------- per-segment adaLN
def _per_token_time(tau, clean, total, embedding, projection):
    """The per-token time embedding as it was: e [B, L, C], e0 [B, L, 6, C] (first ``clean`` tokens at tau = 0)."""
    e, e0 = embed_time(torch.stack([torch.zeros_like(tau), tau], dim=1), embedding, projection)
    group = torch.ones(total, dtype=torch.long)
    group[:clean] = 0
    return e[:, group], e0[:, group]


def _per_token_block(block, x, e0, context, mask, rope, groups=None, world_kv=None):
    """Reference DiTBlock with per-token adaLN vectors (the implementation before per-segment modulation)."""
    mod = (block.modulation.float().unsqueeze(0) + e0).unbind(2)  # 6 x [B, L, C]
    dtype = block.self_attn.q.weight.dtype
    q, k, v = block.self_attn((block.norm1(x.float()).float() * (1 + mod[1]) + mod[0]).to(dtype), rope=rope)
    attn = world_attention(q, k, v, groups) if world_kv is None else action_attention(q, k, v, *world_kv)
    x = x.float() + block.self_attn.o(merge_heads(attn)).float() * mod[2]
    x = x + block.cross_attn(block.norm3(x).to(dtype), context, mask).float()
    y = block.ffn((block.norm2(x).float() * (1 + mod[4]) + mod[3]).to(dtype))
    return x.float() + y.float() * mod[5], (k, v)


def _per_token_head(head, x, e):
    shift, scale = (head.modulation.float().unsqueeze(0) + e.unsqueeze(2)).unbind(2)
    return head.head((head.norm(x.float()).float() * (1 + scale) + shift).to(head.head.weight.dtype))


def _reference_velocities(model, world, tau_w, history, text, text_mask, action, tau_a, state):
    """World + Action forward with per-token time embeddings, from the model's own modules and positions."""
    w, a = model.world, model.action
    mask = None if text_mask is None else text_mask[:, None, None, :]
    tokens = [w.patchify(w.patch_embedding, torch.cat([history, world["rgb"]], dim=2))]
    for stream in w.streams[1:]:
        embedded = w.patchify(w.stream_modules(stream)[0], world[stream])
        tokens.append(embedded + getattr(w, f"{stream}_embedding").to(embedded.dtype))
    x = torch.cat(tokens, dim=1).float()
    e, e0 = _per_token_time(tau_w, w.history_tokens, w.num_tokens, w.time_embedding, w.time_projection)
    context, rope, kv = w.text_embedding(text), rope_angles(w.positions(), w.head_dim, 10000.0), []
    for block in w.blocks:
        x, block_kv = _per_token_block(block, x, e0, context, mask, rope, groups=w.layout.world_groups)
        kv.append(block_kv)
    out, start = {}, w.history_tokens
    for stream in w.streams:
        head, end = w.stream_modules(stream)[1], start + w.future_tokens
        out[stream] = w.unpatchify(_per_token_head(head, x[:, start:end], e[:, start:end]),
                                   head.head.out_features // 4)
        start = end
    xa = torch.cat([a.state_embedding(state)[:, None], a.action_embedding(action)], 1).float()
    ea, ea0 = _per_token_time(tau_a, 1, xa.shape[1], a.time_embedding, a.time_projection)
    context, rope = a.text_embedding(text), rope_angles(a.positions(), a.head_dim, 10000.0)
    for block, reads in zip(a.blocks, model.action_reads(kv)):
        xa, _ = _per_token_block(block, xa, ea0, context, mask, rope, world_kv=reads)
    out["action"] = _per_token_head(a.head, xa[:, 1:], ea[:, 1:])
    return out


def test_per_segment_adaln_equals_per_token_reference(generator):
    """Velocities equal the per-token implementation to 1e-6 (fp32; they are bitwise equal here), and every
    parameter gradient to 1e-6 of its largest entry (measured: at most 4.2e-7, from the order of the sums)."""
    model = random_model()
    inputs = model.example_inputs(3, generator)
    inputs["text_mask"][0, -5:] = False
    results = []
    for forward in (model.velocities, lambda **kw: _reference_velocities(model, **kw)):
        model.zero_grad(set_to_none=True)
        out = forward(**inputs)
        sum((v * torch.linspace(-1, 1, v.numel()).view_as(v)).sum() for v in out.values()).backward()
        results.append(({k: v.detach() for k, v in out.items()}, {n: p.grad.clone() for n, p in model.named_parameters()
                                                                   if p.grad is not None}))
    (out, grads), (ref_out, ref_grads) = results
    for key in ref_out:
        torch.testing.assert_close(out[key], ref_out[key], atol=1e-6, rtol=0)
    assert grads.keys() == ref_grads.keys()
    for name in ref_grads:
        # the gradients of the time MLPs and tables sum over tokens in another order: within 1e-6 of their scale
        scale = ref_grads[name].abs().max()
        torch.testing.assert_close(grads[name], ref_grads[name], atol=1e-6 * float(scale), rtol=0, msg=name)


def test_no_per_token_modulation_tensor(generator):
    """No op of the forward makes a [B, L, 6, C] tensor (the per-token adaLN table)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    model = random_model()
    inputs = model.example_inputs(2, generator)
    shapes = []

    class Shapes(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            shapes.extend(tuple(t.shape) for t in (out if isinstance(out, (list, tuple)) else [out])
                          if isinstance(t, torch.Tensor))
            return out

    with Shapes():
        model.velocities(**inputs)
    tokens = (model.world.num_tokens, model.cfg.action.chunk + 1)
    assert shapes and not [s for s in shapes if len(s) == 4 and s[1] in tokens and s[2] == 6]
    assert (2, 2, 6, model.cfg.world.dim) in shapes  # the per-segment table


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_low_memory_norms_have_autograd_gradients(dtype):
    """The norms that keep less for backward (wan.RMSNormFP32, wan.ada_layer_norm) give autograd's values and
    gradients of the plain fp32 formulas."""
    from awam_dist.model.wan import RMSNormFP32, ada_layer_norm, modulate, per_segment

    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 7, 16, generator=g).to(dtype).requires_grad_()
    norm = RMSNormFP32(16, eps=1e-6)
    norm.weight.data = torch.randn(16, generator=g)
    weight, up = norm.weight, torch.randn(2, 7, 16, generator=g)
    ref = torch.nn.functional.rms_norm(x.float(), (16,), weight.float(), 1e-6).type_as(x)
    got = norm(x)
    tol = dict(atol=1e-5, rtol=1e-5) if dtype == torch.float32 else dict(atol=2e-2, rtol=2e-2)
    torch.testing.assert_close(got, ref, atol=0, rtol=0)
    for a, b in zip(torch.autograd.grad((got.float() * up).sum(), (x, weight)),
                    torch.autograd.grad((ref.float() * up).sum(), (x, weight))):
        torch.testing.assert_close(a, b, **tol)

    xf = torch.randn(2, 7, 16, generator=g, requires_grad=True)
    shift, scale = (torch.randn(2, 2, 16, generator=g, requires_grad=True) for _ in range(2))
    got = ada_layer_norm(xf, shift, scale, (3, 4), 1e-6, dtype)
    ref = per_segment(modulate, (3, 4), torch.nn.functional.layer_norm(xf, (16,), eps=1e-6), vectors=(shift, scale),
                      dtype=dtype)
    torch.testing.assert_close(got, ref, atol=0, rtol=0)
    for a, b in zip(torch.autograd.grad((got.float() * up).sum(), (xf, shift, scale)),
                    torch.autograd.grad((ref.float() * up).sum(), (xf, shift, scale))):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_activation_bytes_on_meta_equal_the_cpu_run():
    """tools/bench_activations.py counts on the meta device what a real CPU forward keeps for backward."""
    from tools.bench_activations import activation_bytes

    keys = ("saved_layer", "retained_layer", "retained_other")
    meta, cpu = (activation_bytes(CONFIGS / "model" / "toy.yaml", device=d, batch_size=2) for d in ("meta", "cpu"))
    for mode in meta:  # within 0.1%: the CPU's fused attention pads its logsumexp on some shapes (128 bytes here)
        for key in keys:
            assert meta[mode][key] == pytest.approx(cpu[mode][key], rel=1e-3), (mode, key)
    assert meta["full"]["retained_layer"] < meta["selective"]["retained_layer"] < meta["off"]["retained_layer"]
