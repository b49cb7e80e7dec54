"""The board's firmware sources, as the data package ``scanner.firmware``.

``scanner/firmware`` is a link to this folder, so the wheel ships the C sources,
Makefiles and udev rule as package data (pyproject.toml's package-data), and
:mod:`scanner.devices.firmware` finds them with importlib.resources and builds them.
Nothing here is Python code to import.
"""
