# Ablation: w/o predicted-World post-training. Stage II sees no World prediction at all: every sample reads the
# frozen World's features at a random noise level, and no predicted World fills labels (that needs every robot
# source to carry afd/heat labels, has_affordance: true; the config refuses a source without them). A layer
# over a Stage II config with labelled robot data:
#   launch/stage2.py --config configs/stage2_toy.yaml --config configs/ablations/no_predicted_world_stage2.yaml
schedule:
  stage2_predicted_fraction: 0.0
