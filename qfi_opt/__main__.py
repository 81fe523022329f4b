"""``python -m qfi_opt`` runs the ``qfi-opt`` command line."""

import sys

from .cli import main

sys.exit(main())
