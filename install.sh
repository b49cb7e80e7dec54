#!/usr/bin/env bash
# Installs what triscan needs on Debian/Ubuntu: the system libraries Open3D loads and a
# virtual environment (.venv) with triscan.  `./install.sh --test` adds what the test suite
# needs: the test tools, the vivid camera guest's qemu and Debian's chromium (the web UI's
# browser tests; never a browser download).  Safe to run again.
set -euo pipefail
cd "$(dirname "$0")"

TEST=0
for arg in "$@"; do
    case "$arg" in
        --test) TEST=1 ;;
        *) echo "install.sh: unknown option $arg (--test adds the test tools)" >&2; exit 2 ;;
    esac
done

PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    echo "install.sh: triscan needs Python 3.11 or newer; '$PY' is $("$PY" --version 2>&1)" >&2
    exit 1
fi

# System libraries: libusb, EGL and GL are loaded by Open3D even when it renders nothing;
# libgomp is its OpenMP runtime. The AVR toolchain builds the board's firmware; simavr runs
# it for the tests and `triscan scan --sim --firmware simavr`; avrdude flashes a real board.
need=(libusb-1.0-0 libegl1 libgl1 libgomp1 make gcc libc6-dev gcc-avr avr-libc avrdude
      simavr libsimavr-dev libsimavrparts1 libelf-dev)
if [ "$TEST" = 1 ]; then
    # tests/vivid: a qemu guest with the vivid V4L2 camera (v4l-utils only for debugging);
    # tests/web: Debian's chromium, driven by Playwright through its executable path.
    need+=(qemu-system-x86 busybox-static kmod cpio xz-utils v4l-utils chromium)
fi
"$PY" -c 'import ensurepip' 2>/dev/null || need+=(python3-venv)
missing=()
for p in "${need[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    echo "install.sh: installing system packages: ${missing[*]}" >&2
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO=sudo
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if [ "$TEST" = 1 ]; then
    .venv/bin/python -m pip install -q -e '.[test]'
else
    .venv/bin/python -m pip install -q -e .
fi
make -s -C firmware >/dev/null && make -s -C firmware/harness >/dev/null
echo "install.sh: ready (.venv/bin/triscan)" >&2
