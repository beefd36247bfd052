# Stage II on RoboCasa (the paper: World frozen, Action Expert only, lr 1e-5, 10,000 updates) on 64 GPUs.
# Robot clips come from the RoboCasa demonstrations in LeRobot format (tools/build_lerobot.py). RoboCasa is
# simulated, so its clips carry afd/heat targets from object state: the export writes each frame's interaction
# point (the target object's contact point projected through the camera) as a feature, and the builder reads it
# (awam-build-lerobot --affordance FEATURE; docs/data.md "LeRobot"). A build without that feature gives
# unlabelled clips: set has_affordance: false, and Stage II fills their afd/heat inputs from the frozen World's
# own prediction (data.affordance_optional; docs/ablations.md, then the predicted-World row is not available).
#   accelerate launch --config_file configs/accelerate/8node_64gpu.yaml ... launch/stage2.py \
#       --config configs/stage2_robocasa.yaml
#
# Batch (stage2_base.yaml): 8 clips per GPU, one robot micro-batch per update (512 clips, as in
# Stage I). The World is frozen and runs without autograd state, so a clip keeps only the Action
# Expert's activations and the World K/V it reads (640 tokens x 3072 x 30 layers in bf16, 0.2 GiB);
# memory_plan.py plans 4.4 GiB of state per GPU under HSDP. The cost is compute: the 25% of clips that
# read a predicted World take sampler.world_steps (35) World forwards each, as inference makes them.
defaults: [stage2_base.yaml]
run:
  dir: /ckpt/awam/stage2_robocasa
data:
  sources:
    - {name: robocasa, kind: robot, shards: ["/data/awam/robocasa/robot/*.tar"]}
  validation:
    - {name: robocasa_val, kind: robot, shards: ["/data/awam/robocasa/val/robot/*.tar"]}
  stats: [/data/awam/robocasa/stats.json]
