"""Pure numeric processing: arrays in, arrays out, no devices and no files.

* :mod:`~scanner.processing.laser`: the laser stripe's sub-pixel centre per row.
* :mod:`~scanner.processing.structured`: projector patterns and their decoding,
  one module per pattern family (a new family goes there).
* :mod:`~scanner.processing.triangulate`: camera rays against laser planes.
* :mod:`~scanner.processing.procam`: camera rays against projector rays.
* :mod:`~scanner.processing.geometry`: camera model, planes, rigid transforms.
"""
