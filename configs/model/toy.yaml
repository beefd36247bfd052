# Same structure as awam_5b.yaml, sized to run in seconds on a CPU: 2 layers, narrow widths,
# 64 x 64 frames -> 4 x 4 latent grid (4 tokens per slot).
model:
  latent_channels: 16
  latent_height: 4
  latent_width: 4
  image_height: 64
  image_width: 64
  max_text_tokens: 32
  world:
    dim: 64
    ffn_dim: 128
    num_layers: 2
    num_heads: 4
    freq_dim: 32
    text_dim: 32
  action:
    dim: 32
    ffn_dim: 64
    num_layers: 2
    freq_dim: 32
    cross_head_dim: 16
  codec:
    latent_channels: 8
    channels: [8, 16, 16, 32]
