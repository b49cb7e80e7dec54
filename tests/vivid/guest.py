"""Run a command in a small qemu guest whose /dev/video0 is the vivid virtual camera.

The guest boots Debian's own amd64 kernel with an initramfs of busybox and the virtio,
9p and vivid modules (``build.sh`` makes both and caches them), mounts the host's root
read-only over 9p, chroots into it and runs the command in the repository, so the host's
python and the repository's ``.venv`` work unchanged. A second, writable 9p share is the
run's folder: the guest sees it at `GUEST_OUT` (also in the command's environment as
``TRISCAN_GUEST_OUT``), the host at ``GuestResult.out_dir``.

Only the standard library is used, so that this file also runs on its own::

    python tests/vivid/guest.py -- ls -l /dev/video0
    python tests/vivid/guest.py -e TRISCAN_V4L2_DEVICE=/dev/video0 -- \\
        .venv/bin/python -m pytest tests/devices/test_camera_contract.py -q

Environment: ``TRISCAN_VIVID_CACHE`` (where build.sh caches the kernel and initramfs),
``TRISCAN_VIVID_ACCEL`` (``kvm`` or ``tcg``; by default KVM only where the CPU shows
hardware virtualisation and /dev/kvm can be opened), ``TRISCAN_VIVID_BUSYBOX``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import platform
import re
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
BUILD_SH = HERE / "build.sh"
INIT = HERE / "init"

#: Where the run's folder is inside the guest (a mount on the guest's tmpfs /tmp).
GUEST_OUT = "/tmp/triscan-guest-out"
#: One vivid instance with one video capture node (``node_types`` bit 0) and one input of
#: type webcam (discrete frame sizes and intervals, like a USB camera). vivid's
#: error-injection controls stay (``no_error_inj=1`` drops them): the contract uses its
#: "Disconnect" button to unplug the camera, so a test must never press every button.
DEFAULT_VIVID_OPTIONS = "n_devs=1 node_types=0x1 num_inputs=1 input_types=0x0"

MARK_START = "TRISCAN-GUEST-START"
MARK_EXIT = "TRISCAN-GUEST-EXIT"
MARK_FAIL = "TRISCAN-GUEST-FAIL"
RC_FILE = ".triscan-guest-rc"

_BUILD_TIMEOUT_S = 900.0  # a cold build downloads a 70 MB package
_POWEROFF_GRACE_S = 20.0  # after the exit marker, for qemu to notice the power-off
_TAIL_LINES = 40
_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
# Searched, not matched at the start: output without a final newline runs into the marker.
_EXIT_LINE = re.compile(MARK_EXIT + r" (\d+)$")


class GuestError(RuntimeError):
    """The guest could not be built, booted or set up, or did not finish in time."""


@dataclass(frozen=True)
class GuestResult:
    """What one guest run gave.

    Attributes
    ----------
    rc : int
        The command's exit status inside the guest.
    output : str
        The guest's console (the command's stdout and stderr, and the harness's marker
        lines), with ``\\r`` removed.
    seconds : float
        Wall time of the run from starting qemu until it stopped.
    out_dir : Path
        The run's folder on the host (the guest's `GUEST_OUT`).
    boot_seconds : float or None
        The guest's uptime when the command started (None if it never did).
    """

    rc: int
    output: str
    seconds: float
    out_dir: Path
    boot_seconds: float | None = None


# --------------------------------------------------------------------------- checks


def _is_static_elf(path: Path) -> bool:
    """True if ``path`` is an ELF executable without a program interpreter (PT_INTERP)."""
    with path.open("rb") as f:
        head = f.read(64)
        if len(head) < 64 or head[:4] != b"\x7fELF" or head[4] != 2:  # 64-bit only
            return False
        order = "<" if head[5] == 1 else ">"
        phoff, = struct.unpack_from(order + "Q", head, 32)
        phentsize, phnum = struct.unpack_from(order + "HH", head, 54)
        f.seek(phoff)
        table = f.read(phentsize * phnum)
    return all(struct.unpack_from(order + "I", table, i * phentsize)[0] != 3  # PT_INTERP
               for i in range(phnum))


def _which(tool: str) -> str | None:
    """``shutil.which`` that also looks in the sbin folders a user's PATH may lack."""
    return shutil.which(tool) or shutil.which(tool, path="/usr/sbin:/sbin")


