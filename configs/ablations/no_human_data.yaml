# Ablation: no human data. Every micro-batch is a robot one; the World learns from robot clips only.
# A layer over a Stage I config:
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/no_human_data.yaml
data:
  robot_fraction: 1.0
