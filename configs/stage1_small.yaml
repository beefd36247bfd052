# Stage I of the policy benchmark's CPU-scale model (configs/model/small.yaml) on the MetaWorld data set
# that `make bench-policy` builds (tools/bench_policy.py; it passes its own data layer for BENCH_OUT and
# the step counts it budgets; the data paths here are for a data set built at data/small).
#   tools/bench_policy.py --out runs/bench-policy
defaults: [model/small.yaml]
run:
  dir: runs/stage1_small
train:
  steps: 2280  # 300 codec-only calibration updates (cheap: no expert runs), then 300 World-only, then 1,680 Action
  micro_batch_size: 4
  grad_accum: 2
optim:
  lr: 1.0e-3
  warmup_steps: 50
  schedule: cosine
  min_lr_ratio: 0.05
checkpoint:
  every: 250
  keep: 2
dist:
  device: cpu
  # fp32 compute: this CPU has no native bf16 matmul (no avx512_bf16/AMX), where a bf16 [704, 128] x [128, 256]
  # product takes 33 ms against 0.34 ms in fp32; a Stage I step takes 1.88 s in bf16 and 0.39 s in fp32
  # (tools/bench_train.py --config configs/stage1_small.yaml, 2 threads). GPU configs keep bf16.
  param_dtype: fp32
schedule:  # phases scaled to the run: calibration, World-only warmup, then Action with the curriculum ramps
  # the codec learns the peaks of these 128 x 128 fields at about 200 updates (before, it outputs nothing and its
  # latent still changes): the World trains on the finished latent (docs/training.md, Stage I curriculum)
  calibration_steps: 300
  world_warmup_steps: 300
  lambda_action: {start: 0.0, end: 1.0, steps: 100}
  p_joint: {start: 0.25, end: 0.9, steps: 1200}
  p_sync: {start: 0.0, end: 0.5, steps: 1200}
  p_predicted_world: {start: 0.0, end: 0.5, steps: 1200}
  predicted_world_steps: 6  # a predicted World in training: 6 Euler steps (inference: 35), a cost trade-off
log:
  wandb: disabled
  val_every: 250
  preview_every: 0
data:
  source: shards
  val_clips: 0  # every clip of data.validation (the paper configs: 2,000)
  sources:
    - {name: metaworld_robot, kind: robot, shards: ["data/small/robot/*.tar"]}
    - {name: metaworld_human, kind: human, shards: ["data/small/human/*.tar"]}
  validation:
    - {name: metaworld_robot_val, kind: robot, shards: ["data/small/val/robot/*.tar"]}
    - {name: metaworld_human_val, kind: human, shards: ["data/small/val/human/*.tar"]}
  stats: [data/small/stats.json]
  targets:
    # MetaWorld's cameras are fixed, so the camera-shake filter can only fire on the arm's own motion: at
    # 128 x 128 its 4 px threshold dropped 32% of the push clips and 10% of all (their actions with them).
    max_camera_motion_px: 1.0e6
