"""Safe reading of files the package did not necessarily write itself (checkpoints)."""
