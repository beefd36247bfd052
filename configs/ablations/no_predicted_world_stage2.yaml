# Ablation: no predicted-World exposure in Stage II. Every Stage II sample reads the frozen World's features at
# a random noise level; none reads a completed predicted World. A layer over a Stage II config:
#   launch/stage2.py --config configs/stage2_robocasa.yaml --config configs/ablations/no_predicted_world_stage2.yaml
schedule:
  stage2_predicted_fraction: 0.0
