"""``python -m mpisph``: the ``mpisph`` command (cli.py)."""
import sys

from .cli import command

sys.exit(command())
