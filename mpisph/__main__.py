"""``python -m mpisph``: see cli.py."""
import sys

from .cli import main

sys.exit(main())
