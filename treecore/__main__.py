"""``python -m treecore ...``: the ``treecore`` command line, where its script is not on PATH."""
import sys

from .cli import main

sys.exit(main())
