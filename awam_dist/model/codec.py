"""Scalar Affordance codec: 12 future affordance fields <-> 3 latent slots on the latent grid.

The fields are values in [0, 1] at full frame size. Each latent slot holds the
``frames_per_slot`` consecutive fields of one future latent slot as input channels; a stack
of stride-2 convolutions brings them to the latent grid, and the latent is RMS-normalised
over channels so that it has the unit scale the flow's Gaussian noise assumes. The decoder
mirrors it with transposed convolutions and a linear output: the codec trains with the
reconstruction MSE on that output, and :meth:`decode` clamps it to [0, 1]. (A sigmoid output
collapses: the fields are mostly empty, the sigmoid saturates at 0 there, and its vanishing
gradient never lets the small peak be learned; on the toy MetaWorld fields the peak error of
a sigmoid codec stayed at 44 px, the linear one reached 1.1 px in 300 updates.) The codec's
(detached) latent is the afd stream's flow target.

The fields are mostly empty, so the RMS-normalised latent is mostly one constant code, the empty
field's: on the policy benchmark's fields 91% of its variance is that constant, and what tells one
field from another has an RMS of 0.39. Under unit Gaussian noise that structure is drowned from
tau of about 0.3 on, and the World sampled from noise predicted nearly flat fields (maximum
0.02-0.09 where the targets reach 1). So the target is the latent minus the empty field's code (the
encoder's output for an all-zero field, with the current weights), divided by the RMS of that
difference on the data: Stable Diffusion's VAE scaling factor, with the empty code as the mean.
:meth:`decode` inverts it, so the reconstruction is unchanged (``model.codec.centre_and_scale:
false`` keeps the RMS-normalised latent itself).

The scale is **measured, never typed**: the trainer measures it on the training clips of the last
codec-calibration update (the ``afd_latent_rms`` of that step, over every rank's micro-batches) and
stores it in the buffer ``measured_scale``, so it travels in the model's weights: checkpoints,
exports and bundles, from which Stage II and inference read it. Until it is measured (0) the
scale is 1. ``model.codec.latent_scale`` (a number) overrides it, with a warning.
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F
from torch import nn

from awam_dist.config import ModelConfig
from awam_dist.model.flow import flow_loss

log = logging.getLogger(__name__)


class AffordanceCodec(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.slots = cfg.future_slots
        self.frames = cfg.frames_per_slot
        widths = list(cfg.codec.channels)
        latent = cfg.codec.latent_channels

        down: list[nn.Module] = [nn.Conv2d(self.frames, widths[0], 3, padding=1), nn.SiLU()]
        for i, width in enumerate(widths):
            down += [nn.Conv2d(widths[max(i - 1, 0)], width, 4, stride=2, padding=1), nn.SiLU()]
        down.append(nn.Conv2d(widths[-1], latent, 1))
        self.encoder = nn.Sequential(*down)

        up: list[nn.Module] = [nn.Conv2d(latent, widths[-1], 3, padding=1), nn.SiLU()]
        for i in reversed(range(len(widths))):
            up += [nn.ConvTranspose2d(widths[i], widths[max(i - 1, 0)], 4, stride=2, padding=1), nn.SiLU()]
        up.append(nn.Conv2d(widths[0], self.frames, 3, padding=1))
        self.decoder = nn.Sequential(*up)
        self.centred = cfg.codec.centre_and_scale
        self.override = cfg.codec.latent_scale
        if self.override is not None:
            log.warning("model.codec.latent_scale=%g overrides the afd latent scale that codec calibration measures "
                        "(and that checkpoints carry); leave it null to use the measured one", self.override)
        self.register_buffer("measured_scale", torch.zeros(()))  # 0: not measured yet
        self.field_size = (cfg.image_height, cfg.image_width)

    def reset_buffers(self) -> None:
        """A fresh model's buffers (the engine materialises a model built on the meta device)."""
        self.measured_scale.zero_()

    def latent_scale(self) -> torch.Tensor | float:
        """The scale of the afd target: the override, else the measured one (1 until measured)."""
        if self.override is not None:
            return self.override
        return torch.where(self.measured_scale > 0, self.measured_scale, torch.ones_like(self.measured_scale))

    @torch.no_grad()
    def set_measured_scale(self, scale: torch.Tensor) -> None:
        """Store the measured scale (a device scalar; no host read), kept above 1e-6."""
        self.measured_scale.copy_(scale.clamp(min=1e-6))

    def init_parameters(self, name: str, module: nn.Module) -> None:
        """PyTorch's default convolution initialisation of one module's own parameters."""
        if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
            module.reset_parameters()

    def encode(self, fields: torch.Tensor) -> torch.Tensor:
        """fields [B, T, H, W] in [0, 1] (T = slots * frames_per_slot) -> latent [B, C_afd, slots, h, w]."""
        normalised, empty = self._encode(fields, with_empty=self.centred)
        return self._target(normalised, empty)

    def _encode(self, fields: torch.Tensor, with_empty: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(the RMS-normalised latent [B, C_afd, slots, h, w], and with ``with_empty`` the empty field's code
        [1, C_afd, 1, h, w], which broadcasts over batch and slots) from one encoder pass: the all-zero slot rides
        along as one more sample."""
        b, t, h, w = fields.shape
        if t != self.slots * self.frames:
            raise ValueError(f"expected {self.slots * self.frames} affordance fields, got {t}")
        x = fields.to(self.encoder[0].weight.dtype).reshape(b * self.slots, self.frames, h, w)
        if with_empty:
            x = torch.cat([x, x.new_zeros(1, *x.shape[1:])])
        z = self._normalised(self.encoder(x))
        empty = z[-1:, :, None] if with_empty else None
        return z[:b * self.slots].unflatten(0, (b, self.slots)).transpose(1, 2), empty

    def _target(self, normalised: torch.Tensor, empty: torch.Tensor | None) -> torch.Tensor:
        return (normalised - empty) / self.latent_scale() if self.centred else normalised

    @staticmethod
    def _normalised(z: torch.Tensor) -> torch.Tensor:
        return F.rms_norm(z.float().transpose(1, -1), (z.shape[1],)).transpose(1, -1).type_as(z)

    def empty_code(self) -> torch.Tensor:
        """The RMS-normalised latent of an all-zero slot, [1, C_afd, 1, h, w] (it broadcasts over batch and slots)."""
        weight = self.encoder[0].weight
        empty = torch.zeros(1, self.frames, *self.field_size, dtype=weight.dtype, device=weight.device)
        return self._normalised(self.encoder(empty))[:, :, None]

    def _decode_linear(self, latent: torch.Tensor, empty: torch.Tensor | None = None) -> torch.Tensor:
        b = latent.shape[0]
        if self.centred:
            latent = latent * self.latent_scale() + (self.empty_code() if empty is None else empty)
        x = latent.transpose(1, 2).flatten(0, 1).to(self.decoder[0].weight.dtype)
        fields = self.decoder(x)
        return fields.reshape(b, self.slots * self.frames, *fields.shape[-2:])

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """latent [B, C_afd, slots, h, w] -> fields [B, T, H, W] in [0, 1]."""
        return self._decode_linear(latent).clamp(0, 1)

    def forward(self, fields: torch.Tensor, structure: bool = False, reconstruct: bool = True,
                weight: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """(latent, reconstruction MSE) of a batch of fields; called as a module so FSDP hooks run. With ``structure``
        a third value, detached: the RMS of the RMS-normalised latent's deviation from the empty field's code
        (before any scaling), what codec calibration measures as the scale (module docstring). The encoder runs once, the empty field's slot included. ``reconstruct=False`` skips the decoder (a
        frozen codec's targets in Stage II) and returns None for the MSE. ``weight`` [B] weighs each sample's
        MSE and its share of the structure (flow.flow_loss): 0 for a clip without an annotated field."""
        normalised, empty = self._encode(fields, with_empty=structure or self.centred)
        latent = self._target(normalised, empty)
        rec = flow_loss(self._decode_linear(latent, empty), fields, weight) if reconstruct else None
        if not structure:
            return latent, rec
        deviation = (normalised - empty).detach().float().pow(2).flatten(1).mean(1)
        if weight is not None:
            deviation = deviation * weight / weight.float().mean().clamp(min=1e-12)
        return latent, rec, deviation.mean().sqrt()
