"""Evaluation: rollout-level metrics, the cross-validation protocol, α selection, reports and figures."""
