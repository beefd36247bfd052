# Ablation: no Affordance Heatmap stream (RGB + Scalar Affordance only). A layer over a Stage I config:
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/no_heat.yaml
model:
  streams:
    heat: false
