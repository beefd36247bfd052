# Ablation: no affordance. An RGB-only World: no afd and heat streams, no codec, no L_afd/L_heat/L_rec
# (and so no codec calibration phase). A layer over a Stage I (or Stage II) config:
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/no_affordance.yaml
model:
  streams:
    afd: false
    heat: false
schedule:
  calibration_steps: 0
