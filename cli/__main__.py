"""``python -m sambar_cli``: the `sambar` command, for launchers such as ``torchrun -m sambar_cli``."""

from .main import app

app(prog_name="sambar")
