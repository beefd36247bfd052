"""Masked Joint Self-Attention: information flow through the whole model, and the decomposition
against the dense boolean-mask reference."""

from __future__ import annotations

import copy

import pytest
import torch

from awam_dist.config import load_config
from awam_dist.model import AffordanceWAM
from awam_dist.model import joint
from awam_dist.model.joint import attends, dense_masked_attention, joint_attention_mask, joint_layer
from awam_dist.model.wan import DiTBlock, TimeSegments, grid_positions, rope_angles
from tests.conftest import random_model


def _run(model, inputs):
    with torch.no_grad():
        return model.velocities(**inputs)


def _perturbed(inputs, key, stream=None):
    out = copy.deepcopy(inputs)
    if stream is None:
        out[key] = out[key] + torch.randn_like(out[key])
    else:
        out[key][stream] = out[key][stream] + torch.randn_like(out[key][stream])
    return out


def _changed(a, b):
    return (a - b).abs().max().item()


def test_action_inputs_never_reach_the_world(generator):
    model = random_model()
    inputs = model.example_inputs(2, generator)
    base = _run(model, inputs)
    for key in ("action", "state", "tau_a"):
        out = _run(model, _perturbed(inputs, key))
        assert _changed(out["action"], base["action"]) > 1e-4
        for stream in ("rgb", "afd", "heat"):
            assert torch.equal(out[stream], base[stream]), f"{key} changed the World's {stream} output"
    world_only = _run(model, {k: v for k, v in inputs.items() if k not in ("action", "state", "tau_a")})
    assert set(world_only) == {"rgb", "afd", "heat"}
    for stream in world_only:
        assert torch.equal(world_only[stream], base[stream])


def test_heat_reaches_neither_rgb_afd_nor_action(generator):
    model = random_model()
    inputs = model.example_inputs(2, generator)
    base = _run(model, inputs)
    out = _run(model, _perturbed(inputs, "world", "heat"))
    assert _changed(out["heat"], base["heat"]) > 1e-4
    for key in ("rgb", "afd", "action"):
        assert torch.equal(out[key], base[key]), f"heat leaked into {key}"


@pytest.mark.parametrize("source", ["rgb", "afd", "history"])
def test_rgb_and_afd_reach_the_action(generator, source):
    model = random_model()
    inputs = model.example_inputs(2, generator)
    base = _run(model, inputs)
    out = _run(model, _perturbed(inputs, "world", source) if source != "history" else _perturbed(inputs, "history"))
    assert _changed(out["action"], base["action"]) > 1e-4
    assert _changed(out["heat"], base["heat"]) > 1e-4  # heat reads RGB and afd


def test_open_heat_to_action_lets_heat_reach_the_action(generator):
    model = random_model("model.streams.heat_to_action=true")
    inputs = model.example_inputs(2, generator)
    base = _run(model, inputs)
    out = _run(model, _perturbed(inputs, "world", "heat"))
    assert _changed(out["action"], base["action"]) > 1e-4
    assert torch.equal(out["rgb"], base["rgb"]) and torch.equal(out["afd"], base["afd"])


@pytest.mark.parametrize("heat_to_action", [False, True])
def test_the_model_reads_exactly_the_keys_the_mask_allows(generator, heat_to_action):
    """AffordanceWAM.action_reads selects, per layer, the World key columns of the mask's action row."""
    model = random_model(f"model.streams.heat_to_action={str(heat_to_action).lower()}")
    w = model.world
    inputs = model.example_inputs(2, generator)
    _, kv = w(inputs["world"], inputs["tau_w"], inputs["history"], inputs["text"], None)
    lengths = {"rgb": w.history_tokens + w.future_tokens, "afd": w.future_tokens, "heat": w.future_tokens,
               "action": 1 + model.cfg.action.chunk}
    allowed = joint_attention_mask(lengths, heat_to_action)[-1, : w.num_tokens]
    for (k, v), (read_k, read_v) in zip(kv, model.action_reads(kv), strict=True):
        assert torch.equal(read_k, k[:, :, allowed]) and torch.equal(read_v, v[:, :, allowed])


def test_mask_rules():
    mask = joint_attention_mask({"rgb": 3, "afd": 2, "heat": 2, "action": 1})
    rgb, afd, heat, act = slice(0, 3), slice(3, 5), slice(5, 7), slice(7, 8)
    assert mask[rgb, :5].all() and not mask[rgb, 5:].any()
    assert mask[afd, :5].all() and not mask[afd, 5:].any()
    assert mask[heat, :7].all() and not mask[heat, act].any()
    assert mask[act, :5].all() and not mask[act, heat].any() and mask[act, act].all()
    assert joint_attention_mask({"rgb": 3, "afd": 2, "heat": 2, "action": 1}, heat_to_action=True)[act].all()


