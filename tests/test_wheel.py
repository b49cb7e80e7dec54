"""triscan installed from its wheel (``pip install .``, not editable) works without a checkout.

The module builds the wheel from a copy of the source tree, installs it with ``--no-deps``
into a fresh virtual environment made by this interpreter, and runs the installed
``triscan`` from a temporary folder: a simulated scan, ``triscan firmware build`` (the
firmware sources are package data; the build goes to the per-user cache) and the real
firmware under the simavr harness (built on demand into the same cache).

Third-party packages are not downloaded again: the new environment sees this
environment's site-packages through a ``.pth`` file that lists a folder of links to
its entries, less triscan's own (its dist-info and the editable finder that points at
the checkout), so ``import scanner`` can only find the wheel's copy.

Building the wheel needs setuptools from the package index (pip's build isolation);
the firmware steps need make, avr-gcc and the simavr headers, and are skipped without
them except under CI (``CI`` set), where ``./install.sh`` has installed them.
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIMAVR_HEADERS = Path("/usr/include/simavr")
# Not part of what setuptools reads to build the wheel; copying them would only take time.
_NOT_COPIED = (".venv", ".git", "build", "*.egg-info", "__pycache__", ".pytest_cache",
               ".ruff_cache", "tests", "bench", "out")
VERSION = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]


def _ours(name: str) -> bool:
    """Whether a site-packages entry is triscan's own (left out of the new environment)."""
    return (name in ("scanner", "sim", "calibration") or name.startswith("__editable__")
            or name.startswith(("triscan-", "triscan.")))