def missing() -> str | None:
    """Why the vivid guest cannot run here, or None if it can.

    Returns
    -------
    str or None
        One sentence naming what is missing and how to get it, or None.
    """
    if os.environ.get("TRISCAN_IN_GUEST"):
        return "this is already the vivid guest (no qemu inside qemu)"
    if platform.machine() != "x86_64":
        return f"the vivid guest needs an x86_64 host, not {platform.machine()}"
    if _which("qemu-system-x86_64") is None:
        return "qemu-system-x86_64 is not installed (./install.sh --test installs qemu-system-x86)"
    busybox = Path(os.environ.get("TRISCAN_VIVID_BUSYBOX", "/bin/busybox"))
    if not busybox.is_file():
        return f"{busybox} is missing (./install.sh --test installs busybox-static)"
    if not _is_static_elf(busybox):
        return (f"{busybox} is not a static busybox (the busybox package?); "
                "./install.sh --test installs busybox-static")
    for tool, package in (("cpio", "cpio"), ("depmod", "kmod"), ("modprobe", "kmod"),
                          ("apt-get", "apt"), ("dpkg-deb", "dpkg")):
        if _which(tool) is None:
            return f"{tool} is not installed (./install.sh --test installs {package})"
    return None


def accelerator() -> str:
    """``"kvm"`` or ``"tcg"``: which qemu accelerator `run_in_guest` uses here.

    KVM only where ``/dev/kvm`` opens and the CPU shows VT-x or AMD-V: inside a VM
    without nested virtualisation /dev/kvm can exist and open while guests never run.
    ``TRISCAN_VIVID_ACCEL`` overrides the choice.

    Returns
    -------
    str
        The accelerator's qemu name.
    """
    forced = os.environ.get("TRISCAN_VIVID_ACCEL", "").strip().lower()
    if forced in ("kvm", "tcg"):
        return forced
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
        fd = os.open("/dev/kvm", os.O_RDWR | os.O_CLOEXEC)
    except OSError:
        return "tcg"
    os.close(fd)
    return "kvm" if ("vmx" in flags or "svm" in flags) else "tcg"


# --------------------------------------------------------------------------- build


def build(*, timeout_s: float = _BUILD_TIMEOUT_S) -> tuple[Path, Path]:
    """Build (or find in the cache) the guest's kernel and initramfs.

    Parameters
    ----------
    timeout_s : float, optional
        Deadline for build.sh; a cold build downloads the kernel package.

    Returns
    -------
    tuple of Path
        ``(kernel, initrd)``.

    Raises
    ------
    GuestError
        If build.sh fails or does not finish in time; the message holds its last lines.
    """
    try:
        proc = subprocess.run(["bash", str(BUILD_SH)], capture_output=True, text=True,
                              timeout=timeout_s, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired as exc:
        raise GuestError(f"{BUILD_SH} did not finish within {timeout_s:.0f} s") from exc
    if proc.returncode != 0:
        errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("build.sh:")]
        raise GuestError(errors[-1] if errors else
                         f"{BUILD_SH} failed ({proc.returncode}):\n{_tail(proc.stderr)}")
    paths = dict(ln.split(" ", 1) for ln in proc.stdout.splitlines() if " " in ln)
    try:
        kernel, initrd = Path(paths["kernel"]), Path(paths["initrd"])
    except KeyError as exc:
        raise GuestError(f"{BUILD_SH} printed no {exc} line:\n{proc.stdout}") from exc
    return kernel, initrd


# --------------------------------------------------------------------------- running


def guest_script(argv: Sequence[str], env: dict[str, str] | None = None,
                 repo: Path = REPO) -> str:
    """The POSIX shell script that runs ``argv`` in the guest (its cmd.sh).

    Parameters
    ----------
    argv : sequence of str
        The command; a relative program path is relative to ``repo``.
    env : dict, optional
        Variables added to (or replacing) the guest's base environment.
    repo : Path, optional
        The folder the command runs in.

    Returns
    -------
    str
        The script; every word is quoted, so any argument or value is passed as it is.

    Raises
    ------
    ValueError
        If ``argv`` is empty or a variable's name is not a shell name.
    """
    if not argv:
        raise ValueError("no command to run in the guest")
    base = {
        "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "HOME": "/tmp",
        "TMPDIR": "/tmp",
        "LANG": "C.UTF-8",
        "TERM": "dumb",  # the console is a tty: no colour codes in the captured output
        "PYTHONDONTWRITEBYTECODE": "1",  # the host's root is read-only here
        "TRISCAN_GUEST_OUT": GUEST_OUT,
        "TRISCAN_IN_GUEST": "1",
    }
    merged = {**base, **(env or {})}
    for name in merged:
        if not _ENV_NAME.fullmatch(name):
            raise ValueError(f"not a valid environment variable name: {name!r}")
    lines = ["# written by tests/vivid/guest.py", f"cd {shlex.quote(str(repo))} || exit 125"]
    lines += [f"export {name}={shlex.quote(value)}" for name, value in merged.items()]
    lines.append("exec " + " ".join(shlex.quote(str(arg)) for arg in argv))
    return "\n".join(lines) + "\n"


