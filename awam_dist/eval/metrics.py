"""What the benchmark measures: action MSE, the afd peak error of predicted fields, success rates with their 95%
Wilson intervals, the exact McNemar test of two policies on the same episodes, and the Wilcoxon signed-rank test of
two predictors' errors on the same clips or frames (scipy.stats)."""

from __future__ import annotations

import numpy as np
from scipy import stats

from awam_dist.data.targets import peak_distances


def task_of(sample: dict) -> str:
    return str(sample["meta"]["task"])


def mse(predicted: np.ndarray, target: np.ndarray) -> float:
    return float(np.mean((np.asarray(predicted) - target) ** 2))


def episode_of(sample: dict) -> str:
    return str(sample["meta"].get("episode", ""))


def grouped(samples: list[dict], values, key=episode_of) -> dict[str, list]:
    """``values`` (one per sample, in order) grouped by ``key`` of their samples (default the episode), groups in
    order of appearance."""
    out: dict[str, list] = {}
    for s, v in zip(samples, values):
        out.setdefault(key(s), []).append(v)
    return out


def episode_errors(predicted: np.ndarray, target: np.ndarray, samples: list[dict]) -> dict[str, float]:
    """Per episode, the mean squared error over its clips: the unit of the open loop's paired tests, since an
    episode's clips overlap in time (each frame is a future frame of several) and are not independent."""
    diff = (np.asarray(predicted, dtype=np.float64) - target) ** 2
    per_clip = diff.reshape(len(diff), -1).mean(axis=1)
    return {k: round(float(np.mean(v)), 6) for k, v in grouped(samples, per_clip).items()}


def peak_summary(errors: list[float]) -> dict:
    """The mean peak error (the issue's figure) and the median: a flat predicted field puts its argmax anywhere,
    often on the border, and such frames dominate the mean while the median shows where the peaks usually land."""
    if not errors:
        return {"afd_peak_error_px": None}
    return {"afd_peak_error_px": float(np.mean(errors)), "afd_peak_error_median_px": float(np.median(errors))}


def afd_scores(samples: list[dict], predicted) -> dict:
    """The peak errors (:func:`~awam_dist.data.targets.peak_distances`) of predicted fields (``predicted``: one
    [T, H, W] array per sample, in order) on the samples' frames with a field: :func:`peak_summary` of them all,
    and per task the mean error (``afd_peak_error_tasks_px``) and the number of frames scored
    (``afd_frames_tasks``): a task with few frames with a field and large errors (button-press: the gripper covers
    the button) moves the mean a lot."""
    with_field = [(s, f) for s, f in zip(samples, predicted) if "afd" in s]
    # one (sample, error) per scored frame
    frames = [(s, e) for s, f in with_field for e in peak_distances(f, s["afd"].numpy(), s["meta"].get("afd_valid"))]
    owners, errors = [s for s, _ in frames], [e for _, e in frames]
    summary = peak_summary(errors)
    # per episode (the paired test's unit: an episode's clips share frames)
    summary["afd_episode_errors_px"] = {k: round(float(np.mean(v)), 4) for k, v in grouped(owners, errors).items()}
    by_task = {task_of(s): [] for s, _ in with_field} | grouped(owners, errors, task_of)  # a task with no frame: []
    summary["afd_peak_error_tasks_px"] = {t: float(np.mean(e)) if e else None for t, e in by_task.items()}
    summary["afd_frames_tasks"] = {t: len(e) for t, e in by_task.items()}
    return summary


def codec_peak_error(codec, samples: list[dict], batch: int = 32) -> float | None:
    """The afd peak error of the trained codec's own reconstruction of the targets: the floor that the predicted
    World's afd (decoded by the same codec) can reach."""
    import torch

    reconstructions, dtype = [], next(codec.parameters()).dtype
    with torch.inference_mode():
        for start in range(0, len(samples), batch):
            part = torch.stack([s["afd"] for s in samples[start:start + batch]]).to(dtype)
            reconstructions += list(codec.decode(codec.encode(part)).float().numpy())
    return afd_scores(samples, reconstructions)["afd_peak_error_px"]


def success_interval(successes: int, episodes: int, confidence: float = 0.95) -> list[float] | None:
    """The Wilson score interval of a success rate (scipy's ``binomtest(...).proportion_ci``); None for no
    episodes."""
    if episodes <= 0:
        return None
    ci = stats.binomtest(int(successes), int(episodes)).proportion_ci(confidence_level=confidence, method="wilson")
    return [float(ci.low), float(ci.high)]


def mcnemar_exact(a, b) -> dict:
    """The exact McNemar test of two policies' paired outcomes (``a[i]``, ``b[i]``: success of each on episode i,
    the same placement and seeds): a two-sided binomial test of the discordant pairs at p = 1/2. ``a_only``: the
    episodes that only ``a`` solved; ``p`` is 1 when no episode tells them apart."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"paired outcomes of different lengths: {a.shape} and {b.shape}")
    a_only, b_only = int((a & ~b).sum()), int((~a & b).sum())
    p = stats.binomtest(a_only, a_only + b_only, 0.5).pvalue if a_only + b_only else 1.0
    return {"n": int(a.size), "a_only": a_only, "b_only": b_only, "p": float(p)}


def wilcoxon_paired(a, b) -> dict:
    """The two-sided Wilcoxon signed-rank test of two predictors' errors on the same items (``a[i]``, ``b[i]``: the
    error of each on item i, an episode in the benchmark). ``a_lower``/``b_lower`` count the items where each erred
    less; ``lower`` names the side whose errors rank lower (from the signed ranks, as the test reads them: the
    median can be 0 where the test is not), None when no item tells them apart, and then ``p`` is 1. scipy drops
    the tied items (``zero_method="wilcox"``): ``n`` counts every item, ``untied`` those the test used."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired errors of different shapes: {a.shape} and {b.shape}")
    diff = a - b
    untied = diff[diff != 0]
    ranks = stats.rankdata(np.abs(untied))
    below, above = float(ranks[untied < 0].sum()), float(ranks[untied > 0].sum())
    p = float(stats.wilcoxon(a, b).pvalue) if untied.size else 1.0
    return {"n": int(a.size), "untied": int(untied.size), "a_lower": int((diff < 0).sum()),
            "b_lower": int((diff > 0).sum()), "median_difference": float(np.median(diff)) if a.size else 0.0,
            "lower": None if below == above else ("a" if below > above else "b"), "p": p}


def paired_by_key(a: dict, b: dict) -> tuple[list[float], list[float]]:
    """Two predictors' errors by item key (an episode's name), in a's order; refuses two that scored other items
    (a test of other episodes is not paired)."""
    if sorted(a) != sorted(b):
        raise ValueError("the two predictors scored different episodes: a paired test needs the same ones")
    return [a[k] for k in a], [b[k] for k in a]


def paired_outcomes(a: list[dict], b: list[dict]) -> tuple[list[bool], list[bool]]:
    """The success of two policies on the episodes they share, matched by (task, episode index, split, placement),
    in a's order; refuses two lists that do not hold the same episodes (a comparison of other placements is not
    paired)."""
    key = lambda e: (e["task"], int(e["episode"]), e.get("split", ""), e.get("placement", ""))  # noqa: E731
    by_key = {key(e): bool(e["success"]) for e in b}
    if sorted(by_key) != sorted(key(e) for e in a):
        raise ValueError("the two policies ran different episodes: a paired test needs the same ones")
    return [bool(e["success"]) for e in a], [by_key[key(e)] for e in a]
