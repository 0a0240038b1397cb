"""`python -m dvlo ...` is the same as the `dvlo` command (and what torchrun launches)."""

from dvlo.cli import main

main()
