# Ablation: independent World -> Action pipeline. World prediction completes first; the action reads it as a
# fixed, detached condition at tau = 0 in a separately executed Action Expert, and the action loss never
# shapes the World. Stage I: every robot micro-batch takes the fixed-World path, its condition the clean
# targets replaced by predicted Worlds along schedule.p_predicted_world. Stage II: the samples that would read
# noisy features read the completed clean World at tau = 0, the predicted share a predicted World. Inference
# completes the World, then generates the action on it. A layer over a Stage I or Stage II config:
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/independent_pipeline.yaml
model:
  streams:
    independent_pipeline: true
