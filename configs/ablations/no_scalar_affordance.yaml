# Ablation: w/o Scalar Affordance (RGB + Affordance Heatmap only). No afd stream and no codec (so no codec
# calibration phase): heat tokens attend to RGB and heat, action tokens to RGB (model/joint.py). The World
# has 8 latent slots (5 RGB + 3 heat): the paper's World-only warmup for it is 5,000 updates. A layer over a
# Stage I config (over a toy config, override schedule.world_warmup_steps back to the toy's):
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/no_scalar_affordance.yaml
model:
  streams:
    afd: false
    heat: true
schedule:
  calibration_steps: 0
  world_warmup_steps: 5000
