"""`python -m sambar_cli`: the same as the `sambar` command (torchrun launches it this way)."""

from .main import main

main()
