# Ablation: open heat-to-action attention (action tokens also read heat keys). A layer over a Stage I config:
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/heat_to_action.yaml
model:
  streams:
    heat_to_action: true
