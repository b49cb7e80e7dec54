"""Long operations built from devices, processing, models and files.

* :mod:`~scanner.pipeline.job`: the observable :class:`~scanner.pipeline.job.Job`
  (events, pause, resume, stop).
* :mod:`~scanner.pipeline.laser_scan`, :mod:`~scanner.pipeline.structured_scan`: the
  scan loops.
* :mod:`~scanner.pipeline.scan_job`: a scan as a job, resuming a session, writing the
  scan's files.
* :mod:`~scanner.pipeline.plan`: what a session records (settings, rig, models,
  outputs), versioned.
* :mod:`~scanner.pipeline.reprocess`: a session's points again with other settings.
* :mod:`~scanner.pipeline.models`: merge and mesh after the scan.
"""
