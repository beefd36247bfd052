# Human-data scaling, 20% (the paper's scaling table): each human source reads a fixed 20% of its shards
# (data/subset.py: ranked by a hash of the file name, so the subsets are nested and the same on every rank, seed
# and resume); the 1:1 human:robot mix, the robot data and the updates are the full run's, so the subset repeats
# more often. 0% is no_human_data.yaml, 100% the base config. A layer over a Stage I config:
#   launch/stage1.py --config configs/stage1_paper.yaml --config configs/ablations/human_data_20.yaml
data:
  human_subset: 0.2
