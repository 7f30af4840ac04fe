"""``python -m mpisph``: see cli.py."""
import sys

from ._deps import exec_with_huge_pages

exec_with_huge_pages()   # before MPI starts (glibc reads the tunable at start-up)

from .cli import main  # noqa: E402

sys.exit(main())
