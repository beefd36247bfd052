# Ablation: late fusion. The Experts communicate only through a final World-to-Action fusion module: the last
# Action block reads the last World layer's RGB+afd keys/values, every other Action block attends to the
# action tokens alone (plus its text cross-attention). Parameters and tokens are the full model's (the fusion
# block is the last Action block). A layer over a Stage I config:
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/late_fusion.yaml
model:
  streams:
    late_fusion: true
