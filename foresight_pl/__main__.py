"""`python -m foresight_pl` runs the console script (DDP re-launches use this form too)."""

from foresight_pl.cli import console_main

console_main()
