"""The live web interface (``triscan ui``): a front end like the command line.

``app`` (the ASGI routes) and ``security`` (token, cookie, Origin, bounded bodies) face
the browser; ``bench`` holds the open rig, the job and the pages watching, ``live`` the
camera loop and ``overlay`` what it draws; ``jobs`` words jobs and sessions as JSON;
``plugins`` is the interface the calibration wizard (``calibration.web``) plugs in by.
The page itself is ``static/``; every route and message is in ``API.md``.
Importing this package imports no server (the wizard imports ``plugins``).
"""
