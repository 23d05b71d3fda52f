"""Rollout data: schema, shards, checks (validate, inspect, splits) and sources (synthetic, sim/, convert/)."""
