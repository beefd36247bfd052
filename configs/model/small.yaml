# The CPU-scale model of the policy benchmark (`make bench-policy`, tools/bench_policy.py): the toy
# structure (configs/model/toy.yaml) with 128 x 128 frames -> 8 x 8 latent grid, so with patch 2 x 2 each
# latent slot is 16 tokens (toy: 4), 4 layers and twice the toy widths. Sized so that Stage I + Stage II of
# the full model and of the no_affordance ablation train on 2 CPU cores within the benchmark's hour.
model:
  loss:
    # flow times drawn as the sampler spends them (sampler.world_shift 5; docs/design.md#stage-i-curriculum): on the policy
    # benchmark's data, the predicted World's afd peak error fell from 28.7 to 8.9 px against 1.0 (runs/lever-shift5)
    tau_shift: 5.0
  latent_channels: 16
  latent_height: 8
  latent_width: 8
  image_height: 128
  image_width: 128
  max_text_tokens: 32
  world:
    dim: 128
    ffn_dim: 256
    num_layers: 4
    num_heads: 4
    freq_dim: 64
    text_dim: 32
  action:
    dim: 64
    ffn_dim: 128
    num_layers: 4
    freq_dim: 32
    cross_head_dim: 16
  codec:
    latent_channels: 8
    channels: [8, 16, 16, 32]
    # the afd target = (latent - the empty field's code) / its RMS on the data, measured at the end of codec
    # calibration (0.39 on the benchmark's fields when it was typed here; it took the predicted World's afd peak
    # error from 27.1 / 30.4 px to 12.1 / 12.4, docs/benchmarks.md "The afd latent's scale")
