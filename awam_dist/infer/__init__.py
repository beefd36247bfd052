"""Inference: sampling, policy loading, the policy server and its client."""
