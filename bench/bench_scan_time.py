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

For each number of steps (``--steps 200,400,800``), lasers (1, 2) and with
and without a colour frame a step (25 ms exposure), it prints the device
time, the wall time (and how much of it was rendering), the points and their
RMS against the object's true surface for: the paced scan (``pacing="stream"``,
:mod:`scanner.pipeline.pacing`), the wait-for-each-frame loop
(``pacing="wait"``) and a Horus-style loop.  The camera-bound limit:

    limit = frames / fps + steps * move + exposure + latency

where frames = steps * (1 + lasers [+ 1 colour frame]), ``move`` is one
step's trapezoidal move (the table must stand still while any frame is
exposed, so moves cannot overlap exposures), and the last frame's exposure
and latency are paid once; the ratio says how far a loop is from it.  Device
time does not depend on the resolution (``--resolution``, 320x240 by
default); the accuracy rows (``--accuracy 1280x960``) compare both loops on
full frames.  The Horus-style loop reads and throws away a fixed number of
frames after every change (``--flush``, 2) instead of using frame times, and
counts the frames it used that were exposed before the change (stale: the
wrong laser or table angle).  Then structured light, ``--poses`` (12) table
positions with the Gray code and the Gray code with phase shift, paced and
waited.

Figures (2026-12-22, ``webcam30``; the README's table): paced 1.01-1.12x the
limit over all 12 laser configurations (200 steps, 2 lasers: 61.4 s against
58.1 s; the wait loop 119.9 s, 2.07x; flush 2: 72.6 s with 599 of 600 frames
stale), structured light 1.08x (Gray 28.4 s, 504 frames; waited 2.91x); at
1280x960 both loops give 212,054 points, RMS 13.0 µm.

Run: ``python bench/bench_scan_time.py [--steps 200,400,800] [--lasers 1,2]
[--no-texture] [--flush 2] [--no-horus] [--no-wait] [--poses 12]
[--accuracy-steps 200]``; ``--steps 20 --accuracy-steps 0 --poses 0`` for a
quick run.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time

import numpy as np

import scanner
from scanner.devices.camera import Frame
from scanner.io.calibration_file import ProjectorCalibration
from scanner.pipeline.laser_scan import run_scan
from scanner.pipeline.structured_scan import StructuredSettings, run_structured_scan
from sim.backend import SimRig, create_rig
from sim.motion import move_time
from sim.timed_camera import TimedCamera
from sim.timing import timing_model
from sim.truth import surface_distances

LASER_SETS = {1: ("left",), 2: ("left", "right")}


TEXTURE = {"exposure": 250}  # a 25 ms colour frame (the laser frames: 10 ms)


def open_timed(args: argparse.Namespace, size: tuple[int, int] | None = None) -> SimRig:
    width, height = size or args.size
    return create_rig(width=width, height=height, timing=args.timing, seed=args.seed,
                      object=args.object)


def camera_bound(rig: SimRig, steps: int, frames_per_step: int) -> float:
    """The limit above, seconds of device time."""
    model = rig.camera.timing
    fw = rig.firmware.settings
    spd = float(fw["steps_per_deg"])
    # One step of a full turn, in whole microsteps (as the firmware rounds targets).
    move = move_time(round(360.0 / steps * spd), float(fw["speed"]) * spd,
                     float(fw["accel"]) * spd)
    return steps * frames_per_step / model.fps + steps * move + rig.camera.frame_exposure_s \
        + model.latency_s


def bench_run_scan(args: argparse.Namespace, steps: int, lasers: int, texture: bool,
                   pacing: str, size: tuple[int, int] | None = None) -> dict[str, float]:
    with open_timed(args, size) as rig:
        settings = scanner.ScanSettings(steps=steps, lasers=LASER_SETS[lasers], pacing=pacing,
                                        texture_controls=TEXTURE if texture else {})
        clock = rig.clock
        render0 = rig.camera.render_seconds
        t0, w0 = clock.now(), time.perf_counter()
        result = run_scan(rig.controller, rig.camera, rig.ground_truth, settings)
        device, wall = clock.now() - t0, time.perf_counter() - w0
        if not result.complete:
            raise SystemExit(f"the scan stopped: {result.stopped_by}")
        d = surface_distances(rig.obj, result.cloud.points)
        per_step = 1 + lasers + int(texture)
        return {"device": device, "wall": wall, "render": rig.camera.render_seconds - render0,
                "limit": camera_bound(rig, steps, per_step), "frames": steps * per_step,
                "points": len(d), "rms": float(np.sqrt(np.mean(d ** 2))),
                "lost": rig.camera.lost, "stale": 0}


def flushed(camera: TimedCamera, flush: int) -> Frame:
    """Horus' capture: read and throw away ``flush`` frames, return the next one (the
    thrown-away ones are not rendered: the same device time, less wall time)."""
    camera.discard(flush)
    return camera.capture()


def bench_horus(args: argparse.Namespace, steps: int, lasers: int,
                texture: bool) -> dict[str, float]:
    with open_timed(args) as rig:
        ctl = rig.controller
        cam, clock = rig.camera, rig.clock
        outputs = [rig.ground_truth.laser(n).output for n in LASER_SETS[lasers]]
        render0 = cam.render_seconds
        t0, w0 = clock.now(), time.perf_counter()
        stale = 0
        ctl.lasers_off()
        for step in range(steps):
            ctl.move_to(step * 360.0 / steps)
            if texture:
                cam.set_controls(TEXTURE)
                changed = clock.now()
                stale += flushed(cam, args.flush).timestamp < changed
                cam.set_controls({"exposure": 100})
            changed = clock.now()
            stale += flushed(cam, args.flush).timestamp < changed
            for out in outputs:
                ctl.set_laser(out, True)
                changed = clock.now()
                stale += flushed(cam, args.flush).timestamp < changed
                ctl.set_laser(out, False)
        ctl.lasers_off()
        device, wall = clock.now() - t0, time.perf_counter() - w0
        per_step = 1 + lasers + int(texture)
        return {"device": device, "wall": wall, "render": cam.render_seconds - render0,
                "limit": camera_bound(rig, steps, per_step), "frames": steps * per_step,
                "points": 0, "rms": math.nan, "lost": cam.lost, "stale": stale}


def bench_structured(args: argparse.Namespace, patterns: str, pacing: str) -> dict[str, float]:
    """A structured-light scan of ``args.poses`` table positions, paced or waited."""
    w, h = args.size
    rig = create_rig(width=w, height=h, timing=args.timing, seed=args.seed,
                     object=args.object, projector=True)
    with rig:
        model, cam_to_proj = rig.rig.projector_truth()
        cal = dataclasses.replace(rig.ground_truth,
                                  projector=ProjectorCalibration(model, cam_to_proj, 0.0))
        settings = StructuredSettings(steps=args.poses, patterns=patterns, pacing=pacing)
        shown0 = rig.projector.shown
        t0, w0 = rig.clock.now(), time.perf_counter()
        result = run_structured_scan(rig.controller, rig.camera, rig.projector, cal, settings)
        device, wall = rig.clock.now() - t0, time.perf_counter() - w0
        if not result.complete:
            raise SystemExit(f"the scan stopped: {result.stopped_by}")
        d = surface_distances(rig.obj, result.cloud.points)
        # patterns a pose: what was shown, less the blank screens at the ends
        per_pose = (rig.projector.shown - shown0 - (2 if pacing == "wait" else 1)) // args.poses
        fw = rig.firmware.settings
        spd = float(fw["steps_per_deg"])
        move = move_time(round(360.0 / args.poses * spd), float(fw["speed"]) * spd,
                         float(fw["accel"]) * spd)
        limit = args.poses * per_pose / rig.camera.timing.fps + args.poses * move \
            + rig.camera.frame_exposure_s + rig.camera.timing.latency_s
        return {"device": device, "wall": wall, "render": rig.camera.render_seconds,
                "limit": limit, "frames": args.poses * per_pose, "points": len(d),
                "rms": float(np.sqrt(np.mean(d ** 2))), "lost": rig.camera.lost, "stale": 0}


def size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    return int(w), int(h)


def row(name: str, steps: int, lasers: int, texture: bool, r: dict[str, float]) -> str:
    rms = "" if math.isnan(r["rms"]) else f"{r['rms'] * 1e3:.1f}"
    return (f"{name:<16}{steps:>6}{lasers:>7}{'yes' if texture else 'no':>8}{r['frames']:>7}"
            f"{r['device']:>10.2f}{r['limit']:>9.2f}{r['device'] / r['limit']:>7.2f}"
            f"{r['wall']:>8.1f}{r['render']:>8.1f}{r['points']:>9}{rms:>8}{r['lost']:>6}"
            f"{r['stale']:>7}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", default="200,400,800", help="table steps a turn (200,400,800)")
    parser.add_argument("--resolution", type=size, default=(320, 240), dest="size",
                        help="camera WxH of the timing table (320x240: device time does not "
                             "depend on it)")
    parser.add_argument("--accuracy", type=size, default=(1280, 960),
                        help="camera WxH of the accuracy comparison (1280x960)")
    parser.add_argument("--accuracy-steps", type=int, default=200)
    parser.add_argument("--lasers", default="1,2", help="laser counts to run (1,2)")
    parser.add_argument("--no-texture", action="store_false", dest="texture",
                        help="skip the rows with a colour frame a step")
    parser.add_argument("--timing", default="webcam30", help="timing model (webcam30)")
    parser.add_argument("--object", default="vase")
    parser.add_argument("--flush", type=int, default=2,
                        help="frames the Horus-style loop throws away after a change (2)")
    parser.add_argument("--no-horus", action="store_false", dest="horus",
                        help="skip the Horus-style loop")
    parser.add_argument("--no-wait", action="store_false", dest="wait",
                        help="skip the wait-for-each-frame loop in the table")
    parser.add_argument("--poses", type=int, default=12,
                        help="table poses of the structured-light rows (12; 0: none)")
    parser.add_argument("--memory", action="store_true",
                        help="only the paced scan's peak traced memory (tracemalloc) for each "
                             "--steps, 2 lasers: flat if the queues are bounded")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    counts = [int(n) for n in args.lasers.split(",") if n.strip()]
    step_counts = [int(n) for n in args.steps.split(",") if n.strip()]
    model = timing_model(args.timing)
    assert model is not None
    w, h = args.size
    print(f"timed simulator {args.timing}: {model.fps:g} frames/s, latency "
          f"{model.latency_s * 1e3:.0f} ms after exposure, jitter {model.jitter_s * 1e3:g} ms, "
          f"drop rate {model.drop_rate:g}, {model.buffers} buffers, serial "
          f"{model.serial_delay_s * 1e3:g} ms a line; table {model.table_speed_deg_s:g} deg/s, "
          f"{model.table_accel_deg_s2:g} deg/s²; {w}x{h}; object {args.object}")
    print("device s: simulated seconds of the whole scan; limit s: the camera-bound limit; "
          "wall/render s: this machine; rms µm: against the object's true surface")
    header = (f"{'loop':<16}{'steps':>6}{'lasers':>7}{'texture':>8}{'frames':>7}"
              f"{'device s':>10}{'limit s':>9}{'ratio':>7}{'wall s':>8}{'render':>8}"
              f"{'points':>9}{'rms µm':>8}{'lost':>6}{'stale':>7}")
    print(header)
    if args.memory:
        import tracemalloc

        for steps in step_counts:
            tracemalloc.start()
            r = bench_run_scan(args, steps, 2, False, "stream")
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            print(f"paced {steps} steps, 2 lasers, {w}x{h}: peak traced memory "
                  f"{peak / 2**20:.1f} MiB ({r['points']} points kept)", flush=True)
        return 0
    textures = [False, True] if args.texture else [False]
    for steps in step_counts:
        for n in counts:
            for tex in textures:
                runs = [("paced", lambda s, n, t: bench_run_scan(args, s, n, t, "stream"))]
                if args.wait:
                    runs.append(("wait", lambda s, n, t: bench_run_scan(args, s, n, t, "wait")))
                if args.horus:
                    runs.append((f"horus flush={args.flush}",
                                 lambda s, n, t: bench_horus(args, s, n, t)))
                for name, fn in runs:
                    print(row(name, steps, n, tex, fn(steps, n, tex)), flush=True)
    if args.poses:
        print(f"\nstructured light: {args.poses} poses, a 60 Hz projector (a pattern is on "
              "screen from the next refresh; the host allows one refresh)")
        print(header.replace("texture", "pattern"))
        for patterns in ("gray", "phase"):
            for pacing, name in (("stream", "paced"), ("wait", "wait")):
                r = bench_structured(args, patterns, pacing)
                print(row(name, args.poses, 0, False, r).replace("      no", f"{patterns:>8}"),
                      flush=True)
    if args.accuracy_steps:
        aw, ah = args.accuracy
        print(f"\naccuracy at {aw}x{ah}, {args.accuracy_steps} steps, 2 lasers, webcam "
              f"realism off (the default simulator):")
        print(header)
        for pacing, name in (("stream", "paced"), ("wait", "wait")):
            r = bench_run_scan(args, args.accuracy_steps, 2, False, pacing, args.accuracy)
            print(row(name, args.accuracy_steps, 2, False, r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
