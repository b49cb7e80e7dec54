"""How long a scan takes on the scanner's devices, against the limit the camera sets.

Runs on the timed simulator (``SimulatorOptions(timing="webcam30")``, see
``sim/timing.py``): a webcam at 30 frames/s with 100 ms from the end of each
exposure to its delivery (10 ms exposure, 1 ms jitter, 1 frame in 1000 lost,
4 driver buffers), a Ciclop table (200-step motor at 1/16 microstepping: 3200
microsteps a turn) turning at the speed and acceleration Horus scans with
(200 deg/s, 200 deg/s²), 2 ms a serial line each way.  Every device and the
scan loop share one simulated clock, so the *device time* printed is what the
scan would take on that hardware, exactly, however long this machine takes to
render the frames (the wall time, printed beside it).

For today's ``run_scan`` with 1 and 2 lasers it prints the device time, the
wall time (and how much of it was rendering) and the camera-bound limit:

    limit = frames / fps + steps * move + exposure + latency

where frames = steps * (1 + lasers) (a laser-off frame and one per laser),
``move`` is one step's trapezoidal move (the table must stand still while any
frame is exposed, so moves cannot overlap exposures), and the last frame's
exposure and latency are paid once.  A loop that keeps the camera busy on
every frame slot except while the table turns reaches it; the ratio says how
far a loop is from it.

With ``--horus`` (default) it also times a Horus-style loop on the same model:
a fixed number of frames read and thrown away after every change ("flush",
``--flush``) instead of frame timestamps, and counts the frames it used that
were exposed before the change (stale: the wrong laser or table angle).

Figures (2026-12-22, ``webcam30``, 200 steps, 1280x960; device time does not depend on
the machine): today's ``run_scan`` 93.2 s with 1 laser (limit 51.4 s, 1.81x) and
119.9 s with 2 (limit 58.1 s, 2.06x), no stale frame; each capture waits about
half a frame for the next exposure start, then exposure and latency (130 ms).  The
Horus-style loop with ``--flush 2`` takes 52.9 s and 72.6 s but 399 of 400 and 599
of 600 frames it uses are stale (4 buffers and 100 ms of frames in flight); it needs
``--flush 8`` for none: 132.9 s and 192.8 s (2.59x, 3.32x).

Run: ``python bench/bench_scan_time.py [--steps 200] [--resolution 1280x960]
[--lasers 1,2] [--flush 2] [--no-horus]``; ``--resolution 320x240 --steps 20``
for a quick run.
"""

from __future__ import annotations

import argparse
import sys
import time

import scanner
from scanner.devices.camera import Frame
from scanner.devices.controller import Controller
from scanner.pipeline.laser_scan import run_scan
from sim.motion import move_time
from sim.timed_camera import TimedCamera
from sim.timing import timing_model

LASER_SETS = {1: ("left",), 2: ("left", "right")}


def open_timed(args: argparse.Namespace) -> scanner.Rig:
    width, height = args.size
    return scanner.open_rig(scanner.SimulatorOptions(width=width, height=height,
                                                     timing=args.timing, seed=args.seed))


def camera_bound(rig: scanner.Rig, steps: int, lasers: int) -> float:
    """The limit above, seconds of device time."""
    model = rig.timing
    fw = rig.firmware.settings
    spd = float(fw["steps_per_deg"])
    # One step of a full turn, in whole microsteps (as the firmware rounds targets).
    move = move_time(round(360.0 / steps * spd), float(fw["speed"]) * spd,
                     float(fw["accel"]) * spd)
    frames = steps * (1 + lasers)
    return frames / model.fps + steps * move + rig.camera.frame_exposure_s + model.latency_s


def split_device_time(rig: scanner.Rig, ctl: Controller, *,
                      captures: bool = True) -> dict[str, float]:
    """Add up the device time spent in moves, laser switches and (with ``captures``)
    captures, wrapping the instances' methods (the classes are untouched)."""
    spent = {"move": 0.0, "capture": 0.0, "laser": 0.0}
    clock = rig.clock

    def timed(kind: str, fn):
        def call(*args, **kwargs):
            t = clock.now()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[kind] += clock.now() - t
        return call

    ctl.move_to = timed("move", ctl.move_to)  # type: ignore[method-assign]
    ctl.set_laser = timed("laser", ctl.set_laser)  # type: ignore[method-assign]
    if captures:
        rig.camera.capture = timed("capture", rig.camera.capture)  # type: ignore[method-assign]
    return spent


