# Stage II at toy size on CPU: the Action Expert adapts on the MetaWorld robot clips with the World
# frozen, starting from the checkpoint the toy Stage I run's validation selected (run.init_from, a run
# directory: its checkpoints/best, else its newest with a warning; or a checkpoint directory or an exported
# .safetensors).
#   accelerate launch --config_file configs/accelerate/cpu_gloo.yaml launch/stage2.py --config configs/stage2_toy.yaml
defaults: [model/toy.yaml]
run:
  dir: runs/stage2_toy
  init_from: runs/stage1_toy
train:
  steps: 120
  micro_batch_size: 2
  grad_accum: 2
  freeze: [world]  # the World with its afd codec (awam_dist/config.py _resolve_freeze)
optim:
  lr: 1.0e-3  # the paper's 1e-5 is for the 5B model after 10,000 Stage I updates
  warmup_steps: 0
checkpoint:
  every: 60
  best_metric: val/all/robot/loss_action  # checkpoints/best: lowest action loss on the whole validation set
  keep: 2
dist:
  device: cpu
schedule:
  stage: stage2
  stage2_predicted_fraction: 0.25
log:
  wandb: offline
  val_every: 10
  preview_every: 0
data:
  source: shards
  val_clips: 0  # every clip of data.validation (the paper configs: 2,000)
  holdout: 0.1  # the Stage I run's held-out robot shard (the same hash ranks the same files), never trained on
  robot_fraction: 1.0
  affordance_optional: true  # LeRobot-style robot data without afd/heat labels is accepted
  sources:
    - {name: metaworld_robot, kind: robot, shards: ["data/toy/robot/*.tar"]}
  validation:
    - {name: metaworld_robot_val, kind: robot, shards: ["data/toy/val/robot/*.tar"]}
  stats: [data/toy/stats.json]
