"""Baseline failure detectors and reference probes (probes: `foresight_pl.baselines.probes`)."""
