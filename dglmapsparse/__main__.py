"""``python -m dglmapsparse``: the command line of ``cli`` (``torchrun -m dglmapsparse`` too).

May import: cli.
"""

import sys

from .cli import main

sys.exit(main())
