"""Baseline failure detectors (SAFE, FAIL-Detect, RND, Gauge-style, probes) for `foresight evaluate`."""