def _tail(text: str | list[str], n: int = _TAIL_LINES) -> str:
    lines = text.splitlines() if isinstance(text, str) else text
    return "\n".join(lines[-n:])


try:  # looked up here: between fork and exec only the call itself is safe
    _prctl = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):
    _prctl = None


def _die_with_parent() -> None:
    """In the child before exec: get SIGKILL when the parent dies, so no qemu outlives it."""
    if _prctl is not None:
        _prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _qemu_argv(kernel: Path, initrd: Path, out_dir: Path, memory_mb: int) -> list[str]:
    qemu = _which("qemu-system-x86_64") or "qemu-system-x86_64"
    accel = ["-accel", "kvm", "-cpu", "host"] if accelerator() == "kvm" else \
        ["-accel", "tcg,thread=multi", "-cpu", "max"]
    # quiet/loglevel: kernel messages stay off the console that the command writes to;
    # panic=-1 with -no-reboot: a guest that dies stops qemu instead of rebooting.
    append = "console=ttyS0 panic=-1 quiet loglevel=3 mitigations=off"
    return [
        qemu, "-nodefaults", "-no-user-config", "-display", "none", "-monitor", "none",
        "-chardev", "stdio,id=console,signal=off", "-serial", "chardev:console",
        *accel, "-smp", "2", "-m", str(memory_mb), "-no-reboot",
        "-kernel", str(kernel), "-initrd", str(initrd), "-append", append,
        "-virtfs", "local,path=/,mount_tag=triscan-root,security_model=none,readonly=on,"
                   "multidevs=remap",
        "-virtfs", f"local,path={out_dir},mount_tag=triscan-out,security_model=none",
        "-device", "virtio-rng-pci",  # the guest's getrandom() need not wait for entropy
    ]


def run_in_guest(argv: Sequence[str], *, timeout_s: float = 240,
                 env: dict[str, str] | None = None, out_dir: Path | None = None,
                 vivid_options: str = DEFAULT_VIVID_OPTIONS, memory_mb: int = 1536,
                 echo: Callable[[str], None] | None = None) -> GuestResult:
    """Boot the vivid guest, run ``argv`` in the repository there, and power off.

    Parameters
    ----------
    argv : sequence of str
        The command, e.g. ``[".venv/bin/python", "-m", "pytest", ...]``; it runs in the
        repository's folder with HOME=/tmp, PYTHONDONTWRITEBYTECODE=1 and
        TRISCAN_GUEST_OUT set. The host's root is read-only there; /tmp is a tmpfs.
    timeout_s : float, optional
        Deadline for the guest run (booting included, building not: that has its own).
    env : dict, optional
        More environment variables for the command.
    out_dir : Path, optional
        The run's folder (made if missing); by default a new temporary folder, which the
        caller removes.
    vivid_options : str, optional
        vivid's module options.
    memory_mb : int, optional
        The guest's memory.
    echo : callable, optional
        Called with each console line as it arrives (e.g. ``print``).

    Returns
    -------
    GuestResult
        The exit status, console output, time and run folder.

    Raises
    ------
    GuestError
        If the harness cannot run here (see `missing`), the build fails, the guest cannot
        be set up (no /dev/video0, say), it stops without an exit status, or it does not
        finish within ``timeout_s``; the message holds the last console lines.
    """
    reason = missing()
    if reason is not None:
        raise GuestError(f"the vivid guest cannot run here: {reason}")
    script = guest_script(argv, env)
    kernel, initrd = build()
    if out_dir is None:
        out_dir = Path(tempfile.mkdtemp(prefix="triscan-guest-"))
    out_dir = out_dir.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / RC_FILE).unlink(missing_ok=True)
    (out_dir / "cmd.sh").write_text(script)
    (out_dir / "guest.env").write_text(
        f"REPO={shlex.quote(str(REPO))}\nVIVID_OPTS={shlex.quote(vivid_options)}\n"
        f"VIDEO_TIMEOUT={min(30, max(5, int(timeout_s / 4)))}\n")

    lines: list[str] = []
    exited = threading.Event()  # the exit marker has been printed

    def read(stream) -> None:
        show = echo
        for raw in stream:
            line = raw.decode("utf-8", "replace").rstrip("\r\n").replace("\r", "")
            lines.append(line)
            if _EXIT_LINE.search(line):
                exited.set()
            if show is not None:
                try:
                    show(line)
                except Exception:  # e.g. a closed pipe: keep draining qemu's output
                    show = None

    start = time.monotonic()
    deadline = start + timeout_s
    proc = subprocess.Popen(_qemu_argv(kernel, initrd, out_dir, memory_mb),
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, preexec_fn=_die_with_parent)
    reader = threading.Thread(target=read, args=(proc.stdout,), daemon=True)
    reader.start()
    try:
        while proc.poll() is None:
            now = time.monotonic()
            if now > deadline:
                raise GuestError(f"the vivid guest did not finish within {timeout_s:.0f} s "
                                 f"(qemu killed); last console lines:\n{_tail(lines)}")
            if exited.wait(min(0.2, deadline - now)):
                # The command is done; a power-off that qemu never sees must not hang us.
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(min(_POWEROFF_GRACE_S, max(0.0, deadline - time.monotonic())))
                break
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        reader.join(5)
        if proc.stdout is not None:
            proc.stdout.close()
    seconds = time.monotonic() - start

    # Only lines before the command started: its own output may say anything.
    setup = lines[:next((i for i, ln in enumerate(lines) if ln.startswith(MARK_START)),
                        len(lines))]
    fails = [ln for ln in setup if ln.startswith(MARK_FAIL)]
    if fails:
        raise GuestError(f"the vivid guest failed to set up: {fails[-1][len(MARK_FAIL):].strip()}"
                         f"\nlast console lines:\n{_tail(lines)}")
    rc = _exit_status(out_dir, lines)
    if rc is None:
        raise GuestError(f"the vivid guest stopped without an exit status (qemu exit "
                         f"{proc.returncode}); last console lines:\n{_tail(lines)}")
    boot = None
    for line in lines:
        if line.startswith(MARK_START):
            with contextlib.suppress(ValueError, IndexError):
                boot = float(line.split()[1])
    return GuestResult(rc=rc, output="\n".join(lines), seconds=seconds, out_dir=out_dir,
                       boot_seconds=boot)


