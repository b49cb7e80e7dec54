"""Devices: the written contracts every backend implements, and the real drivers.

Contracts (the simulator in ``sim/`` implements the same ones):

* :mod:`scanner.devices.rig`: :class:`~scanner.devices.rig.Rig` (a whole scanner,
  opened by :func:`~scanner.devices.open.open_rig` from a
  :class:`~scanner.devices.rig.SimulatorOptions` or
  :class:`~scanner.devices.rig.HardwareOptions`), and the
  :class:`~scanner.devices.rig.BoardPlacer` protocol of calibration.
* :mod:`scanner.devices.camera`: the :class:`~scanner.devices.camera.Camera` ABC
  (frames with exposure timestamps, controls).
* :mod:`scanner.devices.projector`: the :class:`~scanner.devices.projector.Projector` ABC.
* :mod:`scanner.devices.controller`: the board, over the line protocol of
  ``firmware/PROTOCOL.md``, on any pyserial port or URL.

Drivers and tools: :mod:`~scanner.devices.v4l2` (Linux cameras),
:mod:`~scanner.devices.projector_pygame` (a projector as a second screen),
:mod:`~scanner.devices.hardware` (a real rig from the device profile),
:mod:`~scanner.devices.discovery`, :mod:`~scanner.devices.profile`,
:mod:`~scanner.devices.latency`, :mod:`~scanner.devices.doctor`,
:mod:`~scanner.devices.firmware`, :mod:`~scanner.devices.plugins` (backends found
by entry point).  A new camera backend is a :class:`~scanner.devices.camera.Camera`
subclass in a module here, beside ``v4l2.py``; it is tested by the contract suite
``tests/devices/test_camera_contract.py``.
"""
