"""``python -m scanner`` runs the ``triscan`` command line."""

import sys

from scanner.cli.main import main

sys.exit(main())
