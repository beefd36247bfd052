# Stage I at toy size on CPU: 10 steps of the toy model, one human + one robot micro-batch each,
# on the embedded MetaWorld data set at data/toy (built by `make data` / `make demo` / the tests).
#   accelerate launch --config_file configs/accelerate/cpu_gloo.yaml launch/stage1.py --config configs/stage1_toy.yaml
defaults: [model/toy.yaml]
run:
  dir: runs/stage1_toy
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
data:
  source: shards  # paths are relative to the working directory (the repository root)
  sources:
    - {name: metaworld_robot, kind: robot, shards: ["data/toy/robot/*.tar"]}
    - {name: metaworld_human, kind: human, shards: ["data/toy/human/*.tar"]}
  stats: [data/toy/stats.json]
