# Stage I at toy size on CPU, every phase shortened: codec calibration, World-only warmup, then Action
# pre-training with the curriculum ramps, on the embedded MetaWorld data set at data/toy (built by
# `make data`, `make demo` and the tests when missing). `make demo` runs it, then configs/stage2_toy.yaml.
#   accelerate launch --config_file configs/accelerate/cpu_gloo.yaml launch/stage1.py --config configs/stage1_toy.yaml
defaults: [model/toy.yaml]
run:
  dir: runs/stage1_toy
train:
  steps: 160
  micro_batch_size: 2
  grad_accum: 2
optim:
  lr: 2.0e-3
  warmup_steps: 10
  schedule: cosine
  min_lr_ratio: 0.1
checkpoint:
  every: 40
  best_metric: val/all/robot/loss_action  # checkpoints/best: lowest action loss on the whole validation set
  keep: 2
dist:
  device: cpu
schedule:  # paper: 500 / 7,000 / 22,500 updates; here the phases are 10 / 30 / 120 updates
  calibration_steps: 10
  world_warmup_steps: 30
  lambda_action: {start: 0.0, end: 1.0, steps: 30}
  p_joint: {start: 0.25, end: 0.9, steps: 80}
  p_sync: {start: 0.0, end: 0.5, steps: 80}
  p_predicted_world: {start: 0.0, end: 1.0, steps: 80}
log:
  wandb: offline
  val_every: 10
  preview_every: 40
  preview_world_steps: 8
data:
  source: shards  # paths are relative to the working directory (the repository root)
  val_clips: 0  # every clip of data.validation (the paper configs: 2,000)
  holdout: 0.1  # and one of the 12 shards of each training source (one episode), never trained on
  sources:
    - {name: metaworld_robot, kind: robot, shards: ["data/toy/robot/*.tar"]}
    - {name: metaworld_human, kind: human, shards: ["data/toy/human/*.tar"]}
  validation:
    - {name: metaworld_robot_val, kind: robot, shards: ["data/toy/val/robot/*.tar"]}
    - {name: metaworld_human_val, kind: human, shards: ["data/toy/val/human/*.tar"]}
  stats: [data/toy/stats.json]
