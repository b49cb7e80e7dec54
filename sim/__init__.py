"""The rendered simulator: a whole scanner in software, behind the same contracts as hardware.

It plugs into :mod:`scanner` only through entry points: ``triscan.backends``
(:func:`sim.backend.open_simulator`, a :class:`~scanner.devices.rig.Rig`) and
``triscan.serial_url_handlers`` (the ``sim://`` serial port), so ``scanner``
never imports it.

* :mod:`sim.backend`: the simulated rig (``SimRig``), its exact calibration and board placer.
* :mod:`sim.rig`: geometry and optics of the scanner; :mod:`sim.objects`: the objects;
  :mod:`sim.render`: ray-cast camera frames; :mod:`sim.camera`, :mod:`sim.projector`:
  the devices; :mod:`sim.board`: the person who holds the calibration board.
* Image formation from physics (``realism="webcam"``, :mod:`sim.realism`): :mod:`sim.laser_light`
  (stripes, mirrored and subsurface light), :mod:`sim.speckle` (the coherent field through
  the pupil), :mod:`sim.materials`, :mod:`sim.webcam` (MJPG/YUYV, vignetting, depth of
  field); :mod:`sim.view` holds the per-angle geometry they share.
* :mod:`sim.firmware` (with :mod:`sim.protocol` and :mod:`sim.motion`): the virtual board,
  reached through :mod:`sim.transport` and :mod:`sim.urlhandler`; :mod:`sim.simavr` runs
  the real C firmware instead.
* :mod:`sim.truth`: scans measured against the exact mesh.
"""
