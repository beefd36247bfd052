"""Normalisation statistics of robot data sets: computing, writing, loading, and applying them.

**Statistics** (:func:`write_stats` / :func:`load_stats`): one JSON file beside a data set's
shards, ``{"normalization": "mean_std", "datasets": {name: {"action": {"mean": [d_A],
"std": [d_A]}, "state": {"mean": [d_s], "std": [d_s]}, "count": n, "layout": {...}}}}``, per dimension
(the action's statistics pool all chunk steps; ``layout``, where the builder mapped the source's vectors into the
model's, is that mapping: data/layout.py). A padded state dimension (``state_valid`` False in the sample's meta) is
zero after normalisation. A robot sample is normalised on load as
``(x - mean) / std`` with the entry named by its ``meta.json`` ``dataset``; a std below
1e-6 (a constant dimension) is replaced by 1, so that dimension is only centred. Without
statistics, action and state are used as stored (builders may store normalised values).
Mean/std rather than min/max because the flow-matching noise is a unit Gaussian and one
outlier would squash a min/max range.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from awam_dist.config import ModelConfig
from awam_dist.files import write_text_atomically

STATS_FORMAT = "mean_std"
MIN_STD = 1e-6


class StatsError(ValueError):
    """Normalisation statistics are malformed or lack a data set that the shards name."""


def compute_stats(action: np.ndarray, state: np.ndarray) -> dict:
    """One data set's entry from its raw actions ``[N, chunk, d_A]`` (or ``[N, d_A]``) and states ``[N, d_s]``."""
    def moments(x: np.ndarray) -> dict:
        x = np.asarray(x, dtype=np.float64)
        x = x.reshape(-1, x.shape[-1])
        return {"mean": x.mean(0).tolist(), "std": x.std(0).tolist()}

    return {"action": moments(action), "state": moments(state), "count": int(np.asarray(state).shape[0])}


def write_stats(path: str | Path, stats: Mapping[str, Mapping]) -> None:
    """Write ``{data set name: entry}`` (entries as from :func:`compute_stats`) to ``path``, atomically."""
    datasets = {}
    for name, entry in stats.items():
        datasets[str(name)] = {part: {"mean": [float(v) for v in entry[part]["mean"]],
                                      "std": [float(v) for v in entry[part]["std"]]} for part in ("action", "state")}
        if "count" in entry:
            datasets[str(name)]["count"] = int(entry["count"])
        if entry.get("layout"):  # the source's state/action layout (data/layout.py): the policy serves it
            datasets[str(name)]["layout"] = entry["layout"]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_text_atomically(path, json.dumps({"normalization": STATS_FORMAT, "datasets": datasets}, indent=1))


def load_stats(paths: str | Path | Sequence[str | Path]) -> dict[str, dict]:
    """``{data set name: entry}`` from one statistics file or several (a name may appear in only one)."""
    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    merged: dict[str, dict] = {}
    for path in paths:
        try:
            raw = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise StatsError(f"cannot read normalisation statistics {path}: {exc}") from None
        if not isinstance(raw, dict) or raw.get("normalization") != STATS_FORMAT or not isinstance(
                raw.get("datasets"), dict):
            raise StatsError(f"{path} is not a statistics file (expected normalization '{STATS_FORMAT}' and "
                             "a 'datasets' mapping)")
        for name, entry in raw["datasets"].items():
            if name in merged:
                raise StatsError(f"data set '{name}' has statistics in more than one file ({path})")
            merged[name] = entry
    return merged


class Normalizer:
    """Applies per-data-set mean/std to a robot sample's action and state (see the module docstring)."""

    def __init__(self, stats: Mapping[str, Mapping], cfg: ModelConfig):
        self.tables = {}
        dims = {"action": cfg.action.action_dim, "state": cfg.action.state_dim}
        for name, entry in stats.items():
            table = {}
            for part, dim in dims.items():
                try:
                    mean = torch.tensor(entry[part]["mean"], dtype=torch.float32)
                    std = torch.tensor(entry[part]["std"], dtype=torch.float32)
                except (KeyError, TypeError, ValueError) as exc:
                    raise StatsError(f"statistics of data set '{name}' lack {part} mean/std ({exc})") from None
                if mean.shape != (dim,) or std.shape != (dim,):
                    raise StatsError(f"statistics of data set '{name}': {part} mean/std must have {dim} entries, "
                                     f"got {list(mean.shape)} and {list(std.shape)}")
                if not (torch.isfinite(mean).all() and torch.isfinite(std).all()) or (std < 0).any():
                    raise StatsError(f"statistics of data set '{name}': {part} mean/std must be finite, std >= 0")
                table[part] = (mean, torch.where(std < MIN_STD, torch.ones_like(std), std))
            self.tables[name] = table

    def moments(self, dataset: str | None = None) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """``{'action' | 'state': (mean, std)}`` of ``dataset``, which may be left out when there is only one."""
        if dataset is None:
            if len(self.tables) != 1:
                raise StatsError(f"the statistics cover {len(self.tables)} data sets "
                                 f"({', '.join(sorted(self.tables)) or 'none'}); name one")
            dataset = next(iter(self.tables))
        if dataset not in self.tables:
            raise StatsError(f"no normalisation statistics for data set '{dataset}' (statistics cover: "
                             f"{', '.join(sorted(self.tables)) or 'nothing'})")
        return self.tables[dataset]

    def __call__(self, sample: dict) -> dict:
        for part, (mean, std) in self.moments(sample["meta"]["dataset"]).items():
            if part in sample:
                sample[part] = (sample[part] - mean) / std
        valid = sample["meta"].get("state_valid")
        if valid is not None and "state" in sample:  # padded state dimensions are masked at the input
            sample["state"] = torch.where(torch.tensor(valid, dtype=torch.bool), sample["state"],
                                          torch.zeros_like(sample["state"]))
        return sample


def resolve_stats(stats) -> dict | None:
    """None, a statistics file, a list of them, or an already loaded mapping."""
    if stats is None or isinstance(stats, Mapping):
        return None if stats is None else dict(stats)
    if isinstance(stats, (str, Path)) and not str(stats):
        return None
    return load_stats(stats)
