# Ablation: independent World -> Action pipeline. The World is completed first and the action reads it as a
# fixed, detached condition (the action loss never shapes the World). A layer over a Stage I config:
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/independent_pipeline.yaml
model:
  streams:
    independent_pipeline: true
