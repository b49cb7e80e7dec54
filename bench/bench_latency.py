"""Camera frame-time lag: measured against the truth, and what it does to a scan.

The simulator's late-stamping camera (``stamp_lag_s``: frames stamped that long
after their exposure) is measured with :func:`scanner.devices.latency.measure_camera_lag`;
then a short scan runs uncorrected and with the measured lag, and the points are
compared with the true surface::

    python bench/bench_latency.py [--steps 12] [--size 320x240]

Prints, per true lag: the measured lag, and for both scans the point count and
the share of points more than 0.5 mm off the true surface.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from scanner.devices.controller import Controller
from scanner.devices.latency import measure_camera_lag
from scanner.pipeline.laser_scan import ScanSettings, run_scan
from sim.backend import create_rig
from sim.truth import surface_distances


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--lags", default="0,0.05,0.15,0.3", help="true lags, seconds")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    for lag in (float(x) for x in args.lags.split(",")):
        rig = create_rig(width=w, height=h, noise=False, stamp_lag_s=lag)
        try:
            with Controller(rig.port) as c:
                c.identify()
                res = {}
                for name in ("uncorrected", "measured"):
                    if name == "measured":
                        m = measure_camera_lag(c, rig.camera, 0)
                        rig.camera.timestamp_lag_s = m.lag_s
                    cloud = run_scan(c, rig.camera, rig.ground_truth,
                                     ScanSettings(steps=args.steps)).cloud
                    far = (surface_distances(rig.obj, cloud.points) > 0.5) if len(cloud) \
                        else np.zeros(0, bool)
                    res[name] = (len(cloud), 100 * float(far.mean()) if len(far) else 0.0)
        finally:
            rig.close()
        print(f"true lag {lag * 1e3:5.0f} ms: measured {m.lag_s * 1e3:6.1f} ms; "
              f"uncorrected {res['uncorrected'][0]:5d} points, {res['uncorrected'][1]:5.1f} % "
              f"> 0.5 mm off; with the measured lag {res['measured'][0]:5d} points, "
              f"{res['measured'][1]:5.2f} % off")
    return 0


if __name__ == "__main__":
    sys.exit(main())
