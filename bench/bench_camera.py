"""Fresh frames after a change: the timestamp rule against flushing a fixed number of frames.

Runs on a real V4L2 device: a webcam, or vivid inside the qemu guest::

    python tests/vivid/guest.py -- .venv/bin/python bench/bench_camera.py --device /dev/video0

Each trial waits a random 0.1-0.5 s (the scan loop processing a step while the
driver's queue fills), switches the camera's brightness (a change whose frames
can be told from the frames before it), and then gets "the next frame" in one
of three ways: triscan's ``capture(not_before=change)``; Horus's way of
reading and dropping a fixed number of frames first (2 or 4) and taking the
next.  It prints, per method, the median time from the change to the frame
and the share of frames that still showed the old brightness (stale), plus
the decode time per frame of each raw format.
"""

from __future__ import annotations

import argparse
import select
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from linuxpy.video import device as lp
from linuxpy.video import raw

from scanner.devices.v4l2 import DECODABLE, V4L2Camera


def _level(img: np.ndarray) -> float:
    return float(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).mean())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="/dev/video0")
    ap.add_argument("--trials", type=int, default=24, help="trials per method")
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--fps", type=float, default=25)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    rng = np.random.default_rng(args.seed)
    cam = V4L2Camera(args.device, size=(w, h), fps=args.fps, buffers=4)
    ctl = cam.controls()
    if "timestamp_source" in ctl:  # vivid: stamp the start of exposure, as uvcvideo does
        cam.set_controls({"timestamp_source": 1})
    bright = ctl["brightness"]
    lo = bright.minimum + (bright.maximum - bright.minimum) // 4
    hi = bright.maximum - (bright.maximum - bright.minimum) // 4
    refs = {}
    for v in (lo, hi):
        cam.set_controls({"brightness": v})
        refs[v] = _level(cam.capture(timeout=5.0).image)
    mid = 0.5 * (refs[lo] + refs[hi])
    print(f"{cam.card} {cam.pixel_format} {w}x{h} @ {args.fps:g} fps, {cam.buffers} buffers; "
          f"brightness {lo} -> level {refs[lo]:.0f}, {hi} -> {refs[hi]:.0f}")

    def fresh(img: np.ndarray, value: int) -> bool:
        return (_level(img) > mid) == (value == hi)

    methods = ("timestamp rule", "flush 2 frames", "flush 4 frames")
    waits: dict[str, list[float]] = {m: [] for m in methods}
    stale: dict[str, int] = dict.fromkeys(methods, 0)
    value = lo
    for trial in range(args.trials * len(methods)):
        method = methods[trial % len(methods)]
        time.sleep(float(rng.uniform(0.1, 0.5)))
        value = hi if value == lo else lo
        cam._set_control("brightness", value)  # the raw change: no settle rule for anyone
        t0 = time.monotonic()
        if method == "timestamp rule":
            img = cam.capture(timeout=5.0, not_before=t0).image
        else:
            for _ in range(int(method.split()[1])):
                cam._capture(5.0, None)
            img, _ = cam._capture(5.0, None)
        waits[method].append(time.monotonic() - t0)
        stale[method] += not fresh(img, value)
    base = statistics.median(waits["flush 2 frames"])
    for m in methods:
        med = statistics.median(waits[m])
        print(f"{m:15s}: median {med * 1e3:6.1f} ms to the frame ({med / base:.2f}x flush 2), "
              f"stale {stale[m]} of {args.trials} ({100 * stale[m] / args.trials:.0f} %)")
    cam.close()

    offered = {f.fourcc: f for f in V4L2Camera.probe(args.device)[1]}
    for fourcc in DECODABLE:
        if fourcc not in offered or (w, h) not in offered[fourcc].sizes:
            continue
        with V4L2Camera(args.device, pixel_format=fourcc, size=(w, h), fps=args.fps) as c:
            for _ in range(3):
                c.capture(timeout=5.0)
            buf = None
            while buf is None:  # one raw buffer, decoded repeatedly
                select.select([c._dev.fileno()], [], [], 2.0)
                try:
                    buf = lp.dequeue_buffer(c._dev, raw.BufType.VIDEO_CAPTURE, raw.Memory.MMAP)
                except BlockingIOError:
                    continue
            data = bytes(c._maps[buf.index][:buf.bytesused])
            c._requeue(buf)
            times = []
            for _ in range(20):
                t = time.perf_counter()
                c._decode(data)
                times.append(time.perf_counter() - t)
            print(f"decode {fourcc}: {statistics.median(times) * 1e3:.2f} ms per {w}x{h} frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