def _layer_inputs(block: DiTBlock, tokens: int, positions, head_dim: int, generator, text_dim: int):
    dim = block.norm1.normalized_shape[0]
    return {
        "x": torch.randn(2, tokens, dim, generator=generator),
        # two time segments (the first token, the rest), as the experts have them
        "time": TimeSegments(torch.zeros(2, 2, dim), 0.3 * torch.randn(2, 2, 6, dim, generator=generator),
                             (1, tokens - 1)),
        "context": torch.randn(2, 5, text_dim, generator=generator),
        "text_mask": None,
        "rope": rope_angles(positions, head_dim, 10000.0),
    }


@pytest.mark.parametrize("heat_to_action", [False, True])
@pytest.mark.parametrize("with_heat", [True, False])
@pytest.mark.parametrize("with_afd", [True, False])
def test_decomposition_equals_dense_reference(generator, heat_to_action, with_heat, with_afd):
    """A World block and an Action block: decomposition vs one dense masked SDPA over all tokens."""
    torch.manual_seed(0)
    heads, head_dim, grid = 4, 16, (2, 3)
    world_block = DiTBlock(64, 128, heads, head_dim, heads, 1e-6)
    action_block = DiTBlock(32, 64, heads, head_dim, 2, 1e-6)
    for p in list(world_block.parameters()) + list(action_block.parameters()):
        p.data.normal_(0, 0.2)
    per_slot = grid[0] * grid[1]
    lengths = {"rgb": 5 * per_slot, "afd": 3 * per_slot * with_afd, "heat": 3 * per_slot * with_heat}
    rgb_pos = grid_positions(5, *grid)
    world_pos = torch.cat([rgb_pos] + [rgb_pos[2 * per_slot:]] * (with_afd + with_heat))
    action_pos = torch.stack([torch.linspace(1.4, 4.4, 13), -torch.ones(13), -torch.ones(13)], -1)
    world = _layer_inputs(world_block, sum(lengths.values()), world_pos, head_dim, generator, 64)
    action = _layer_inputs(action_block, 13, action_pos, head_dim, generator, 32)
    fast = joint_layer(world_block, action_block, world, action, lengths, heat_to_action, dense=False)
    dense = joint_layer(world_block, action_block, world, action, lengths, heat_to_action, dense=True)
    for a, b in zip(fast, dense):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_dense_reference_is_a_real_mask():
    """Sanity check of the reference itself: masked keys have no influence, unmasked ones do."""
    q, k, v = (torch.randn(1, 2, 4, 8) for _ in range(3))
    mask = joint_attention_mask({"rgb": 2, "heat": 1, "action": 1})
    base = dense_masked_attention(q, k, v, mask)
    v2 = v.clone()
    v2[:, :, 3] += 1.0  # the action token's value
    out = dense_masked_attention(q, k, v2, mask)
    assert torch.equal(out[:, :, :3], base[:, :, :3])
    assert not torch.equal(out[:, :, 3], base[:, :, 3])


# ----------------------------------------------------------------------------- ablation rows

NO_AFD = ("model.streams.afd=false", "model.streams.heat=true")


def test_without_scalar_affordance_heat_reads_rgb_and_heat_and_action_reads_rgb(generator):
    """The "w/o Scalar Affordance" row: heat without afd, the mask of joint.attends with afd absent."""
    assert attends(streams=("rgb", "heat", "action")) == {"rgb": {"rgb"}, "heat": {"rgb", "heat"},
                                                         "action": {"rgb", "action"}}
    model = random_model(*NO_AFD)
    assert model.world.streams == ["rgb", "heat"] and model.codec is None
    w = model.world
    inputs = model.example_inputs(2, generator)
    _, kv = w(inputs["world"], inputs["tau_w"], inputs["history"], inputs["text"], None)
    lengths = {"rgb": w.history_tokens + w.future_tokens, "heat": w.future_tokens,
               "action": 1 + model.cfg.action.chunk}
    mask = joint_attention_mask(lengths)
    allowed = mask[-1, : w.num_tokens]
    assert int(allowed.sum()) == w.history_tokens + w.future_tokens  # RGB only
    for (k, v), (read_k, read_v) in zip(kv, model.action_reads(kv), strict=True):
        assert torch.equal(read_k, k[:, :, allowed]) and torch.equal(read_v, v[:, :, allowed])
    base = _run(model, inputs)
    heat = _run(model, _perturbed(inputs, "world", "heat"))
    assert _changed(heat["heat"], base["heat"]) > 1e-4
    assert torch.equal(heat["rgb"], base["rgb"]) and torch.equal(heat["action"], base["action"])
    rgb = _run(model, _perturbed(inputs, "world", "rgb"))
    assert _changed(rgb["heat"], base["heat"]) > 1e-4 and _changed(rgb["action"], base["action"]) > 1e-4
    terms = model.loss(model.example_batch(2, generator=generator), generator=generator)
    assert {"loss_rgb", "loss_heat", "loss_action"} <= set(terms) and not {"loss_afd", "loss_rec"} & set(terms)


def _trainable(model) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


