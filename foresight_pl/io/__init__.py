"""Low-level I/O: safe reading of checkpoints the package did not necessarily write itself, tensor digests."""
