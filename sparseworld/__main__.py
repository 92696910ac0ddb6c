"""``python -m sparseworld`` is the ``sparseworld`` command."""
import sys

from sparseworld.cli import main

sys.exit(main())
