"""Benchmark of the C firmware: memory use and command round trips under simavr.

Run ``python bench/bench_firmware.py`` from the repository root (needs the
AVR toolchain and simavr; ``./install.sh`` installs them).  Prints:

* flash and RAM use of ``firmware/build/triscan.elf`` (from ``avr-size -A``;
  flash = .text + .data, static RAM = .data + .bss + .noinit) against the
  ATmega328P's 32 KiB flash (less 512 bytes of Optiboot) and 2 KiB RAM, and
  ``avr-size -C`` where the toolchain's avr-size has that option;
* the round-trip latency of ``PING`` and ``POS`` through the simavr harness's
  pty (write a line, read its reply), median and 95th percentile, and the same
  through `VirtualFirmware` / `VirtualSerial` in this process as a baseline,
  with the ratios;
* how fast simavr ran: simulated time per wall-clock time during the run.

Both boards are simulated rigs opened through the public API
(``scanner.open_rig(scanner.SimulatorOptions(firmware="simavr"))`` and the
default ``firmware="virtual"``); the round trips go through each rig's own
serial port (the simulator's ``port``: the pty, or the in-process serial
object), below the :class:`~scanner.devices.controller.Controller`.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

import serial

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import scanner
from sim.simavr import build_firmware

FLASH_BYTES = 32 * 1024 - 512  # ATmega328P flash less the Uno's Optiboot
RAM_BYTES = 2 * 1024
# The camera is not under test: a small one, so that opening the rig renders little.
CAMERA = {"width": 64, "height": 48, "noise": False}


def section_sizes(elf: Path) -> dict[str, int]:
    """Section name -> size in bytes, from ``avr-size -A``."""
    out = subprocess.run(["avr-size", "-A", str(elf)], capture_output=True, text=True,
                         check=True).stdout
    sizes = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sizes[parts[0]] = int(parts[1])
    return sizes


def print_memory(elf: Path) -> None:
    sizes = section_sizes(elf)
    flash = sizes.get(".text", 0) + sizes.get(".data", 0)
    ram = sizes.get(".data", 0) + sizes.get(".bss", 0) + sizes.get(".noinit", 0)
    print(f"firmware {elf}")
    print(f"  flash {flash:6d} B  ({100 * flash / FLASH_BYTES:5.1f} % of {FLASH_BYTES} B)"
          f"   .text {sizes.get('.text', 0)}  .data {sizes.get('.data', 0)}")
    print(f"  RAM   {ram:6d} B  ({100 * ram / RAM_BYTES:5.1f} % of {RAM_BYTES} B, static;"
          f" the stack lives in the rest)   .bss {sizes.get('.bss', 0)}"
          f"  .noinit {sizes.get('.noinit', 0)}")
    if sizes.get(".eeprom"):
        print(f"  EEPROM {sizes['.eeprom']} B initialised")
    proc = subprocess.run(["avr-size", "-C", "--mcu=atmega328p", str(elf)],
                          capture_output=True, text=True)
    if proc.returncode == 0:
        print("  avr-size -C:")
        for line in proc.stdout.strip().splitlines():
            if line.strip():
                print("    " + line)


def read_reply(port: serial.SerialBase) -> bytes:
    while True:
        raw = port.readline()
        if not raw.endswith(b"\n"):
            raise TimeoutError("no reply")
        if not raw.startswith(b"#"):
            return raw


def round_trips(port: serial.SerialBase, line: bytes, count: int) -> list[float]:
    """Seconds from writing ``line`` to reading its reply, ``count`` times."""
    times = []
    for _ in range(count):
        t0 = time.perf_counter()
        port.write(line)
        read_reply(port)
        times.append(time.perf_counter() - t0)
    return times


def sync(port: serial.SerialBase) -> None:
    port.reset_input_buffer()
    port.write(b"\n")
    for _ in range(40):
        port.write(b"PING\n")
        try:
            if read_reply(port).strip() == b"ok":
                break
        except TimeoutError:
            continue
    else:
        raise TimeoutError("the board does not answer PING")
    time.sleep(0.05)
    port.reset_input_buffer()


def stats(times: list[float]) -> tuple[float, float]:
    """Median and 95th percentile, milliseconds."""
    ms = sorted(t * 1e3 for t in times)
    return statistics.median(ms), ms[min(len(ms) - 1, round(0.95 * (len(ms) - 1)))]


def measure(port: serial.SerialBase, pings: int, pos: int) -> dict[str, list[float]]:
    sync(port)
    round_trips(port, b"PING\n", 20)  # warm up
    return {"PING": round_trips(port, b"PING\n", pings), "POS": round_trips(port, b"POS\n", pos)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pings", type=int, default=500, help="PING round trips")
    parser.add_argument("--pos", type=int, default=200, help="POS round trips")
    args = parser.parse_args(argv)

    elf, _ = build_firmware()
    print_memory(elf)
    print()

    with scanner.open_rig(scanner.SimulatorOptions(firmware="simavr", **CAMERA)) as rig:
        board = rig.firmware  # the real firmware in simavr, behind the pty rig.port
        port = serial.Serial(rig.port, 115200, timeout=2.0)
        try:
            wall0, sim0 = time.monotonic(), board.sim_us
            avr = measure(port, args.pings, args.pos)
            sim_speed = (board.sim_us - sim0) / 1e6 / (time.monotonic() - wall0)
        finally:
            port.close()

    with scanner.open_rig(scanner.SimulatorOptions(**CAMERA)) as rig:
        vport = rig.port  # the Python virtual firmware behind an in-process serial object
        vport.timeout = 2.0
        virtual = measure(vport, args.pings, args.pos)

    print("round trip through the port (write a line, read its reply), milliseconds")
    print(f"  {'command':8s} {'n':>5s} {'simavr med':>11s} {'p95':>7s} "
          f"{'virtual med':>12s} {'p95':>7s} {'ratio med':>10s} {'p95':>7s}")
    for cmd in ("PING", "POS"):
        a_med, a_p95 = stats(avr[cmd])
        v_med, v_p95 = stats(virtual[cmd])
        print(f"  {cmd:8s} {len(avr[cmd]):5d} {a_med:11.3f} {a_p95:7.3f} {v_med:12.3f} "
              f"{v_p95:7.3f} {a_med / v_med:9.1f}x {a_p95 / v_p95:6.1f}x")
    # at 115200 baud 8N1 a byte takes 86.8 us on the wire: the floor for the real board
    wire = {"PING": (5 + 4) * 86.8e-3, "POS": (4 + 11) * 86.8e-3}
    print(f"  UART time on a real board at 115200 baud (line + CRLF reply): "
          f"PING {wire['PING']:.2f} ms, POS {wire['POS']:.2f} ms")
    print(f"simavr ran at {sim_speed:.2f}x real time during the round trips")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
