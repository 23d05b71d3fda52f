"""Stage 3: the feature-kind table (kinds.py), world-model features z_h / z_p (Lightning predict + writer),
the pooled frame and colour edges, and the feature-shard format."""
