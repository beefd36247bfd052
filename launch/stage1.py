"""Stage I pre-training (DESIGN section 5); every robot micro-batch takes the joint path until the
curriculum (awam_dist/train/schedule.py, the training issue) lands.

    accelerate launch --config_file configs/accelerate/cpu_gloo.yaml launch/stage1.py --config configs/stage1_toy.yaml
"""

from awam_dist.train.entry import main

if __name__ == "__main__":
    main(description=__doc__)
