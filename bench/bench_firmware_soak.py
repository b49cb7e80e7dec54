"""Firmware soak: random commands to the C firmware (simavr) and the virtual firmware.

Run ``python bench/bench_firmware_soak.py --commands 100000 --seed 1`` from the
repository root (needs the AVR toolchain and simavr).  The same seeded stream
of lines goes to both firmwares and every reply is compared
(``tests/devices/test_firmware_soak.py`` holds the harness, `Soak`, and says
what is normalised).  Prints the commands sent, per kind, replies, differences,
lost and duplicated replies, unexpected resets, commands per second and wall time.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim.simavr import SimavrBoard, build_firmware  # noqa: E402 (after the path)


def _soak_module() -> object:
    """The soak test module (the harness lives with its test), imported by path."""
    path = ROOT / "tests" / "devices" / "test_firmware_soak.py"
    spec = importlib.util.spec_from_file_location("firmware_soak", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> int:
    """Run the soak; exit status 1 on any difference, lost or extra reply or reset."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--commands", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--long-wait", type=float, default=0.1,
                    help="weight of the long WAIT+STOP scenario (2.5 s each; mix total ~95)")
    ap.add_argument("--show", type=int, default=20, help="differences to print")
    ap.add_argument("--stop-at-first", action="store_true",
                    help="stop at the first difference (or lost, extra, malformed reply, reset) "
                         "and print the lines sent before it with both replies")
    args = ap.parse_args(argv)
    soak_mod = _soak_module()
    elf, harness = build_firmware()
    with SimavrBoard(elf, harness) as board:
        soak = soak_mod.Soak(board, stop_at_first=args.stop_at_first)  # type: ignore[attr-defined]
        try:
            soak.start()
            r = soak.run(args.commands, args.seed, long_wait=args.long_wait)
        finally:
            soak.close()
    print(f"seed {args.seed}: {r.commands} commands sent, {r.replies} replies compared")
    for kind, count in sorted(r.kinds.items(), key=lambda kv: -kv[1]):
        print(f"  {kind:10s} {count}")
    print(f"differences {len(r.differences)}, lost replies {r.lost}, extra replies {r.extra}, "
          f"malformed {len(r.malformed)}, unexpected resets {r.resets}, resyncs {r.resyncs}")
    print(f"wall {r.wall_s:.1f} s, simulated {r.sim_s:.1f} s, {r.rate():.1f} commands/s")
    for line in r.differences[:args.show] + r.malformed[:args.show] + soak.log[:args.show]:
        print("  " + line)
    if r.first:
        print("first fault, after these units (#, kind, bytes, replies of C and virtual):")
        for line in r.first:
            print(line)
    bad = r.differences or r.lost or r.extra or r.resets or r.malformed
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