def bench_run_scan(args: argparse.Namespace, lasers: int) -> dict[str, float]:
    with open_timed(args) as rig:
        ctl = rig.controller
        settings = scanner.ScanSettings(steps=args.steps, lasers=LASER_SETS[lasers])
        clock = rig.clock
        spent = split_device_time(rig, ctl)
        render0 = rig.simulation_seconds
        t0, w0 = clock.now(), time.perf_counter()
        result = run_scan(ctl, rig.camera, rig.exact_calibration(), settings)
        device, wall = clock.now() - t0, time.perf_counter() - w0
        if not result.complete:
            raise SystemExit(f"the scan stopped: {result.stopped_by}")
        return {"device": device, "wall": wall, "render": rig.simulation_seconds - render0,
                "limit": camera_bound(rig, args.steps, lasers),
                "frames": args.steps * (1 + lasers), "points": len(result.cloud.points),
                "lost": rig.camera.lost, "stale": 0, **spent}


def flushed(camera: TimedCamera, flush: int) -> Frame:
    """Horus' capture: read and throw away ``flush`` frames, return the next one (the
    thrown-away ones are not rendered: the same device time, less wall time)."""
    camera.discard(flush)
    return camera.capture()


def bench_horus(args: argparse.Namespace, lasers: int) -> dict[str, float]:
    with open_timed(args) as rig:
        ctl: Controller = rig.controller
        cam, clock = rig.camera, rig.clock
        spent = split_device_time(rig, ctl, captures=False)  # flushed() adds them up
        outputs = [rig.exact_calibration().laser(n).output for n in LASER_SETS[lasers]]
        render0 = rig.simulation_seconds
        t0, w0 = clock.now(), time.perf_counter()
        stale = 0
        ctl.lasers_off()
        for step in range(args.steps):
            ctl.move_to(step * 360.0 / args.steps)
            changed = clock.now()
            t = clock.now()
            stale += flushed(cam, args.flush).timestamp < changed
            spent["capture"] += clock.now() - t
            for out in outputs:
                ctl.set_laser(out, True)
                changed = clock.now()
                stale += flushed(cam, args.flush).timestamp < changed
                spent["capture"] += clock.now() - changed
                ctl.set_laser(out, False)
        ctl.lasers_off()
        device, wall = clock.now() - t0, time.perf_counter() - w0
        return {"device": device, "wall": wall, "render": rig.simulation_seconds - render0,
                "limit": camera_bound(rig, args.steps, lasers),
                "frames": args.steps * (1 + lasers), "points": 0, "lost": cam.lost,
                "stale": stale, **spent}


def size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    return int(w), int(h)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200, help="table steps a turn (200)")
    parser.add_argument("--resolution", type=size, default=(1280, 960), dest="size",
                        help="camera WxH (1280x960)")
    parser.add_argument("--lasers", default="1,2", help="laser counts to run (1,2)")
    parser.add_argument("--timing", default="webcam30", help="timing model (webcam30)")
    parser.add_argument("--flush", type=int, default=2,
                        help="frames the Horus-style loop throws away after a change (2)")
    parser.add_argument("--no-horus", action="store_false", dest="horus",
                        help="skip the Horus-style loop")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    counts = [int(n) for n in args.lasers.split(",") if n.strip()]
    model = timing_model(args.timing)
    assert model is not None
    w, h = args.size
    print(f"timed simulator {args.timing}: {model.fps:g} frames/s, latency "
          f"{model.latency_s * 1e3:.0f} ms after exposure, jitter {model.jitter_s * 1e3:g} ms, "
          f"drop rate {model.drop_rate:g}, {model.buffers} buffers, serial "
          f"{model.serial_delay_s * 1e3:g} ms a line; table {model.table_speed_deg_s:g} deg/s, "
          f"{model.table_accel_deg_s2:g} deg/s²; {w}x{h}, {args.steps} steps")
    print("device s: simulated seconds of the whole scan (of which: moving, waiting for "
          "frames, switching lasers); limit s: the camera-bound limit; wall s: this machine")
    print(f"{'loop':<16}{'lasers':>7}{'frames':>8}{'device s':>10}{'move':>7}{'frames':>8}"
          f"{'laser':>7}{'limit s':>9}{'ratio':>7}{'wall s':>9}{'render s':>10}{'points':>9}"
          f"{'lost':>6}{'stale':>7}")
    runs = [("run_scan", bench_run_scan)]
    if args.horus:
        runs.append((f"horus flush={args.flush}", bench_horus))
    for name, fn in runs:
        for n in counts:
            r = fn(args, n)
            print(f"{name:<16}{n:>7}{r['frames']:>8}{r['device']:>10.2f}{r['move']:>7.2f}"
                  f"{r['capture']:>8.2f}{r['laser']:>7.2f}{r['limit']:>9.2f}"
                  f"{r['device'] / r['limit']:>7.2f}{r['wall']:>9.1f}{r['render']:>10.1f}"
                  f"{r['points']:>9}{r['lost']:>6}{r['stale']:>7}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
