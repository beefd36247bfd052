"""Where a policy's action error on stored clips comes from: the overfit check's diagnosis (tools/fit_check.py,
docs/benchmarks.md "The overfit check").

A policy that fails on the placements it trained on has either not learned its training clips or loses what it
learned on the way to a chunk (the sampler's noise and schedule, the predicted World, refinement). For the same clips
this module measures the chunk error (MSE in normalised units against the recorded chunk) under conditions that
separate the two:

- ``sampler``: the policy's whole inference (:func:`awam_dist.infer.sampler.generate`: joint generation on its own
  predicted World, then refinement), as the open loop scores it;
- ``predicted_world``: the chunk integrated from noise alone (``action_steps`` at ``action_shift``) on the World
  features of that same predicted World;
- ``clean_world``: the same on the World features of the recorded future (the clean targets at tau = 0), the
  condition with the most information the Action Expert ever reads;
- each ``…_mean`` variant starts from the noise's mean (zero noise, the deterministic flow): the gap to the variant
  with noise is the spread of the chunk distribution the model learned for the clip, not a bias.

``denoising`` gives, at noise levels tau = 0.05 .. 0.95 on the clean World's features, the error of the clean chunk
that the predicted velocity implies (``x_tau - tau * v``) against the recorded one; a model that has memorised its
clips has a small error at every level, a model that has not has a large one at high noise, where the chunk is
read from the condition alone.

:func:`probe` trains a copy of the Action Expert for more updates on the clean World's features of the same clips
(the flow loss at the run's tau shift) so that the errors can be measured again after: whether the Action Expert can
fit these clips at all, given updates. It holds every clip's World keys/values in memory (small configs).
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from awam_dist.config import SamplerConfig
from awam_dist.data.batches import collate
from awam_dist.eval.metrics import task_of
from awam_dist.infer.sampler import generate, integrate_action, world_cache
from awam_dist.model import flow
from awam_dist.model.awam import AffordanceWAM

CONDITIONS = ("sampler", "predicted_world", "predicted_world_mean", "clean_world", "clean_world_mean")
NOISE_LEVELS = tuple(round(0.05 + 0.1 * i, 2) for i in range(10))
FIELDS = ("rgb", "text", "state", "action", "afd", "heat")  # what a clip gives the checks


def clip_batches(samples: list[dict], batch: int) -> list[dict]:
    """The clips as collated batches of ``batch`` (CPU, float32)."""
    return [collate([{k: v for k, v in s.items() if k in FIELDS} for s in samples[i:i + batch]], "cpu")
            for i in range(0, len(samples), batch)]


def _reads(model: AffordanceWAM, part: dict, world: dict):
    return world_cache(model, world, part["rgb"][:, :, : model.cfg.history_slots], part["text"],
                       part.get("text_mask"))


def _from_noise(model: AffordanceWAM, part: dict, reads, cfg: SamplerConfig, scale: float,
                generator: torch.Generator) -> torch.Tensor:
    start = scale * torch.randn(part["action"].shape, generator=generator)
    taus = flow.euler_schedule(cfg.action_steps, cfg.action_shift)
    return integrate_action(model, start, taus, part["state"], part["text"], part.get("text_mask"), lambda: reads)


def _mse(chunk: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (chunk.float() - target).pow(2).flatten(1).mean(1)


@torch.inference_mode()
def chunk_errors(model: AffordanceWAM, cfg: SamplerConfig, batches: list[dict], seed: int = 0
                 ) -> dict[str, np.ndarray]:
    """Per clip, the chunk error under every condition of :data:`CONDITIONS`."""
    out = {name: [] for name in CONDITIONS}
    for i, part in enumerate(batches):
        generator = torch.Generator().manual_seed(seed + i)
        h, target = model.cfg.history_slots, part["action"]
        generated = generate(model, part["rgb"][:, :, :h], part["text"], part.get("text_mask"), part["state"], cfg,
                             generator)
        out["sampler"].append(_mse(generated.action, target))
        for name, world in (("predicted_world", generated.world), ("clean_world", model.recorded_world(part))):
            reads = _reads(model, part, world)
            out[name].append(_mse(_from_noise(model, part, reads, cfg, cfg.action_noise, generator), target))
            out[f"{name}_mean"].append(_mse(_from_noise(model, part, reads, cfg, 0.0, generator), target))
    return {name: torch.cat(values).numpy() for name, values in out.items()}


@torch.inference_mode()
def denoising_errors(model: AffordanceWAM, batches: list[dict], seed: int = 0, draws: int = 2) -> np.ndarray:
    """[len(NOISE_LEVELS)]: mean squared error of the implied clean chunk ``x_tau - tau v`` on the clean World."""
    generator = torch.Generator().manual_seed(seed)
    total, count = np.zeros(len(NOISE_LEVELS)), 0
    for part in batches:
        reads, target = _reads(model, part, model.recorded_world(part)), part["action"]
        b = target.shape[0]
        for j, level in enumerate(NOISE_LEVELS):
            tau = torch.full((b,), level)
            for _ in range(draws):
                noisy = flow.interpolate(target, torch.randn(target.shape, generator=generator), tau)
                v = model.action_velocity(reads, noisy, tau, part["state"], part["text"], part.get("text_mask"))
                total[j] += _mse(noisy - level * v.float(), target).sum().item() / draws
        count += b
    return total / count


def _rows(x, index):
    """Rows ``index`` of a tensor or of a list of (key, value) pairs (None stays None)."""
    if x is None or isinstance(x, torch.Tensor):
        return None if x is None else x[index]
    return [None if kv is None else (kv[0][index], kv[1][index]) for kv in x]


def _joined_reads(model: AffordanceWAM, whole: dict, batch: int):
    """The clean World's keys/values of every clip of one collated batch, computed ``batch`` clips at a time."""
    parts = []
    for i in range(0, whole["action"].shape[0], batch):
        part = {k: v[i:i + batch] for k, v in whole.items() if isinstance(v, torch.Tensor)}
        parts.append(_reads(model, part, model.recorded_world(part)))
    return [None if kv[0] is None else (torch.cat([p[0] for p in kv]), torch.cat([p[1] for p in kv]))
            for kv in zip(*parts)]