@pytest.mark.parametrize("size", ["toy", "paper"])
def test_late_fusion_matches_the_full_model_in_parameters_and_tokens(size):
    from tests.conftest import CONFIGS

    path = CONFIGS / "model" / ("toy.yaml" if size == "toy" else "awam_5b.yaml")
    with torch.device("meta"):
        full = AffordanceWAM(load_config(path).model)
        late = AffordanceWAM(load_config(path, ["model.streams.late_fusion=true"]).model)
    print(f"{size}: trainable parameters full {_trainable(full):,}, late fusion {_trainable(late):,}")
    assert abs(_trainable(late) - _trainable(full)) <= 0.01 * _trainable(full)
    assert late.world.layout.action_keys == full.world.layout.action_keys  # the fusion reads the same 640 World tokens


def test_late_fusion_communicates_only_through_the_final_fusion_block(generator):
    model = random_model("model.streams.late_fusion=true")
    inputs = model.example_inputs(2, generator)
    _, kv = model.world(inputs["world"], inputs["tau_w"], inputs["history"], inputs["text"], None)
    reads = model.action_reads(kv)
    n = model.world.layout.action_keys
    assert reads[:-1] == [None] * (len(model.action.blocks) - 1)
    assert torch.equal(reads[-1][0], kv[-1][0][:, :, :n]) and torch.equal(reads[-1][1], kv[-1][1][:, :, :n])
    outputs = []
    hooks = [block.register_forward_hook(lambda m, a, out: outputs.append(out[0].clone()))
             for block in model.action.blocks]
    base = _run(model, inputs)
    before = list(outputs)
    outputs.clear()
    moved = _run(model, _perturbed(inputs, "world", "rgb"))
    for hook in hooks:
        hook.remove()
    assert all(torch.equal(a, b) for a, b in zip(before[:-1], outputs[:-1]))  # no World before the fusion block
    assert _changed(before[-1], outputs[-1]) > 1e-4 and _changed(moved["action"], base["action"]) > 1e-4


def _rgb_afd_and_action_also_read_heat(original):
    def changed(heat_to_action=False, streams=joint.ORDER):
        rules = original(heat_to_action, streams)
        return {q: keys | ({"heat"} & set(streams)) if q in ("rgb", "afd", "action") else keys
                for q, keys in rules.items()}
    return changed


def test_a_rule_changed_in_attends_alone_reaches_every_consumer(monkeypatch, generator):
    """attends() is the one place the mask is stated: change it there (RGB, afd and the action also read heat) and
    the World's attention runs, the Action Expert's reads, the FLOP count and the dense reference all follow, and
    the model still equals the dense masked reference."""
    from awam_dist.shapes import world_stream_tokens
    from awam_dist.train import flops
    from tests.conftest import toy_config

    cfg = toy_config().model
    lengths = world_stream_tokens(cfg)
    n, v, heat = sum(lengths.values()), lengths["rgb"] + lengths["afd"], lengths["heat"]
    before = joint.attention_layout(lengths)
    assert before.world_groups == ((0, v, v), (v, n, n)) and before.action_keys == v
    world_before, action_before = flops.world_block_flops(cfg, 8), flops.action_block_flops(cfg, 8)
    inputs = random_model().example_inputs(2, generator)
    base = _run(random_model(), inputs)
    assert torch.equal(_run(random_model(), _perturbed(inputs, "world", "heat"))["rgb"], base["rgb"])

    monkeypatch.setattr(joint, "attends", _rgb_afd_and_action_also_read_heat(joint.attends))
    after = joint.attention_layout(lengths)
    assert after.world_groups == ((0, n, n),) and after.action_keys == n  # one run: every World query reads all
    d, tokens = cfg.world.dim, cfg.action.chunk + 1
    assert flops.world_block_flops(cfg, 8) - world_before == 4 * d * (n * n - (v * v + heat * n))
    assert flops.action_block_flops(cfg, 8) - action_before == 4 * tokens * heat * d
    mask = joint.joint_attention_mask({**lengths, "action": 1})
    assert mask[:v, v:n].all() and mask[-1, :n].all()
    model = random_model()
    assert model.world.layout == after
    _, kv = model.world(inputs["world"], inputs["tau_w"], inputs["history"], inputs["text"], None)
    assert model.action_reads(kv)[0][0].shape[2] == n
    changed = _run(model, inputs)
    assert _changed(_run(model, _perturbed(inputs, "world", "heat"))["rgb"], changed["rgb"]) > 1e-4  # RGB reads heat
    # the mask-free decomposition still equals one dense masked SDPA over all tokens, under the new rule
    test_decomposition_equals_dense_reference(generator, False, True, True)


def test_a_rule_the_mask_free_attention_cannot_compute_is_refused(monkeypatch):
    original = joint.attends
    lengths = {"rgb": 4, "afd": 2, "heat": 2}
    monkeypatch.setattr(joint, "attends", lambda h=False, s=joint.ORDER: {**original(h, s), "heat": {"rgb", "heat"}})
    with pytest.raises(ValueError, match="not a prefix"):
        joint.attention_layout(lengths)
    monkeypatch.setattr(joint, "attends", lambda h=False, s=joint.ORDER: {**original(h, s), "rgb": {"rgb", "action"}})
    with pytest.raises(ValueError, match="must not depend on it"):
        joint.attention_layout(lengths)
