"""Privileged experts that drive with the world's exact state (data collection and reference scores).

Import the expert you need (``dtcp_bench.experts.rule_based``, ``dtcp_bench.experts.roach``): this package
imports nothing itself, so loading one expert never pulls in another's dependencies.
"""
