"""``python -m scanner`` runs the ``triscan`` command line."""

from scanner.cli.main import console

console()
