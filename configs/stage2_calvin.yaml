# Stage II on CALVIN (ABC -> D): the shared Stage II settings (stage2_base.yaml) on the CALVIN
# training episodes in LeRobot format (tools/build_lerobot.py; 7-D actions: relative end-effector
# pose and gripper). CALVIN is simulated: its clips carry afd/heat targets from object state, built with
# awam-build-lerobot --affordance FEATURE as in stage2_robocasa.yaml (without it: has_affordance: false).
# Batch per GPU as in stage2_robocasa.yaml.
defaults: [stage2_base.yaml]
run:
  dir: /ckpt/awam/stage2_calvin
data:
  sources:
    - {name: calvin_abc, kind: robot, shards: ["/data/awam/calvin/robot/*.tar"]}
  validation:
    - {name: calvin_d_val, kind: robot, shards: ["/data/awam/calvin/val/robot/*.tar"]}
  stats: [/data/awam/calvin/stats.json]
