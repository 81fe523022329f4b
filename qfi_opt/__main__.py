"""``python -m qfi_opt`` runs the ``qfi-opt`` command line."""

from .cli import run

run()
