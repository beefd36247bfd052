"""Per-sample tensor shapes of one clip, derived once from the model configuration.

Model and data both read them from here (this module depends on config only), so the shard
schema (data/schema.py), the synthetic source and the model (``AffordanceWAM.shapes``) cannot
disagree. Names, with ``C`` latent channels, ``h x w`` latent grid, ``H x W`` frame size,
``P`` history and ``F`` future latent slots, ``T = F * frames_per_slot`` affordance fields::

    clip     [C, P + F, h, w]        stored RGB latents of every slot (rgb.npy)
    history  [C, P, h, w]            the observed slots (model input, kept clean)
    rgb      [C, F, h, w]            the future RGB slots (a World stream)
    fields   [T, H, W]               affordance fields in [0, 1] (afd.npy)
    afd      [codec C, F, h, w]      the codec's latent of the fields (if streams.afd)
    heat     [C, F, h, w]            heatmap latents of the future slots (heat.npy; if streams.heat)
    action   [chunk, action_dim]     normalised action chunk (action.npy; if action.enabled)
    state    [state_dim]             normalised proprio state (state.npy; if action.enabled)
    text     [text_dim]              one token of the text features (text.npy is [L, text_dim])
"""

from __future__ import annotations

from awam_dist.config import ModelConfig


def clip_frames(cfg: ModelConfig) -> int:
    """Frames one clip covers: the first latent slot holds one frame, every other slot frames_per_slot."""
    return (cfg.history_slots + cfg.future_slots - 1) * cfg.frames_per_slot + 1


def world_stream_tokens(cfg: ModelConfig) -> dict[str, int]:
    """Tokens of each World stream of one sample, in the World's order: RGB (history and future slots), then afd
    and heat (future slots), 0 for a stream the model lacks."""
    per_slot = (cfg.latent_height // cfg.patch_size[1]) * (cfg.latent_width // cfg.patch_size[2])
    future = cfg.future_slots * per_slot
    return {"rgb": cfg.history_slots * per_slot + future, "afd": future * cfg.streams.afd,
            "heat": future * cfg.streams.heat}


def sample_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """The shapes above (no batch dimension) for the streams and experts ``cfg`` enables."""
    grid = (cfg.latent_height, cfg.latent_width)
    shapes = {
        "clip": (cfg.latent_channels, cfg.history_slots + cfg.future_slots, *grid),
        "history": (cfg.latent_channels, cfg.history_slots, *grid),
        "rgb": (cfg.latent_channels, cfg.future_slots, *grid),
        "fields": (cfg.future_slots * cfg.frames_per_slot, cfg.image_height, cfg.image_width),
        "text": (cfg.world.text_dim,),
    }
    if cfg.streams.afd:
        shapes["afd"] = (cfg.codec.latent_channels, cfg.future_slots, *grid)
    if cfg.streams.heat:
        shapes["heat"] = (cfg.latent_channels, cfg.future_slots, *grid)
    if cfg.action.enabled:
        shapes["action"] = (cfg.action.chunk, cfg.action.action_dim)
        shapes["state"] = (cfg.action.state_dim,)
    return shapes
