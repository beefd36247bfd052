# AffordanceWAM at the paper's sizes (docs/design.md#shapes): Wan2.2-TI2V-5B World Expert,
# 30 x 1024 Action Expert, 17 frames of 256 x 320 -> 5 latent slots of 16 x 20.
model:
  latent_channels: 48        # Wan2.2 VAE z_dim
  latent_height: 16
  latent_width: 20
  image_height: 256
  image_width: 320
  history_slots: 2           # frame 0, frames 1-4
  future_slots: 3            # frames 5-8, 9-12, 13-16
  frames_per_slot: 4
  history_frames: 5
  patch_size: [1, 2, 2]
  max_text_tokens: 512
  world:
    dim: 3072
    ffn_dim: 14336
    num_layers: 30
    num_heads: 24
    freq_dim: 256
    text_dim: 4096
    eps: 1.0e-6
  action:
    dim: 1024
    ffn_dim: 4096
    num_layers: 30
    chunk: 12
    action_dim: 7
    state_dim: 7
  codec:
    latent_channels: 48      # same width as the RGB latent: afd projections start from Wan's patch embedding
    channels: [32, 64, 128, 256]   # 4 stride-2 stages: 256 x 320 -> 16 x 20
