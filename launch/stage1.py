"""Stage I pre-training (docs/design.md#stage-i-curriculum): codec calibration, World-only warmup, then Action pre-training
with the curriculum of awam_dist/train/schedule.py, on human and robot micro-batches.

    accelerate launch --config_file configs/accelerate/cpu_gloo.yaml launch/stage1.py --config configs/stage1_toy.yaml
"""

from awam_dist.train.entry import main

if __name__ == "__main__":
    main(description=__doc__, stage="stage1")