def probe(model: AffordanceWAM, samples: list[dict], steps: int, lr: float = 1e-3, batch: int = 16,
          seed: int = 0) -> tuple[AffordanceWAM, list[float]]:
    """A copy of ``model`` whose Action Expert trained ``steps`` more AdamW updates (constant ``lr``, ``batch``
    clips drawn with replacement) on the clean World's features of the clips, and its loss per update."""
    model = copy.deepcopy(model)
    whole = clip_batches(samples, len(samples))[0]
    with torch.no_grad():
        reads = _joined_reads(model, whole, batch)
    mask = whole.get("text_mask")
    optimiser = torch.optim.AdamW(model.action.parameters(), lr=lr, weight_decay=0.0)
    generator, losses = torch.Generator().manual_seed(seed), []
    for _ in range(steps):
        index = torch.randint(0, len(samples), (batch,), generator=generator)
        tau = flow.sample_tau(batch, model.cfg.loss.tau_shift, generator)
        target = whole["action"][index]
        noise = torch.randn(target.shape, generator=generator)
        v = model.action_velocity(_rows(reads, index), flow.interpolate(target, noise, tau), tau,
                                  whole["state"][index], whole["text"][index], _rows(mask, index))
        loss = flow.flow_loss(v, flow.velocity_target(target, noise))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    return model, losses


def fit_check(model: AffordanceWAM, cfg: SamplerConfig, samples: list[dict], probe_steps: int = 0,
              probe_lr: float = 1e-3, batch: int = 16, seed: int = 0) -> dict:
    """The report: clip count, every condition's mean chunk error (with the per-task means), the denoising errors by
    noise level and, with ``probe_steps``, the same after :func:`probe` with its loss curve."""
    model = model.eval()
    batches = clip_batches(samples, batch)
    tasks = [task_of(s) for s in samples]

    def measured(m: AffordanceWAM) -> dict:
        errors = chunk_errors(m, cfg, batches, seed)
        row = {name: float(e.mean()) for name, e in errors.items()}
        row["tasks"] = {t: {name: float(e[[x == t for x in tasks]].mean()) for name, e in errors.items()}
                        for t in sorted(set(tasks))}
        row["denoising"] = dict(zip(map(str, NOISE_LEVELS), map(float, denoising_errors(m, batches, seed))))
        return row

    zero_chunk = float(np.mean([np.square(np.asarray(s["action"])).mean() for s in samples]))
    report = {"clips": len(samples), "action_variance": zero_chunk,
              "sampler": {k: getattr(cfg, k) for k in ("world_steps", "action_steps", "action_shift",
                                                       "refine_strength", "refine_steps", "action_noise")},
              "trained": measured(model)}
    if probe_steps:
        probed, losses = probe(model, samples, probe_steps, probe_lr, batch, seed)
        report["probe"] = {"steps": probe_steps, "lr": probe_lr, "batch": batch,
                           "loss_first_50": float(np.mean(losses[:50])), "loss_last_50": float(np.mean(losses[-50:])),
                           **measured(probed.eval())}
    return report


def plot_fit_check(report: dict, path) -> None:
    """Bars of the chunk error by condition (trained, and probed if present) and the denoising error by noise level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [("trained", report["trained"])] + ([("probed", report["probe"])] if "probe" in report else [])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    x, width = np.arange(len(CONDITIONS)), 0.8 / len(rows)
    for i, (label, row) in enumerate(rows):
        axes[0].bar(x + (i - (len(rows) - 1) / 2) * width, [row[c] for c in CONDITIONS], width, label=label)
        axes[1].plot(NOISE_LEVELS, list(row["denoising"].values()), marker="o", label=label)
    axes[0].axhline(report["action_variance"], color="gray", linestyle="--", label="zero chunk")
    axes[0].set_xticks(x, CONDITIONS, fontsize=7, rotation=20)
    axes[0].set_ylabel("chunk MSE (normalised)")
    axes[0].set_title(f"{report['clips']} clips: chunk error by condition", fontsize=9)
    axes[0].legend(fontsize=7)
    axes[1].set_xlabel("noise level tau")
    axes[1].set_ylabel("MSE of x_tau - tau v")
    axes[1].set_title("denoising error on the clean World", fontsize=9)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
