"""The ``triscan`` command line, one module per command (:mod:`~scanner.cli.main` builds the
parser; commands of other packages plug in through the ``triscan.commands`` entry point).
The commands only parse options and print: the work is the public API of :mod:`scanner`."""
