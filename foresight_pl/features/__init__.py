"""Stage 3: extract world-model features z_h / z_p (Lightning predict + writer) and the feature-shard format."""
