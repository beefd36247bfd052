# Ablation: w/o Human. Every micro-batch is a robot one; the World learns from robot clips only. As in the
# paper, robot-data exposure and training updates stay those of the full run: the full run's update has
# grad_accum 2 micro-batches at robot_fraction 0.5 (one robot micro-batch), so this one has a single robot
# micro-batch (robot_fraction x grad_accum x micro_batch_size and train.steps unchanged). A layer over a
# Stage I config with the 1:1 mix:
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/no_human_data.yaml
data:
  robot_fraction: 1.0
train:
  grad_accum: 1
