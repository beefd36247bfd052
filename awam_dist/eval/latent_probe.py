"""How much of the task's target position a data set's frozen latents carry: a linear probe.

For every clip, the input is the latent slot of its current frame (RGB slot ``history_slots - 1``) and the target
is the peak (row, column, in pixels) of its first future frame's afd field: the task object's or goal's position
that the World has to predict and the Action Expert to reach. A ridge regression per task, fitted on the training
clips (robot and human) with its penalty chosen by cross-validation over training episodes, is scored on the
held-out ``val`` clips as the mean distance to the true peak, beside the per-task mean peak of the training clips.
Robot and human clips come from different cameras, so each (task, source) pair is probed on its own.
Two data sets built from the same episodes with other encoders (``tools/build_metaworld.py --frame-encoder``)
hold the same clips under the same keys, so their errors pair clip by clip (Wilcoxon signed-rank).
"""

from __future__ import annotations

import numpy as np

from awam_dist.eval.baselines import RIDGE_FOLDS, RIDGE_LAMBDAS, Ridge, episode_folds
from awam_dist.eval.metrics import task_of, wilcoxon_paired


def probe_rows(samples: list[dict], slot: int) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """(latents [N, C * h * w], peaks [N, 2], the samples kept): clips whose first future frame has a field."""
    kept = [s for s in samples if "afd" in s and bool(s["meta"]["afd_valid"][0])]
    x = np.stack([s["rgb"][:, slot].float().numpy().ravel() for s in kept]) if kept else np.zeros((0, 0))
    peaks = []
    for s in kept:
        field = s["afd"][0].float().numpy()
        peaks.append(np.unravel_index(int(field.argmax()), field.shape))
    return x, np.asarray(peaks, np.float64).reshape(-1, 2), kept


def fit_probe(x: np.ndarray, y: np.ndarray, samples: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(input mean, input std, weights, penalty): ridge on standardised inputs and a bias (unpenalised), the
    penalty chosen by cross-validation over the training episodes (mean distance of the held-out fold)."""
    mean, std = x.mean(0), x.std(0) + 1e-6
    z = np.c_[(x - mean) / std, np.ones(len(x))]
    folds = episode_folds(samples, RIDGE_FOLDS)
    present = np.unique(folds)
    lam = 1.0
    if len(present) > 1:
        errors = {c: np.mean([np.linalg.norm(z[folds == k] @ Ridge.solve(z[folds != k], y[folds != k], c)
                                             - y[folds == k], axis=1).mean() for k in present])
                  for c in (*RIDGE_LAMBDAS, 1e4, 1e5)}
        lam = min(errors, key=errors.get)
    return mean, std, Ridge.solve(z, y, lam), lam


def group_of(sample: dict) -> str:
    """``task/source``: one camera's clips of one task."""
    return f"{task_of(sample)}/{sample['meta'].get('source', 'robot')}"


def probe(train: list[dict], val: list[dict], slot: int) -> dict:
    """Per task and source: the probe's and the mean peak's error on the val clips (pixels), and each val clip's error."""
    x, y, kept = probe_rows(train, slot)
    xv, yv, kept_val = probe_rows(val, slot)
    tasks = sorted({group_of(s) for s in kept_val})
    out = {"slot": slot, "tasks": {}, "clips": {}}
    for task in tasks:
        rows = [i for i, s in enumerate(kept) if group_of(s) == task]
        held = [i for i, s in enumerate(kept_val) if group_of(s) == task]
        if len(rows) < 2:
            continue
        mean, std, w, lam = fit_probe(x[rows], y[rows], [kept[i] for i in rows])
        predicted = np.c_[(xv[held] - mean) / std, np.ones(len(held))] @ w
        errors = np.linalg.norm(predicted - yv[held], axis=1)
        baseline = np.linalg.norm(y[rows].mean(0) - yv[held], axis=1)
        out["tasks"][task] = {"probe_px": float(errors.mean()), "mean_peak_px": float(baseline.mean()),
                              "train_clips": len(rows), "val_clips": len(held), "penalty": float(lam),
                              "against_mean_peak": wilcoxon_paired(errors, baseline)}
        out["clips"].update({kept_val[i]["__key__"]: {"task": task, "error_px": float(e)}
                             for i, e in zip(held, errors)})
    return out


def compare(a: dict, b: dict) -> dict:
    """Per task and source, the Wilcoxon test of two probes' errors on the val clips both scored (matched by key)."""
    result = {}
    for task in sorted(set(a["tasks"]) & set(b["tasks"])):
        keys = [k for k, clip in a["clips"].items() if clip["task"] == task and k in b["clips"]]
        result[task] = wilcoxon_paired([a["clips"][k]["error_px"] for k in keys],
                                       [b["clips"][k]["error_px"] for k in keys])
    return result
