# Settings shared by the Stage II configs (stage2_robocasa.yaml, stage2_calvin.yaml, stage2_real.yaml);
# not run on its own (its data sources are the benchmark files' job).
# The paper: World frozen, Action Expert only, lr 1e-5, 10,000 updates; per batch 75% of clips read the
# frozen World's features at random noise levels, 25% read completed predicted Worlds.
defaults: [model/awam_5b.yaml]
run:
  init_from: /ckpt/awam/stage1  # the Stage I run: its checkpoints/best (else its newest, warned), or an exported .safetensors
train:
  steps: 10000
  micro_batch_size: 8
  grad_accum: 1
  grad_clip: 1.0
  freeze: [world]  # the World with its afd codec (awam_dist/config.py _resolve_freeze)
optim:
  lr: 1.0e-5
  weight_decay: 0.01
  warmup_steps: 200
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
  # tools/memory_plan.py --config configs/stage2_robocasa.yaml --world-size 64 (GiB per GPU, 8 clips): peak
  # off 6.8, selective 7.3, full 7.2 of 80; the frozen World keeps nothing, so checkpointing saves no memory here
  activation_checkpointing: "off"  # quoted: YAML reads a bare off as false
  # The Action Expert as 6 FSDP2 units of 5 blocks (240 MiB all-gathers instead of 30 of 48 MiB), kept gathered from
  # forward to backward (no second all-gather in backward): 1.41 GiB more per GPU, which the planner shows fits
  # (tools/memory_plan.py --config configs/stage1_paper.yaml --world-size 64)
  action_unit_blocks: 5
  action_reshard_after_forward: false
schedule:
  stage: stage2
  stage2_predicted_fraction: 0.25
log:
  wandb: offline
  val_every: 250
  preview_every: 0
data:
  source: shards
  val_clips: 2000  # the paper's fixed validation set (stratified by source), beside the holdout
  holdout: 0.01  # and 1% of every training source's shards, never trained on (stratified by source)
  robot_fraction: 1.0
  affordance_optional: true  # the benchmark files' sources set has_affordance: false where clips lack labels
  num_workers: 4
  shuffle_buffer: 1000
