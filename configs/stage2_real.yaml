# Stage II on a real robot's teleoperated demonstrations (LeRobot format, tools/build_lerobot.py; no
# affordance labels, so has_affordance: false).
# Real data sets are small (hundreds of episodes): the same 10,000 updates at a smaller global
# batch (4 clips per GPU = 256 per update) see each clip more often; checkpoints every 250 updates
# so that an early one can be picked on held-out success.
defaults: [stage2_base.yaml]
run:
  dir: /ckpt/awam/stage2_real
train:
  micro_batch_size: 4
checkpoint:
  every: 250
  keep: 10
data:
  sources:
    - {name: real_robot, kind: robot, shards: ["/data/awam/real/robot/*.tar"], has_affordance: false}
  validation:
    - {name: real_robot_val, kind: robot, shards: ["/data/awam/real/val/robot/*.tar"]}
  stats: [/data/awam/real/stats.json]
