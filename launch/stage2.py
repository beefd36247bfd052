"""Stage II adaptation (docs/design.md#stage-ii): the World frozen, the Action Expert trained on robot data,
initialised from a Stage I run (``run.init_from``) with a fresh optimiser.

    accelerate launch --config_file configs/accelerate/cpu_gloo.yaml launch/stage2.py --config configs/stage2_toy.yaml \
        run.init_from=runs/stage1_toy
"""

from awam_dist.train.entry import main

if __name__ == "__main__":
    main(description=__doc__, stage="stage2")
