"""Open loop: a policy's sampler and the baselines on stored clips, scored by action MSE (normalised units) and by
the afd peak error of the predicted World."""

from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from awam_dist.data.batches import collate
from awam_dist.eval.baselines import Ridge, actions
from awam_dist.eval.metrics import afd_scores, codec_peak_error, episode_errors, mse, task_of
from awam_dist.infer.sampler import generate


def predict_clips(policy, samples: list[dict], seed: int = 0, batch: int = 8):
    """The policy's sampler on stored clips (history latents, text, state): normalised chunks and fields (None for
    a model without the afd stream). Batch b's noise comes from ``seed + b * batch``."""
    chunks, fields = [], []
    h = policy.cfg.model.history_slots
    for start in range(0, len(samples), batch):
        part = collate([{k: v for k, v in s.items() if k in ("rgb", "text", "state")} for s in
                        samples[start:start + batch]], "cpu")
        generator = torch.Generator("cpu").manual_seed(seed + start)
        out = generate(policy.model, part["rgb"][:, :, :h], part["text"], part.get("text_mask"), part["state"],
                       policy.sampler, generator)
        chunks.append(out.action.float().numpy())
        if out.fields is not None:
            fields.append(out.fields.float().numpy())
    return np.concatenate(chunks), (np.concatenate(fields) if fields else None)


def baselines_open_loop(clips: dict, ridges: dict[str, Ridge], means: dict, fields_mean: dict) -> dict:
    """The trivial answers' action MSE (zeros, the per-task mean, the ridges) on the scored splits ('train', 'val'),
    with each held-out episode's (``val_episode_mse``), and the per-task mean field's afd peak error on the held-out
    clips."""
    out = {"zero": {}, "task_mean": {}, **{name: {"lambda": ridge.lam} for name, ridge in ridges.items()}}
    for split in ("train", "val"):
        y = actions(clips[split])
        predictions = {"zero": np.zeros_like(y), "task_mean": np.stack([means[task_of(s)] for s in clips[split]]),
                       **{name: ridge.predict(clips[split]) for name, ridge in ridges.items()}}
        for name, predicted in predictions.items():
            out[name][split] = mse(predicted, y)
            if split == "val":
                out[name]["val_episode_mse"] = episode_errors(predicted, y, clips[split])
    out["task_mean"].update(afd_scores(clips["val"], [fields_mean[task_of(s)] for s in clips["val"]]))
    return out


def policy_open_loop(policy, clips: dict, name: str = "policy") -> dict:
    """A loaded policy's action MSE on the scored splits (and per held-out episode, ``val_episode_mse``), its predicted
    afd peak error on the held-out clips and its codec's floor (the codec's own reconstruction of the same targets)."""
    val, row = clips["val"], {}
    bar = tqdm(total=len(clips["train"]) + len(val), desc=f"open loop {name}", unit="clip")
    for split in ("train", "val"):
        chunks, fields = predict_clips(policy, clips[split])
        row[split] = mse(chunks, actions(clips[split]))
        if split == "val":
            row["val_episode_mse"] = episode_errors(chunks, actions(clips[split]), clips[split])
        bar.update(len(clips[split]))
        if split == "val" and fields is not None:
            row.update(afd_scores(val, fields))
    bar.close()
    if policy.model.codec is not None:
        row["codec_peak_error_px"] = codec_peak_error(policy.model.codec, [s for s in val if "afd" in s])
    return row
