"""Per-sample labels survive collation, and a clip without a valid interaction annotation trains no affordance.

Issue 30 items 3 and 4: a micro-batch mixing sources keeps every sample's source, meta and ``afd_valid``
(data/batches.py), and ``afd_weight`` 0 removes a clip's afd, heat and reconstruction losses and their
gradients (model/awam.py ``weights``).
"""

from __future__ import annotations

import pytest
import torch

from awam_dist.data.batches import DeviceCopy, collate_host
from tests.conftest import random_model, toy_config


def _sample(model, dataset: str, seed: int, fields: bool = True, valid: list[bool] | None = None) -> dict:
    batch = model.example_batch(1, generator=torch.Generator().manual_seed(seed))
    sample = {k: v[0] for k, v in batch.items() if k != "text_mask"}
    sample["afd"] = (sample["afd"] * 255).round().to(torch.uint8)
    if not fields:
        del sample["afd"], sample["heat"]
    meta = {"source": "robot", "dataset": dataset, "instruction": f"task of {dataset}", "episode": f"{dataset}-e{seed}"}
    if valid is not None:
        meta["afd_valid"] = valid
    sample["meta"], sample["__key__"] = meta, f"{dataset}-{seed}"
    return sample


def test_a_mixed_micro_batch_keeps_every_label():
    model = random_model()
    frames = model.shapes()["fields"][0]
    partial = [True] * 4 + [False] * (frames - 4)
    samples = [_sample(model, "droid", 0, valid=partial),
               _sample(model, "bridge", 1),  # no afd_valid in its meta (an older builder): annotated where it has fields
               _sample(model, "bridge", 2, fields=False),  # no fields at all (Stage II, has_affordance: false)
               _sample(model, "droid", 3, valid=[False] * frames)]  # no valid interaction annotation
    batch = DeviceCopy(collate_host(samples), "cpu").take()

    assert [m["dataset"] for m in batch["meta"]] == ["droid", "bridge", "bridge", "droid"]
    assert batch["meta"][0]["afd_valid"] == partial and "afd_valid" not in batch["meta"][1]
    assert batch["__key__"] == ["droid-0", "bridge-1", "bridge-2", "droid-3"]
    assert batch["has_afd"].tolist() == batch["has_heat"].tolist() == [True, True, False, True]
    assert batch["afd_valid"].tolist() == [partial, [True] * frames, [False] * frames, [False] * frames]
    assert batch["afd_weight"].tolist() == [1.0, 1.0, 0.0, 0.0]
    for i, s in enumerate(samples):  # every tensor row is its sample's, converted as the model reads it
        assert torch.equal(batch["rgb"][i], s["rgb"]) and torch.equal(batch["action"][i], s["action"])
        if "afd" in s:
            assert torch.equal(batch["afd"][i], s["afd"].float() / 255)
    assert not batch["afd"][2].any() and not batch["heat"][2].any()  # the missing rows are zeros, flagged above
    assert batch["text_mask"].all()

    same = collate_host([samples[0], samples[3]])  # all samples have everything: no has_ entries
    assert "has_afd" not in same and same["afd_weight"].tolist() == [1.0, 0.0]
    with pytest.raises(ValueError, match="afd_valid has 3 entries"):
        collate_host([_sample(model, "droid", 4, valid=[True] * 3)])


def _affordance_grads(model, batch: dict, noise: dict) -> tuple[dict, list[torch.Tensor]]:
    model.zero_grad(set_to_none=True)
    terms = model(batch, noise=noise, action_path="joint")
    (terms["loss_afd"] + terms["loss_heat"] + terms["loss_rec"]).backward()
    grads = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in model.parameters()]
    return {k: float(v.detach()) for k, v in terms.items()}, grads


