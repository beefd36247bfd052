# Ablation: w/o Human & Afd (the paper's ablation table, 57.3 on RoboCasa, 3.75 on CALVIN): an RGB-only World
# trained on robot clips alone, robot exposure and updates those of the full run. Both layers below, in this
# order. A layer over a Stage I config (its Stage II: no_affordance.yaml over the Stage II config, the model must
# match):
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/no_human_no_affordance.yaml
defaults: [no_human_data.yaml, no_affordance.yaml]
