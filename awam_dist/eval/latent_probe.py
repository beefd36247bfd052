"""How much of the task's target position a data set's frozen latents carry: a linear probe.

For every clip, the input is the latent slot of its current frame (RGB slot ``history_slots - 1``) and the target
is the peak (x, y, in pixels: :func:`awam_dist.data.targets.peak_positions`) of its first future frame's afd
field: the task object's or goal's position that the World has to predict and the Action Expert to reach. A ridge regression per task, fitted on the training
clips (robot and human) with its penalty chosen by cross-validation over training episodes, is scored on the
held-out ``val`` clips as the mean distance to the true peak, beside the per-task mean peak of the training clips.
Robot and human clips come from different cameras, so each (task, source) pair is probed on its own.
Two data sets built from the same episodes with other encoders (``tools/build_metaworld.py --frame-encoder``)
hold the same clips under the same keys, so their errors pair. The clips of one episode share a placement, so
the paired tests (Wilcoxon signed-rank) take one item per held-out episode and camera, its clips' mean error,
pooled over the tasks.
"""

from __future__ import annotations

import numpy as np

from awam_dist.data.targets import peak_positions
from awam_dist.eval.baselines import RIDGE_FOLDS, RIDGE_LAMBDAS, Ridge, cross_validated_penalty, episode_folds
from awam_dist.eval.metrics import episode_of, task_of, wilcoxon_paired

EXTRA_PENALTIES = (1e4, 1e5)  # beyond the action ridges' RIDGE_LAMBDAS: thousands of latent inputs per clip


def probe_rows(samples: list[dict], slot: int) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """(latents [N, C * h * w], peaks [N, 2] (x, y), the samples kept): clips whose first future frame has a field."""
    kept = [s for s in samples if "afd" in s and bool(s["meta"]["afd_valid"][0])]
    x = np.stack([s["rgb"][:, slot].float().numpy().ravel() for s in kept]) if kept else np.zeros((0, 0))
    peaks = [peak_positions(s["afd"][:1].float().numpy())[0] for s in kept]
    return x, np.asarray(peaks, np.float64).reshape(-1, 2), kept


def fit_probe(x: np.ndarray, y: np.ndarray, samples: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(input mean, input std, weights, penalty): ridge on standardised inputs and a bias (unpenalised), the
    penalty chosen by cross-validation over the training episodes (mean distance of the held-out fold)."""
    mean, std = x.mean(0), x.std(0) + 1e-6
    z = np.c_[(x - mean) / std, np.ones(len(x))]
    lam = cross_validated_penalty(z, y, episode_folds(samples, RIDGE_FOLDS), (*RIDGE_LAMBDAS, *EXTRA_PENALTIES),
                                  error=lambda predicted, target: np.linalg.norm(predicted - target, axis=1).mean())
    return mean, std, Ridge.solve(z, y, lam), lam


def group_of(sample: dict) -> str:
    """``task/source``: one camera's clips of one task."""
    return f"{task_of(sample)}/{sample['meta'].get('source', 'robot')}"


def probe(train: list[dict], val: list[dict], slot: int) -> dict:
    """Per task and source: the probe's and the mean peak's error on the val clips (pixels); each val clip's error
    (``clips``: key -> group, episode, both errors); the paired test of the two over the held-out episodes."""
    x, y, kept = probe_rows(train, slot)
    xv, yv, kept_val = probe_rows(val, slot)
    out = {"slot": slot, "tasks": {}, "clips": {}}
    for group in sorted({group_of(s) for s in kept_val}):
        rows = [i for i, s in enumerate(kept) if group_of(s) == group]
        held = [i for i, s in enumerate(kept_val) if group_of(s) == group]
        if len(rows) < 2:
            continue
        mean, std, w, lam = fit_probe(x[rows], y[rows], [kept[i] for i in rows])
        predicted = np.c_[(xv[held] - mean) / std, np.ones(len(held))] @ w
        errors = np.linalg.norm(predicted - yv[held], axis=1)
        baseline = np.linalg.norm(y[rows].mean(0) - yv[held], axis=1)
        out["tasks"][group] = {"probe_px": float(errors.mean()), "mean_peak_px": float(baseline.mean()),
                               "train_clips": len(rows), "val_clips": len(held),
                               "val_episodes": len({episode_of(kept_val[i]) for i in held}), "penalty": float(lam)}
        out["clips"].update({kept_val[i]["__key__"]: {"group": group, "episode": episode_of(kept_val[i]),
                                                      "error_px": float(e), "mean_peak_px": float(b)}
                             for i, e, b in zip(held, errors, baseline)})
    out["against_mean_peak"] = wilcoxon_paired(*episode_means(out["clips"], out["clips"], "error_px", "mean_peak_px"))
    return out


def episode_means(a: dict, b: dict, key_a: str = "error_px", key_b: str = "error_px") -> tuple[list, list]:
    """Per (group, episode), the mean of clip errors ``a[key][key_a]`` and ``b[key][key_b]`` over the clips both
    scored (``a``, ``b``: a probe's ``clips``)."""
    items: dict[tuple[str, str], tuple[list, list]] = {}
    for key, clip in a.items():
        other = b.get(key)
        if other is None:
            continue
        pair = items.setdefault((clip["group"], clip["episode"]), ([], []))
        pair[0].append(clip[key_a])
        pair[1].append(other[key_b])
    return [float(np.mean(p[0])) for p in items.values()], [float(np.mean(p[1])) for p in items.values()]


def compare(a: dict, b: dict) -> dict:
    """The Wilcoxon test of two probes' errors over the held-out episodes (per episode and camera, pooled over the
    tasks; the clips both scored, matched by key)."""
    return wilcoxon_paired(*episode_means(a["clips"], b["clips"]))
