"""Flow matching: interpolation, velocity targets, time sampling and shift, the Euler integrator.

Convention (Wan2.2 / rectified flow): tau = 0 is clean data y0, tau = 1 is pure noise eps,
y_tau = (1 - tau) y0 + tau eps, and the model predicts the velocity d y / d tau = eps - y0.
Sampling therefore integrates from tau = 1 down to tau = 0.
"""

from __future__ import annotations

from collections.abc import Callable

import torch


def shift_tau(tau: torch.Tensor, shift: float) -> torch.Tensor:
    """Timestep shift s tau / (1 + (s - 1) tau); s > 1 spends more time at high noise."""
    if shift == 1.0:
        return tau
    return shift * tau / (1 + (shift - 1) * tau)


def unshift_tau(tau: torch.Tensor, shift: float) -> torch.Tensor:
    """The inverse of :func:`shift_tau`: the uniform time that the shift maps to ``tau``."""
    if shift == 1.0:
        return tau
    return tau / (shift - (shift - 1) * tau)


def sample_tau(batch: int, shift: float = 1.0, generator: torch.Generator | None = None,
               device: torch.device | str | None = None) -> torch.Tensor:
    """tau ~ U(0, 1) per sample [batch] (fp32), then shifted."""
    return shift_tau(torch.rand(batch, generator=generator, device=device), shift)


def _expand(tau: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return tau.reshape(-1, *([1] * (like.dim() - 1))).to(like.dtype)


def interpolate(y0: torch.Tensor, noise: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """y_tau = (1 - tau) y0 + tau eps, tau [B] broadcast over the other dims."""
    t = _expand(tau, y0)
    return (1 - t) * y0 + t * noise


def velocity_target(y0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    return noise - y0


def flow_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None,
              mask: torch.Tensor | None = None) -> torch.Tensor:
    """MSE normalised per entry (mean over every element), in fp32. With ``weight`` [B] (per sample, the first
    dimension): each sample's mean times its weight, averaged over B, so a weight-0 sample adds nothing (no
    gradient) and weights of one give the plain mean up to rounding. With ``mask`` (0/1, broadcastable to the error:
    [B, 1, d] for the action's dimensions that a sample's layout fills) a sample's mean is over its masked-in entries
    only, so a masked-out entry adds nothing either."""
    error = (pred.float() - target.float()).pow(2)
    if mask is not None:
        mask = mask.float().expand_as(error).flatten(1)
        per_sample = (error.flatten(1) * mask).sum(1) / mask.sum(1).clamp_min(1)
        return (per_sample if weight is None else per_sample * weight.float()).sum() / error.shape[0]
    if weight is None:
        return error.mean()
    return (error.flatten(1).mean(1) * weight.float()).sum() / error.shape[0]


def sample_weights(*weights: torch.Tensor | None) -> torch.Tensor | None:
    """The product of the per-sample weights given (None: no weighting)."""
    given = [w for w in weights if w is not None]
    if not given:
        return None
    out = given[0]
    for w in given[1:]:
        out = out * w
    return out


def euler_schedule(steps: int, shift: float = 1.0, start: float = 1.0, device=None) -> torch.Tensor:
    """steps + 1 decreasing times from ``start`` to 0: uniform in the unshifted time, then shifted.

    The first time is ``start`` itself for every shift (the uniform grid starts at
    ``unshift_tau(start)``), so a state noised to ``start`` is evaluated at ``start``.
    """
    begin = float(unshift_tau(torch.tensor(start, dtype=torch.float64), shift))
    taus = shift_tau(torch.linspace(begin, 0.0, steps + 1, dtype=torch.float64), shift)
    taus[0] = start  # exact, not start up to the round trip
    return taus.to(device=device, dtype=torch.float32)


def euler_integrate(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], y: torch.Tensor,
                    steps: int, shift: float = 1.0, start: float = 1.0) -> torch.Tensor:
    """Integrate dy/dtau = velocity(y, tau [B]) from tau = ``start`` to 0 in ``steps`` Euler steps."""
    taus = euler_schedule(steps, shift, start, device=y.device)
    for tau, tau_next in zip(taus[:-1], taus[1:]):
        t = tau.expand(y.shape[0])
        y = y + (tau_next - tau) * velocity(y, t)
    return y
