# The engine tests' run: the toy model without a curriculum (every robot micro-batch joint, lambda 1), so that
# every step runs the same computation; configs/stage1_toy.yaml is the user-facing toy run with all phases.
defaults: [../../configs/model/toy.yaml]
run:
  dir: runs/plain_toy
train:
  steps: 10
  micro_batch_size: 2
  grad_accum: 2
optim:
  lr: 1.0e-3
  warmup_steps: 2
checkpoint:
  every: 5
  keep: 2
dist:
  device: cpu
log:
  wandb: disabled
