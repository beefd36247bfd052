# Ablation: late fusion. Every Action block reads the last World layer's keys/values instead of its own
# layer's. A layer over a Stage I config:
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/late_fusion.yaml
model:
  streams:
    late_fusion: true
