# Stage II of the policy benchmark's CPU-scale model: the Action Expert adapts on the robot clips with the
# World (and its afd codec) frozen, from the Stage I run's checkpoints/best. tools/bench_policy.py passes
# its data layer, run directories and step counts (its bench preset: 2,500 Stage II updates, chosen on dev;
# docs/benchmarks.md, "Stage II 2.5 times as long").
defaults: [model/small.yaml]
run:
  dir: runs/stage2_small
  init_from: runs/stage1_small  # its checkpoints/best (else its newest, with a warning)
train:
  steps: 1000
  micro_batch_size: 4
  grad_accum: 2
  freeze: [world]  # the World with its afd codec (config.py: train.freeze)
optim:
  lr: 5.0e-4
  warmup_steps: 0
  schedule: cosine
  min_lr_ratio: 0.1
checkpoint:
  every: 250
  keep: 2
dist:
  device: cpu
  param_dtype: fp32  # no native bf16 matmul on this CPU (see configs/stage1_small.yaml)
  frozen_dtype: fp32
schedule:
  stage: stage2
  stage2_predicted_fraction: 0.25
  predicted_world_steps: 6
log:
  wandb: disabled
  val_every: 250
  preview_every: 0
data:
  source: shards
  val_clips: 0  # every clip of data.validation (the paper configs: 2,000)
  robot_fraction: 1.0
  sources:
    - {name: metaworld_robot, kind: robot, shards: ["data/small/robot/*.tar"]}
  validation:
    - {name: metaworld_robot_val, kind: robot, shards: ["data/small/val/robot/*.tar"]}
  stats: [data/small/stats.json]
