"""Files: point clouds (:mod:`~scanner.io.ply`), meshes (:mod:`~scanner.io.mesh_files`),
capture folders (:mod:`~scanner.io.capture`), scan sessions (:mod:`~scanner.io.session`),
the versioned calibration file (:mod:`~scanner.io.calibration_file`) and atomic writes
(:mod:`~scanner.io.atomic`).  A new file format goes in a module here."""
