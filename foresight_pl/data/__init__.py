"""Rollout data: schema, WebDataset shards, validation, synthetic rollouts, converters and splits."""
