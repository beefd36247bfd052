"""Evaluation of trained policies: what the policy benchmark (tools/bench_policy.py) and the closed-loop
evaluator (tools/eval_metaworld.py) are made of.

- ``metrics``: action MSE, the afd peak error, success intervals and paired tests.
- ``baselines``: the trivial answers on the same inputs (zeros, per-task mean, ridge regressions).
- ``open_loop``: the policy's sampler and the baselines on stored clips.
- ``metaworld_loop``: closed-loop episodes on MetaWorld through the policy client.
- ``jobs``: the benchmark's processes as a dependency graph.
- ``benchmark``: the benchmark's stages (data, training, evaluation) over those.
- ``report``: the benchmark's report, table and picture.

Dependencies point one way: eval reads data, model and infer (and checkpoints through
``awam_dist.distributed.checkpoint``/``verify``); nothing in the library imports eval.
"""
