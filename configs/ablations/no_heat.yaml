# Ablation: w/o Affordance Heatmap (RGB + Scalar Affordance only). The World has 8 latent slots (5 RGB + 3 afd),
# for which the paper's World-only warmup is 5,000 updates (7,000 for the full 11-slot World). A layer over
# a Stage I config (over a toy config, override schedule.world_warmup_steps back to the toy's):
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/no_heat.yaml
model:
  streams:
    heat: false
schedule:
  world_warmup_steps: 5000
