"""What a scan becomes: point clouds (:mod:`~scanner.models.cloud`), the lasers' clouds
merged (:mod:`~scanner.models.lasers`), meshes (:mod:`~scanner.models.mesh`, one
module per reconstruction method) and registration of poses
(:mod:`~scanner.models.register`).  Open3D is imported on first use
(:mod:`~scanner.models.o3d`)."""
