"""The trivial answers a trained policy must beat, fitted on the training clips only: the per-task mean chunk and
field, and ridge regressions of the chunk on the policy's own inputs (state, task, and optionally the history RGB
latents the model reads)."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np

from awam_dist.eval.metrics import task_of
from awam_dist.files import write_bytes_atomically

RIDGE_LAMBDAS = (0.1, 1.0, 10.0, 100.0, 1000.0)  # chosen by cross-validation on training episodes, never on held-out
RIDGE_FOLDS = 5
# the linear baselines, by report key: (label, whether it also reads the history RGB latents the model sees)
RIDGES = {"ridge": ("ridge(state, task)", False), "ridge_latents": ("ridge(state, task, latents)", True)}


def feature_rows(states: np.ndarray, names: list[str], tasks: list[str], latents: np.ndarray | None = None
                 ) -> np.ndarray:
    """[flattened latents, normalised state, one-hot task, 1] per row; ``latents`` [N, C, S, h, w] (the slots to
    read) or None."""
    parts = [np.asarray(states, np.float64), np.eye(len(tasks))[[tasks.index(n) for n in names]],
             np.ones((len(names), 1))]
    if latents is not None:
        parts.insert(0, np.asarray(latents, np.float64).reshape(len(names), -1))
    return np.concatenate(parts, axis=1)


def features(samples: list[dict], tasks: list[str], history: int = 0) -> np.ndarray:
    """:func:`feature_rows` of stored clips, with the first ``history`` latent slots of their RGB when > 0."""
    latents = np.stack([s["rgb"][:, :history].float().numpy() for s in samples]) if history else None
    return feature_rows(np.stack([s["state"].numpy() for s in samples]), [task_of(s) for s in samples], tasks,
                        latents)


def actions(samples: list[dict]) -> np.ndarray:
    return np.stack([s["action"].numpy() for s in samples])  # [N, T_A, d_A], normalised


def episode_folds(samples: list[dict], folds: int) -> np.ndarray:
    """A fold index per clip, whole episodes per fold (clips of one episode share frames); with fewer episodes than
    ``folds``, one fold per episode."""
    names = [str(s["meta"].get("episode", i)) for i, s in enumerate(samples)]
    order = {name: i % folds for i, name in enumerate(sorted(set(names)))}
    return np.array([order[n] for n in names])


class Ridge:
    """Ridge regression of the normalised chunk on :func:`features` (the bias unpenalised): on [state, task], or with
    ``history`` > 0 also on the history RGB latents, the model's own visual input (a linear policy on the same
    inputs). ``lam`` None chooses the penalty from RIDGE_LAMBDAS by cross-validation over the training episodes (with
    a single episode there is nothing to hold out, and it takes 1). With ``cache`` (a folder) the fit is kept there
    as ``FIT_KEY.npz`` and read back by the next process that fits the same inputs (a whole run's side job and its
    report), so both use the same weights."""

    def __init__(self, samples: list[dict], tasks: list[str], lam: float | None = None, history: int = 0,
                 cache: Path | None = None):
        x, y = features(samples, tasks, history), actions(samples)
        self.tasks, self.shape, self.history = tasks, y.shape[1:], history
        y = y.reshape(len(y), -1)
        folds = episode_folds(samples, RIDGE_FOLDS)
        # what the fit depends on, exactly (the weights themselves differ in rounding with the BLAS thread count)
        digest = hashlib.sha256(np.ascontiguousarray(x).tobytes() + np.ascontiguousarray(y).tobytes() +
                                folds.tobytes())
        digest.update(json.dumps([tasks, history, lam, RIDGE_LAMBDAS]).encode())
        self.fit_key = digest.hexdigest()[:16]
        kept = cache / f"{self.fit_key}.npz" if cache is not None else None
        if kept is not None and kept.is_file():
            with np.load(kept, allow_pickle=False) as saved:
                self.lam, self.w = float(saved["lam"]), saved["w"]
            return
        self.lam = cross_validated_penalty(x, y, folds) if lam is None else lam
        self.w = self.solve(x, y, self.lam)
        if kept is not None:  # a new file, renamed into place: a hard-linked copy of the data set keeps its own
            kept.parent.mkdir(parents=True, exist_ok=True)
            buffer = io.BytesIO()
            np.savez(buffer, lam=np.float64(self.lam), w=self.w)
            write_bytes_atomically(kept, buffer.getvalue())

    @staticmethod
    def solve(x: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
        penalty = lam * np.eye(x.shape[1])
        penalty[-1, -1] = 0.0
        return np.linalg.solve(x.T @ x + penalty, x.T @ y)

    def predict(self, samples: list[dict]) -> np.ndarray:
        return (features(samples, self.tasks, self.history) @ self.w).reshape(-1, *self.shape)

    def predict_one(self, state: np.ndarray, task: str, latents: np.ndarray | None = None) -> np.ndarray:
        """The chunk for one observation: normalised state, task and (with ``history``) RGB latents [C, S, h, w]."""
        read = np.asarray(latents)[None, :, :self.history] if self.history else None
        return (feature_rows(np.asarray(state)[None], [task], self.tasks, read) @ self.w).reshape(self.shape)


def cross_validated_penalty(x: np.ndarray, y: np.ndarray, folds: np.ndarray, candidates=RIDGE_LAMBDAS,
                            error=lambda predicted, target: np.mean((predicted - target) ** 2)) -> float:
    """The ridge penalty of ``candidates`` whose fits on the other folds have the lowest mean ``error`` on each held-out
    fold (:meth:`Ridge.solve`, the last column of ``x`` the unpenalised bias); 1.0 when fewer than two folds hold
    rows (one episode: nothing to hold out; the empty folds of fewer episodes than folds score nothing)."""
    present = np.unique(folds)
    if len(present) < 2:
        return 1.0
    errors = {c: np.mean([error(x[folds == k] @ Ridge.solve(x[folds != k], y[folds != k], c), y[folds == k])
                          for k in present]) for c in candidates}
    return min(errors, key=errors.get)


def task_means(samples: list[dict], tasks: list[str]) -> dict[str, np.ndarray]:
    """The mean training chunk per task that has robot clips (a task only human clips cover has none to average)."""
    y = actions(samples)
    return {t: y[[task_of(s) == t for s in samples]].mean(axis=0) for t in tasks
            if any(task_of(s) == t for s in samples)}


def mean_fields(samples: list[dict], tasks: list[str]) -> dict[str, np.ndarray]:
    """Per task and future frame, the mean training field over clips where that frame has a field (tasks without
    such robot clips have none)."""
    out = {}
    for t in tasks:
        rows = [s for s in samples if task_of(s) == t and "afd" in s]
        if not rows:
            continue
        fields = np.stack([s["afd"].numpy() for s in rows])  # [N, T, H, W]
        valid = np.stack([np.asarray(s["meta"].get("afd_valid", [True] * fields.shape[1]), bool) for s in rows])
        weight = valid[..., None, None].astype(np.float64)
        out[t] = (fields * weight).sum(0) / np.maximum(weight.sum(0), 1.0)
    return out