def _exit_status(out_dir: Path, lines: list[str]) -> int | None:
    """The status the guest wrote to its run folder, else the one in its last exit marker."""
    with contextlib.suppress(OSError, ValueError):
        return int((out_dir / RC_FILE).read_text().strip())
    for line in reversed(lines):
        if match := _EXIT_LINE.search(line):
            return int(match[1])
    return None


# --------------------------------------------------------------------------- CLI


def main(args: Sequence[str] | None = None) -> int:
    """``guest.py [options] -- CMD ARGS...``: run a command in the vivid guest.

    Parameters
    ----------
    args : sequence of str, optional
        The command line without the program name; ``sys.argv[1:]`` by default.

    Returns
    -------
    int
        The command's exit status in the guest, or 2 if the guest itself failed.
    """
    parser = argparse.ArgumentParser(
        prog="guest.py", description="Run CMD in a qemu guest whose /dev/video0 is vivid.")
    parser.add_argument("-e", "--env", action="append", default=[], metavar="NAME=VALUE",
                        help="set a variable for the command (repeatable)")
    parser.add_argument("--timeout", type=float, default=240.0, help="seconds (default 240)")
    parser.add_argument("--out", type=Path, default=None, help="the run's folder on the host")
    parser.add_argument("--vivid-options", default=DEFAULT_VIVID_OPTIONS,
                        help=f"vivid's module options (default: {DEFAULT_VIVID_OPTIONS})")
    parser.add_argument("--build-only", action="store_true",
                        help="only build the kernel and initramfs and print their paths")
    parser.add_argument("cmd", nargs=argparse.REMAINDER, help="-- CMD ARGS...")
    opts = parser.parse_args(args)
    # SIGTERM would end Python without running run_in_guest's clean-up: make it an exit.
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    cmd = opts.cmd[1:] if opts.cmd[:1] == ["--"] else opts.cmd
    try:
        if opts.build_only:
            kernel, initrd = build()
            print(f"kernel {kernel}\ninitrd {initrd}")
            return 0
        if not cmd:
            parser.error("no command: guest.py [options] -- CMD ARGS...")
        env = dict(item.split("=", 1) for item in opts.env if "=" in item)
        result = run_in_guest(cmd, timeout_s=opts.timeout, env=env, out_dir=opts.out,
                              vivid_options=opts.vivid_options,
                              echo=lambda line: print(line, flush=True))
    except (GuestError, ValueError) as exc:
        print(f"guest.py: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("guest.py: interrupted (qemu stopped)", file=sys.stderr)
        return 130
    boot = "" if result.boot_seconds is None else \
        f", command started at {result.boot_seconds:.1f} s"
    print(f"guest.py: exit {result.rc} after {result.seconds:.1f} s{boot}; "
          f"run folder {result.out_dir}", file=sys.stderr)
    return result.rc


if __name__ == "__main__":
    sys.exit(main())