def _run(cmd: list[str], *, env: dict[str, str], cwd: Path,
         timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, (
        f"{' '.join(map(str, cmd))} exited {proc.returncode}\n"
        f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}")
    return proc


def _need_firmware_tools() -> None:
    """Skip (fail under CI) where the AVR toolchain or simavr is missing."""
    missing = [t for t in ("make", "avr-gcc", "cc") if shutil.which(t) is None]
    if not (SIMAVR_HEADERS / "sim_avr.h").is_file():
        missing.append(str(SIMAVR_HEADERS / "sim_avr.h"))
    if missing:
        reason = f"{', '.join(missing)} missing (./install.sh installs them)"
        if os.environ.get("CI"):
            pytest.fail(f"CI must build the firmware from the wheel, but {reason}",
                        pytrace=False)
        pytest.skip(reason)


class Installed:
    """The fresh environment with the wheel installed.

    Attributes
    ----------
    wheel : Path
        The built wheel.
    python, triscan : Path
        The new environment's interpreter and console script.
    site_packages : Path
        Where the wheel was installed.
    env : dict
        Environment for its commands: its bin/ first on PATH, HOME and
        XDG_CACHE_HOME in a temporary folder.
    cache : Path
        ``$XDG_CACHE_HOME``.
    work : Path
        A folder outside the checkout to run in.
    """

    def __init__(self, base: Path) -> None:
        base_env = {k: v for k, v in os.environ.items()
                    if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP")}
        src = base / "src"
        shutil.copytree(ROOT, src, symlinks=True, ignore=shutil.ignore_patterns(*_NOT_COPIED))
        dist = base / "dist"
        _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist),
              str(src)], env=base_env, cwd=base)
        (self.wheel,) = dist.glob("triscan-*.whl")

        venv = base / "venv"
        _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], env=base_env,
             cwd=base)
        self.python = venv / "bin" / "python"
        self.triscan = venv / "bin" / "triscan"
        self.site_packages = Path(_run(
            [str(self.python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
            env=base_env, cwd=base).stdout.strip())
        # pip --python installs into an environment that has no pip of its own.
        _run([sys.executable, "-m", "pip", "--python", str(self.python), "install", "-q",
              "--no-deps", "--no-index", str(self.wheel)], env=base_env, cwd=base)

        deps = []
        for i, sp in enumerate(p for p in site.getsitepackages() if Path(p).is_dir()):
            farm = base / f"deps{i}"
            farm.mkdir()
            for entry in Path(sp).iterdir():
                if _ours(entry.name) or entry.suffix == ".pth":
                    continue
                (farm / entry.name).symlink_to(entry)
            deps.append(str(farm))
        (self.site_packages / "triscan-test-deps.pth").write_text("\n".join(deps) + "\n")

        home = base / "home"
        self.cache = home / "cache"
        self.cache.mkdir(parents=True)
        self.work = base / "work"
        self.work.mkdir()
        self.env = {**base_env, "PATH": f"{venv / 'bin'}{os.pathsep}{base_env.get('PATH', '')}",
                    "HOME": str(home), "XDG_CACHE_HOME": str(self.cache)}

    def run(self, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
        """Run a command of the new environment in :attr:`work`."""
        return _run(list(args), env=self.env, cwd=self.work, timeout=timeout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    return Installed(tmp_path_factory.mktemp("wheel"))


def _packages(root: Path) -> set[str]:
    return {".".join(p.parent.relative_to(root).parts)
            for top in ("scanner", "calibration", "sim")
            for p in (root / top).rglob("__init__.py")}


def test_the_wheel_holds_every_package_and_its_data(installed: Installed) -> None:
    names = set(zipfile.ZipFile(installed.wheel).namelist())
    for package in _packages(ROOT):
        init = package.replace(".", "/") + "/__init__.py"
        assert init in names, f"{package} is missing from the wheel (pyproject packages)"
    for data in ("scanner/report/viewer.js", "scanner/firmware/Makefile",
                 "scanner/firmware/99-triscan.rules", "scanner/firmware/PROTOCOL.md",
                 "scanner/firmware/harness/Makefile", "scanner/firmware/harness/harness.c",
                 "sim/urlhandler/protocol_sim.py"):
        assert data in names, data
    sources = {p.name for p in (ROOT / "firmware" / "src").iterdir() if p.suffix in (".c", ".h")}
    shipped = {Path(n).name for n in names if n.startswith("scanner/firmware/src/")}
    assert sources == shipped
    # The web UI's page and every asset it loads (the page loads nothing from the network).
    static = ROOT / "scanner" / "web" / "static"
    assets = {p.relative_to(ROOT).as_posix() for p in static.rglob("*") if p.is_file()}
    assert "scanner/web/static/index.html" in assets
    missing = sorted(assets - names)
    assert not missing, f"web assets missing from the wheel: {missing[:5]}"
    assert "scanner/web/API.md" in names
    assert not any("/build/" in n for n in names), "build outputs in the wheel"


def test_scanner_is_imported_from_the_wheel_not_the_checkout(installed: Installed) -> None:
    out = installed.run(str(installed.python), "-c", (
        "import importlib.metadata as m, scanner, sim, calibration\n"
        "from scanner.devices import firmware\n"
        "print(scanner.__file__); print(sim.__file__); print(calibration.__file__)\n"
        "print(firmware.source_dir()); print(firmware.udev_rule())\n"
        "print(m.distribution('triscan').locate_file('scanner'))\n"
        "print(len(m.entry_points(group='triscan.backends', name='sim')))\n"
    )).stdout.split("\n")
    *files, backends = out[:-1]
    for f in files:
        path = Path(f).resolve()
        assert path.is_relative_to(installed.site_packages.resolve()), f
        assert not path.is_relative_to(ROOT), f
    assert Path(files[4]).is_file()
    assert backends == "1", "a second triscan distribution is visible"


def test_scan_sim(installed: Installed) -> None:
    installed.run(str(installed.triscan), "scan", "--sim", "--steps", "4", "--resolution",
                  "160x120", "--no-noise", "--out", "x.ply")
    ply = installed.work / "x.ply"
    assert ply.is_file()
    header = ply.read_bytes().split(b"end_header", 1)[0].decode("ascii").splitlines()
    (vertices,) = [int(ln.split()[2]) for ln in header if ln.startswith("element vertex ")]
    assert vertices > 0


def test_firmware_build_goes_to_the_user_cache(installed: Installed) -> None:
    _need_firmware_tools()
    proc = installed.run(str(installed.triscan), "firmware", "build")
    folder = installed.cache / "triscan" / "firmware" / VERSION / "cnc_shield"
    hex_file = folder / "triscan.hex"
    assert hex_file.is_file() and hex_file.read_text().startswith(":")
    assert (folder / "triscan.elf").is_file()
    assert str(hex_file) in proc.stdout and "flash " in proc.stdout and "RAM " in proc.stdout
    assert "Program:" in proc.stderr  # make's avr-size report, as from a checkout
    assert not (installed.site_packages / "scanner" / "firmware" / "build").exists()


def test_simavr_harness_answers_ping(installed: Installed) -> None:
    _need_firmware_tools()
    script = (
        "import time, serial\n"
        "from sim.simavr import SimavrBoard, build_firmware\n"
        "elf, harness = build_firmware()\n"
        "print(elf); print(harness)\n"
        "with SimavrBoard(elf, harness) as board, serial.Serial(board.port, 115200) as p:\n"
        "    deadline = time.monotonic() + 10\n"
        "    reply = b''\n"
        "    while reply != b'ok' and time.monotonic() < deadline:\n"
        "        p.timeout = 0.3\n"
        "        p.write(b'PING\\n')\n"
        "        reply = p.readline().strip()\n"
        "    print(reply.decode('latin-1'))\n"
    )
    elf, harness, reply = installed.run(str(installed.python), "-c", script).stdout.split()
    cache = installed.cache / "triscan" / "firmware" / VERSION
    assert Path(elf) == cache / "cnc_shield" / "triscan.elf"
    assert Path(harness) == cache / "harness" / "triscan-simavr"
    assert reply == "ok"


# ------------------------------------------------------- scanner.devices.firmware, no wheel


def test_sources_and_rule_are_found_through_the_package_in_a_checkout() -> None:
    from scanner.devices import firmware

    assert firmware.source_dir() == ROOT / "firmware"
    assert firmware.in_checkout()
    assert firmware.build_dir("zum") == ROOT / "firmware" / "build"
    assert firmware.udev_rule() == ROOT / "firmware" / "99-triscan.rules"
    assert firmware.udev_rule().is_file()


def test_an_installed_copy_builds_into_the_user_cache(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    from scanner.devices import firmware

    installed = tmp_path / "site-packages" / "scanner" / "firmware"
    installed.mkdir(parents=True)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert not firmware.in_checkout(installed)
    version_dir = tmp_path / "cache" / "triscan" / "firmware" / VERSION
    assert firmware.build_dir("zum", installed) == version_dir / "zum"
    assert firmware.harness_dir(installed) == version_dir / "harness"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert firmware.cache_dir() == tmp_path / "home" / ".cache" / "triscan" / "firmware" / VERSION


@pytest.mark.parametrize(("tool", "package"), [("make", "make"), ("avr-gcc", "gcc-avr avr-libc")])
def test_a_missing_tool_is_one_line_naming_the_apt_package(
        monkeypatch: pytest.MonkeyPatch, tool: str, package: str) -> None:
    from scanner.devices import firmware
    from scanner.errors import InputError

    monkeypatch.setattr(shutil, "which", lambda name: None if name == tool else f"/bin/{name}")
    with pytest.raises(InputError) as err:
        firmware.build("cnc_shield")
    assert str(err.value) == f"{tool} is not installed: apt install {package}"


def test_an_unknown_board_is_refused() -> None:
    from scanner.devices import firmware
    from scanner.errors import InputError

    with pytest.raises(InputError, match="unknown board 'uno'"):
        firmware.build("uno")
