# Stage I at the paper's size: Wan2.2-TI2V-5B World Expert + 30 x 1024 Action Expert on 64 GPUs
# (8 nodes x 8, HSDP: replicate across nodes, shard within a node), BF16 compute, fp32 reduction.
#   accelerate launch --config_file configs/accelerate/8node_64gpu.yaml --machine_rank $NODE_RANK \
#       --main_process_ip $MASTER_ADDR --max_restarts 3 launch/stage1.py --config configs/stage1_paper.yaml \
#       run.dir=/ckpt/awam/stage1
# Ablations layer on top: --config configs/stage1_paper.yaml --config configs/ablations/no_heat.yaml
#
# Batch: 4 clips per GPU per micro-batch, 2 micro-batches per update (one human, one robot: the
# paper's 1:1), so an update sees 64 x 4 = 256 human and 256 robot clips, a usual global batch for
# fine-tuning a video DiT. Memory is not what limits it: tools/memory_plan.py plans 12.3 GiB per GPU
# of parameters, gradients, AdamW state and all-gather working set under HSDP 8 x 8, and with full
# activation checkpointing a clip keeps one 3072-wide bf16 input per layer for its 880 World tokens
# (0.15 GiB over 30 layers) plus one block being recomputed (estimated 0.2 GiB), so 4 clips need about
# 2 GiB more. The batch is set by the update count: 30,000 updates x 512 clips. Without checkpointing
# (estimated 6 GiB per clip) 4 clips would still fit an 80 GiB H100 and save the recompute (about a
# third more compute); measure it with tools/bench_train.py --gpu before switching it off.
defaults: [model/awam_5b.yaml]
run:
  dir: /ckpt/awam/stage1
  seed: 0
  wan_weights: /data/Wan2.2-TI2V-5B  # local Wan2.2-TI2V-5B weights (official or diffusers layout)
train:
  steps: 30000
  micro_batch_size: 4
  grad_accum: 2
  grad_clip: 1.0
optim:
  lr: 1.0e-4
  weight_decay: 0.01
  betas: [0.9, 0.999]
  warmup_steps: 1000
  schedule: cosine
  min_lr_ratio: 0.1
checkpoint:
  every: 500
  best_metric: val/all/robot/loss_action  # checkpoints/best: lowest action loss on the whole validation set
  keep: 3
  async_save: true
dist:
  device: cuda
  mesh: hsdp
  param_dtype: bf16
  reduce_dtype: fp32
  # tools/memory_plan.py --config configs/stage1_paper.yaml --world-size 64 (GiB per GPU, 4 clips, 30 layers):
  # peak off 33.9 (activations 20.2), selective 24.7 (11.0), full 16.9 (3.2) of 80: off fits with room and
  # saves full checkpointing's extra forward (about a quarter of the step); selective if a longer text or
  # batch runs short of memory
  activation_checkpointing: "off"  # quoted: YAML reads a bare off as false
  # The Action Expert as 6 FSDP2 units of 5 blocks (240 MiB all-gathers instead of 30 of 48 MiB), kept gathered from
  # forward to backward (no second all-gather in backward): 1.41 GiB more per GPU, which the planner shows fits
  # (tools/memory_plan.py --config configs/stage1_paper.yaml --world-size 64)
  action_unit_blocks: 5
  action_reshard_after_forward: false
schedule:
  calibration_steps: 500          # codec reconstruction only
  world_warmup_steps: 7000        # the paper: 7,000 for the full 11-slot World (5,000 for an 8-slot one)
  lambda_action: {start: 0.0, end: 1.0, steps: 2000}
  p_joint: {start: 0.25, end: 0.9, steps: 15000}   # fixed-World conditioning emphasised early, then reduced
  p_sync: {start: 0.0, end: 0.5, steps: 15000}
  p_predicted_world: {start: 0.0, end: 1.0, steps: 15000}
  # predicted Worlds are made as inference makes them (sampler: 35 steps at shift 5); fewer steps
  # (schedule.predicted_world_steps: N) cut their cost at a distribution shift; see docs/ablations.md
log:
  wandb: offline                  # log.wandb=online where the nodes reach the W&B server
  # at every checkpoint: 2,000 + 1% of a corpus of up to 3.6 M clips (half human) validates within 5% of the
  # training between validations at 64 ranks (tools/val_budget.py; docs/training.md, "Validation and checkpoint
  # selection"); the trainer logs the measured share as val/time_frac
  val_every: 500
  preview_every: 1000
  preview_world_steps: 35
  encoders: /data/awam/encoders   # the frozen encoders the shards were built with (vae/ decodes previews)
data:
  source: shards
  val_clips: 2000  # the paper's fixed validation set (stratified by source), beside the holdout
  robot_fraction: 0.5
  num_workers: 4
  shuffle_buffer: 1000
  # The paper's five human sources (awam-build-human --source S; docs/data.md#human-video), each its own data set
  # directory, and the robot trajectories (awam-build-lerobot). Paths are placeholders: set them to your builds.
  # robot_fraction 0.5 is the paper's 1:1 human:robot mix; within the human kind the sources are drawn by weight,
  # equal here (set them to the hours of each source in your download to sample by duration).
  sources:
    - {name: epic_visor, kind: human, shards: ["/data/awam/epic_visor/human/*.tar"]}
    - {name: ego4d_fho, kind: human, shards: ["/data/awam/ego4d_fho/human/*.tar"]}
    - {name: hoi4d, kind: human, shards: ["/data/awam/hoi4d/human/*.tar"]}
    - {name: h2o, kind: human, shards: ["/data/awam/h2o/human/*.tar"]}
    - {name: meccano, kind: human, shards: ["/data/awam/meccano/human/*.tar"]}
    - {name: robot_pretrain, kind: robot, shards: ["/data/awam/robot/*.tar"]}
  holdout: 0.01  # and 1% of every training source's shards, never trained on (stratified by source)
  validation:
    - {name: human_video_val, kind: human, shards: ["/data/awam/val/human/*.tar"]}
    - {name: robot_pretrain_val, kind: robot, shards: ["/data/awam/val/robot/*.tar"]}
  stats: [/data/awam/robot/stats.json]
