"""The frozen encoders that data builders run: the video VAE and the text encoder.

Real runs load Wan2.2's VAE as diffusers ``AutoencoderKLWan`` and the umT5-XXL encoder as
transformers ``UMT5EncoderModel`` (with its tokenizer) from local directories, e.g. the
``vae/``, ``text_encoder/`` and ``tokenizer/`` folders of a diffusers Wan2.2-TI2V-5B
checkout. Tests and the toy data use :meth:`FrozenEncoders.tiny`: randomly initialised
instances of the same two classes, sized from the model config (z_dim = latent channels,
spatial stride 16, temporal stride 4, text width = ``world.text_dim``) with transformers'
byte-level ``ByT5Tokenizer``, which needs no vocabulary file. :meth:`FrozenEncoders.save`
writes them in the same layout beside the data so that later tools (previews, sampling)
decode with exactly the weights the data was encoded with. Small configs may put a frozen
pretrained image network in the VAE's place (:meth:`FrozenEncoders.with_frame_encoder`,
awam_dist/data/frame_encoder.py): the same latent shapes, no decoder.

Conventions (those of diffusers' Wan pipelines):

- video in: uint8 frames ``[B, T, H, W, 3]`` -> ``[-1, 1]``; latents are the posterior mode,
  normalised per channel as ``(z - latents_mean) / latents_std`` from the VAE config;
- text: tokenised to at most ``max_text_tokens`` (truncated), encoder's last hidden state,
  trimmed to the real token count; stored as float16.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from awam_dist.config import ModelConfig
from awam_dist.data.frame_encoder import FrameFeatureEncoder, NoDecoder, is_frame_encoder
from awam_dist.data.schema import clip_frames

SPATIAL_STRIDE = 16  # Wan2.2 VAE: patch 2 then three 2x downsamples
TEMPORAL_STRIDE = 4
RANDOM_MARK = "RANDOM"  # file beside saved tiny encoders


class EncoderMismatch(ValueError):
    """Encoders whose output shapes do not fit the model config."""


def calibrate_latents(vae, cfg: ModelConfig, videos: int = 4) -> None:
    """Set a random VAE's ``latents_mean``/``latents_std`` so that its latents have about unit scale.

    Wan2.2's VAE ships per-channel statistics measured on real video; a random one has none
    (its raw latents have a std of about 0.17). They are measured here on fixed smooth random
    videos (low-resolution uniform noise in [-1, 1], upsampled trilinearly), which MetaWorld
    frames resemble closely enough: normalised by these, the toy data set's latents have a std
    of 0.9 (0.7 to 1.1 per channel). Stored in the VAE config, so they travel with the saved encoders.
    """
    g = torch.Generator().manual_seed(0)
    frames = clip_frames(cfg)
    coarse = torch.rand(videos, 3, frames, 4, 5, generator=g) * 2 - 1
    video = torch.nn.functional.interpolate(coarse, size=(frames, cfg.image_height, cfg.image_width), mode="trilinear")
    with torch.no_grad():
        z = vae.encode(video).latent_dist.mode()
    vae.register_to_config(latents_mean=z.mean(dim=(0, 2, 3, 4)).tolist(), latents_std=z.std(dim=(0, 2, 3, 4)).tolist())


def tiny_text_encoder(cfg: ModelConfig):
    """A randomly initialised 2-layer umT5 encoder of width ``world.text_dim`` and the byte-level tokenizer."""
    from transformers import ByT5Tokenizer, UMT5Config, UMT5EncoderModel

    tokenizer = ByT5Tokenizer()
    width = cfg.world.text_dim
    text = UMT5EncoderModel(UMT5Config(vocab_size=len(tokenizer), d_model=width, d_kv=max(width // 4, 8),
                                       d_ff=2 * width, num_layers=2, num_heads=4,
                                       relative_attention_num_buckets=8, pad_token_id=tokenizer.pad_token_id))
    return text, tokenizer


class FrozenEncoders:
    """Video VAE + text encoder in eval mode without gradients, checked against a model config."""

    def __init__(self, vae, text_encoder, tokenizer, cfg: ModelConfig, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, random: bool = False):
        self.cfg, self.device, self.dtype = cfg, torch.device(device), dtype
        # tiny random encoders or a frame encoder: decodes are noise or impossible, so the clips keep their frames
        self.random = random
        self.can_decode = not isinstance(vae, FrameFeatureEncoder)
        # a frame encoder stays fp32 (frame_encoder.py: its projection of a few low-variance components)
        keep_fp32 = dtype == torch.float32 or isinstance(vae, FrameFeatureEncoder)
        self.vae = vae.to(self.device) if keep_fp32 else vae.to(self.device, dtype)
        self.vae.eval().requires_grad_(False)
        self.text_encoder = text_encoder.to(self.device, dtype).eval().requires_grad_(False)
        self.tokenizer = tokenizer
        z_dim, text_dim = self.vae.config.z_dim, self.text_encoder.config.d_model
        if z_dim != cfg.latent_channels or text_dim != cfg.world.text_dim:
            raise EncoderMismatch(f"encoders give {z_dim} latent channels and {text_dim}-wide text, the model "
                                  f"expects {cfg.latent_channels} and {cfg.world.text_dim}")
        if (cfg.image_height, cfg.image_width) != (cfg.latent_height * SPATIAL_STRIDE,
                                                    cfg.latent_width * SPATIAL_STRIDE):
            raise EncoderMismatch(f"frames of {cfg.image_height} x {cfg.image_width} do not encode to the "
                                  f"{cfg.latent_height} x {cfg.latent_width} latent grid (stride {SPATIAL_STRIDE})")
        mean, std = self.vae.config.latents_mean, self.vae.config.latents_std
        if len(mean) != z_dim or len(std) != z_dim:
            raise EncoderMismatch(f"VAE config has {len(mean)}/{len(std)} latents_mean/std entries for z_dim {z_dim}")
        self.latents_mean = torch.tensor(mean, device=self.device).view(1, -1, 1, 1, 1)
        self.latents_std = torch.tensor(std, device=self.device).view(1, -1, 1, 1, 1)
        self._text_cache: dict[str, np.ndarray] = {}

    @classmethod
    def tiny(cls, cfg: ModelConfig, seed: int = 0) -> FrozenEncoders:
        """Randomly initialised small encoders of the real classes, the same for a given seed."""
        from diffusers import AutoencoderKLWan

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            vae = AutoencoderKLWan(base_dim=16, decoder_base_dim=16, z_dim=cfg.latent_channels, dim_mult=[1, 2, 4, 4],
                                   num_res_blocks=1, temperal_downsample=[False, True, True], in_channels=12,
                                   out_channels=12, patch_size=2, is_residual=True,
                                   scale_factor_spatial=SPATIAL_STRIDE, scale_factor_temporal=TEMPORAL_STRIDE,
                                   latents_mean=[0.0] * cfg.latent_channels, latents_std=[1.0] * cfg.latent_channels)
            calibrate_latents(vae, cfg)
            text, tokenizer = tiny_text_encoder(cfg)
        return cls(vae, text, tokenizer, cfg, random=True)

    @classmethod
    def with_frame_encoder(cls, cfg: ModelConfig, calibration_frames: np.ndarray, seed: int = 0,
                           weights: str | Path | None = None) -> FrozenEncoders:
        """EfficientNet-Lite0's ImageNet features as the video encoder (awam_dist/data/frame_encoder.py), its
        projection fitted on ``calibration_frames`` (uint8 ``[N, H, W, 3]``), with the tiny random text encoder.

        Marked random like :meth:`tiny`: the text encoder is, and the latents cannot be decoded, so the clips
        keep their frames for pictures."""
        video = FrameFeatureEncoder.pretrained(cfg.latent_channels, weights)
        video.calibrate(calibration_frames)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            text, tokenizer = tiny_text_encoder(cfg)
        return cls(video, text, tokenizer, cfg, random=True)

    @classmethod
    def from_pretrained(cls, cfg: ModelConfig, vae_path: str | Path, text_path: str | Path,
                        tokenizer_path: str | Path | None = None, device: str = "cpu",
                        dtype: torch.dtype = torch.float32, random: bool = False) -> FrozenEncoders:
        """Load from local directories only (``local_files_only``: never a download)."""
        from diffusers import AutoencoderKLWan
        from transformers import AutoTokenizer, UMT5EncoderModel

        for path in (vae_path, text_path, tokenizer_path or text_path):
            if not Path(path).is_dir():
                raise FileNotFoundError(f"encoder directory {path} does not exist")
        if is_frame_encoder(vae_path):
            vae = FrameFeatureEncoder.from_pretrained(vae_path)
        else:
            vae = AutoencoderKLWan.from_pretrained(str(vae_path), local_files_only=True)
        text = UMT5EncoderModel.from_pretrained(str(text_path), local_files_only=True)
        tokenizer = AutoTokenizer.from_pretrained(str(tokenizer_path or text_path), local_files_only=True)
        return cls(vae, text, tokenizer, cfg, device, dtype, random)

    @classmethod
    def load(cls, directory: str | Path, cfg: ModelConfig, device: str = "cpu") -> FrozenEncoders:
        """Encoders written by :meth:`save` (``directory/{vae,text_encoder,tokenizer}``)."""
        directory = Path(directory)
        return cls.from_pretrained(cfg, directory / "vae", directory / "text_encoder", directory / "tokenizer", device,
                                   random=(directory / RANDOM_MARK).exists())

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        if self.random:
            (directory / RANDOM_MARK).write_text(
                "a randomly initialised text encoder and the frame encoder in vae/: latents have no decoder\n"
                if not self.can_decode else "randomly initialised by FrozenEncoders.tiny: decoded latents are noise\n")
        self.vae.save_pretrained(directory / "vae")
        self.text_encoder.save_pretrained(directory / "text_encoder")
        self.tokenizer.save_pretrained(directory / "tokenizer")

    @torch.no_grad()
    def encode_video(self, frames: np.ndarray, batch_size: int = 8) -> np.ndarray:
        """uint8 ``[B, T, H, W, 3]`` -> normalised latents ``[B, C, 1 + (T - 1) / 4, h, w]`` float16."""
        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.ndim != 5 or frames.shape[-1] != 3:
            raise ValueError(f"frames must be uint8 [B, T, H, W, 3], got {frames.dtype} {list(frames.shape)}")
        out = []
        for start in range(0, len(frames), batch_size):
            x = torch.from_numpy(frames[start:start + batch_size]).to(self.device)
            x = x.permute(0, 4, 1, 2, 3).float() / 127.5 - 1.0  # [B, 3, T, H, W]
            z = self._raw_latents(x).float()
            out.append(((z - self.latents_mean) / self.latents_std).cpu().numpy().astype(np.float16))
        return np.concatenate(out)

    def _raw_latents(self, video: torch.Tensor) -> torch.Tensor:
        """fp32 video in [-1, 1] -> un-normalised latents: the VAE's posterior mode (in its dtype) or the frame
        encoder's features (in fp32)."""
        if isinstance(self.vae, FrameFeatureEncoder):
            return self.vae(video)
        return self.vae.encode(video.to(self.dtype)).latent_dist.mode()

    @torch.no_grad()
    def decode_video(self, latents: np.ndarray | torch.Tensor) -> np.ndarray:
        """Normalised latents ``[B, C, S, h, w]`` -> uint8 frames ``[B, T, H, W, 3]`` (for previews)."""
        z = torch.as_tensor(np.asarray(latents, dtype=np.float32)).to(self.device)
        z = z * self.latents_std + self.latents_mean
        x = self.vae.decode(z.to(self.dtype)).sample.float().clamp(-1, 1)
        return ((x + 1.0) * 127.5).round().to(torch.uint8).permute(0, 2, 3, 4, 1).cpu().numpy()

    def decode_clip(self, rgb: np.ndarray, heat: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """A clip's RGB frames [T, H, W, 3] from its latents [C, S, h, w], and its heatmap's future frames.

        The VAE is causal, so heat's future slots decode behind the clip's history slots."""
        batch = [np.asarray(rgb, dtype=np.float32)]
        if heat is not None:
            batch.append(np.concatenate([batch[0][:, :self.cfg.history_slots], np.asarray(heat, np.float32)], axis=1))
        frames = self.decode_video(np.stack(batch))
        if heat is None:
            return frames[0], None
        return frames[0], frames[1][-heat.shape[1] * self.cfg.frames_per_slot:]

    @torch.no_grad()
    def encode_text(self, text: str) -> np.ndarray:
        """One instruction -> ``[L, text_dim]`` float16, L = its token count (at most ``max_text_tokens``)."""
        if text not in self._text_cache:
            tokens = self.tokenizer([text], max_length=self.cfg.max_text_tokens, truncation=True,
                                    return_tensors="pt")
            ids, mask = tokens.input_ids.to(self.device), tokens.attention_mask.to(self.device)
            hidden = self.text_encoder(input_ids=ids, attention_mask=mask).last_hidden_state[0]
            self._text_cache[text] = hidden[: int(mask.sum())].float().cpu().numpy().astype(np.float16)
        return self._text_cache[text]


class VideoDecoder:
    """The frozen video VAE alone, for pictures (inspection, previews): decodes as :class:`FrozenEncoders` does."""

    # these use vae, device, dtype, latents_mean, latents_std and cfg only
    decode_video = FrozenEncoders.decode_video
    decode_clip = FrozenEncoders.decode_clip

    def __init__(self, directory: str | Path, cfg: ModelConfig, device: str | torch.device = "cpu"):
        from diffusers import AutoencoderKLWan

        if is_frame_encoder(directory):
            raise NoDecoder(f"{directory} holds a frame encoder, whose latents have no decoder")
        self.cfg, self.device, self.dtype = cfg, torch.device(device), torch.float32
        self.vae = AutoencoderKLWan.from_pretrained(str(directory), local_files_only=True).to(self.device)
        self.vae.eval().requires_grad_(False)
        if self.vae.config.z_dim != cfg.latent_channels:
            raise EncoderMismatch(f"the VAE in {directory} has {self.vae.config.z_dim} latent channels, the model "
                                  f"{cfg.latent_channels}")
        self.latents_mean = torch.tensor(self.vae.config.latents_mean, device=self.device).view(1, -1, 1, 1, 1)
        self.latents_std = torch.tensor(self.vae.config.latents_std, device=self.device).view(1, -1, 1, 1, 1)


def find_encoders(start: str | Path) -> Path | None:
    """The ``encoders`` folder (``vae/``, ``text_encoder/``, ``tokenizer/``) a builder saved beside a data set:
    searched from ``start`` upward."""
    for directory in [Path(start), *Path(start).parents]:
        if (directory / "encoders" / "tokenizer").is_dir():
            return directory / "encoders"
    return None


def find_vae(start: str | Path) -> Path | None:
    """The ``encoders/vae`` folder a builder saved beside a data set: searched from ``start`` upward (None where
    the first encoder found is a frame encoder, which cannot decode)."""
    for directory in [Path(start), *Path(start).parents]:
        for candidate in (directory / "encoders" / "vae", directory / "vae", directory):
            if is_frame_encoder(candidate):  # the data set's own encoder has no decoder: not another one's
                return None
            if (candidate / "config.json").is_file() and (candidate / "diffusion_pytorch_model.safetensors").is_file():
                return candidate
    return None
