"""Camera frame-time lag: measured against the truth, and what it does to a scan.

The simulator's late-stamping camera (``stamp_lag_s``: frames stamped that long
after their exposure) is measured with :func:`scanner.devices.latency.measure_camera_lag`;
then a short scan runs uncorrected and with the measured lag, and the points are
compared with the true surface::

    python bench/bench_latency.py [--steps 12] [--size 320x240]

Rigs and scans go through the public API (``scanner.open_rig``, ``scanner.ScanJob``):
the uncorrected scan and the measurement on the rig with the fault, the corrected
scan on the same simulator opened again with the measured lag
(``SimulatorOptions.camera_lag_s``, what a device profile gives a real scan).

Prints, per true lag: the measured lag, and for both scans the point count and
the share of points more than 0.5 mm off the true surface.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import scanner
from scanner.devices.latency import measure_camera_lag
from sim.truth import surface_distances


def scan(rig: scanner.Rig, steps: int) -> tuple[int, float]:
    """Points of a ``steps``-step scan with the exact calibration, and the % > 0.5 mm off."""
    result = scanner.ScanJob(rig, rig.exact_calibration(), scanner.ScanSettings(steps=steps)).run()
    if result.error is not None:
        raise SystemExit(f"the scan stopped: {result.stopped_by}")
    cloud = result.cloud
    far = (surface_distances(rig.obj, cloud.points) > 0.5) if len(cloud) else np.zeros(0, bool)
    return len(cloud), 100 * float(far.mean()) if len(far) else 0.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--lags", default="0,0.05,0.15,0.3", help="true lags, seconds")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    for lag in (float(x) for x in args.lags.split(",")):
        options = scanner.SimulatorOptions(width=w, height=h, noise=False,
                                           faults={"stamp_lag_s": lag})
        res = {}
        with scanner.open_rig(options) as rig:
            res["uncorrected"] = scan(rig, args.steps)
            m = measure_camera_lag(rig.controller, rig.camera, 0)
        with scanner.open_rig(dataclasses.replace(options, camera_lag_s=m.lag_s)) as rig:
            res["measured"] = scan(rig, args.steps)
        print(f"true lag {lag * 1e3:5.0f} ms: measured {m.lag_s * 1e3:6.1f} ms; "
              f"uncorrected {res['uncorrected'][0]:5d} points, {res['uncorrected'][1]:5.1f} % "
              f"> 0.5 mm off; with the measured lag {res['measured'][0]:5d} points, "
              f"{res['measured'][1]:5.2f} % off")
    return 0


if __name__ == "__main__":
    sys.exit(main())
