"""Baseline failure scorers (SAFE, FAIL-Detect logpZO, RND / RND-OtAt, Gauge-style) and reference probes.

Scorers only: each fits on feature-shard episodes and scores them per call; evaluation/baseline_runner.py runs
them per fold beside the heads.
"""
