"""``python -m diagrams.momentum_observer``: see the package docstring."""

import sys

from diagrams.momentum_observer import main

sys.exit(0 if main() else 1)