def test_a_masked_clip_adds_no_affordance_loss_or_gradient():
    model = random_model()
    generator = torch.Generator().manual_seed(0)
    batch = model.example_batch(2, generator=generator)
    noise = model.draw_noise(2, generator)
    changed = dict(batch, afd=batch["afd"].clone(), heat=batch["heat"].clone())
    changed["afd"][1] = torch.rand_like(changed["afd"][1])  # the second clip's targets, all different
    changed["heat"][1] = torch.randn_like(changed["heat"][1])

    masked = torch.tensor([1.0, 0.0])
    terms, grads = _affordance_grads(model, dict(batch, afd_weight=masked), noise)
    terms_changed, grads_changed = _affordance_grads(model, dict(changed, afd_weight=masked), noise)
    for name in ("loss_afd", "loss_heat", "loss_rec"):
        assert terms[name] == pytest.approx(terms_changed[name], rel=1e-6, abs=1e-9)
    assert all(torch.allclose(a, b, rtol=1e-5, atol=1e-8) for a, b in zip(grads, grads_changed))
    # the first clip alone, unweighted, over B = 2: the masked batch's terms are half of it
    with torch.no_grad():
        alone = model({k: v[:1] for k, v in batch.items()}, noise={k: v[:1] for k, v in noise.items()},
                      action_path="joint")
    assert terms["loss_afd"] == pytest.approx(float(alone["loss_afd"]) / 2, rel=1e-5)

    unmasked, grads_unmasked = _affordance_grads(model, batch, noise)  # weight 1: the second clip counts
    _, grads_unmasked_changed = _affordance_grads(model, changed, noise)
    assert not all(torch.allclose(a, b, rtol=1e-5, atol=1e-8) for a, b in zip(grads_unmasked, grads_unmasked_changed))
    with torch.no_grad():
        ones = model(dict(batch, afd_weight=torch.ones(2)), noise=noise, action_path="joint")
    for name in ("loss", "loss_rgb", "loss_afd", "loss_heat", "loss_rec", "loss_action"):
        assert float(ones[name]) == pytest.approx(unmasked[name], rel=1e-5)


@torch.no_grad()
def test_stage2_fills_only_the_clips_without_labels():
    """A Stage II batch with some clips unlabelled: fill_affordance gives those the predicted World's labels and
    keeps the others' own; without it the batch is refused."""
    cfg = toy_config()
    model = random_model()
    generator = torch.Generator().manual_seed(1)
    batch = model.example_batch(2, generator=generator)
    noise = model.draw_noise(2, generator)
    partly = dict(batch, has_afd=torch.tensor([True, False]), has_heat=torch.tensor([True, False]))
    kwargs = {"predicted_world_steps": 2, "predicted_world_shift": cfg.sampler.world_shift}
    with pytest.raises(ValueError, match="needs fill_affordance"):
        model(partly, objective="adaptation", noise=noise, **kwargs)
    torch.manual_seed(0)
    mixed = model(partly, objective="adaptation", noise=noise, fill_affordance=True, **kwargs)
    labelled = model(batch, objective="adaptation", noise=noise, fill_affordance=True, **kwargs)
    unlabelled = model({k: v for k, v in batch.items() if k not in ("afd", "heat")}, objective="adaptation",
                       noise=noise, fill_affordance=True, **kwargs)
    assert float(mixed["loss_action"]) != pytest.approx(float(labelled["loss_action"]), rel=1e-6)
    assert float(mixed["loss_action"]) != pytest.approx(float(unlabelled["loss_action"]), rel=1e-6)
    first = {k: v[:1] for k, v in batch.items()}  # clip 0 keeps its own labels: its share equals the labelled run's
    second = {k: v[1:] for k, v in batch.items() if k not in ("afd", "heat")}
    per_clip = [model(part, objective="adaptation", noise={k: v[i:i + 1] for k, v in noise.items()},
                      fill_affordance=True, **kwargs)["loss_action"] for i, part in enumerate((first, second))]
    assert float(mixed["loss_action"]) == pytest.approx(float(sum(per_clip)) / 2, rel=1e-5)
