"""What people look at: preview pictures (:mod:`~scanner.report.preview`), the
self-contained HTML report (:mod:`~scanner.report.html`, with its WebGL viewer
``viewer.js``) and a session's report (:mod:`~scanner.report.session_report`)."""
