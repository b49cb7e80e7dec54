"""Damaged firmware replies: random bytes, partial and over-long lines, lost and
doubled replies, another firmware's banner.  The controller must work or fail
with a :class:`~scanner.errors.DeviceError` naming the port, within its
deadlines, and leave the lasers off."""

from __future__ import annotations

import os
import time

from fuzzkit import count
from hypothesis import given, settings
from hypothesis import strategies as st

from scanner.devices.controller import Controller
from scanner.errors import DeviceError
from sim.firmware import VirtualFirmware
from sim.transport import VirtualSerial

OTHER_BANNERS = [b"Grbl 1.1h ['$' for help]\r\n", b"start\r\nMarlin 2.1.2\r\necho: ok\r\n",
                 b"Horus firmware 0.2 ready\r\n", b"ok\r\nok\r\nok\r\n"]
DAMAGE = st.one_of(
    st.just(("keep",)), st.just(("keep",)), st.just(("keep",)),
    st.tuples(st.just("random"), st.binary(min_size=1, max_size=40)),
    st.tuples(st.just("partial"), st.floats(0.0, 0.95)),
    st.tuples(st.just("long"), st.integers(100, 5000)),
    st.tuples(st.just("banner"), st.sampled_from(OTHER_BANNERS)),
    st.just(("double",)), st.just(("drop",)),
)


class DamagingSerial(VirtualSerial):
    """The virtual firmware's port, each delivery from the firmware damaged in turn."""

    def __init__(self, firmware: VirtualFirmware, damages: list[tuple]) -> None:
        self.damages = list(damages)
        super().__init__(firmware, timeout=1.0)

    def _deliver(self, data: bytes) -> None:
        op = self.damages.pop(0) if self.damages else ("keep",)
        if op[0] == "random":
            data = op[1]
        elif op[0] == "partial":
            data = data[:int(len(data) * op[1])]
        elif op[0] == "long":
            data = b"x" * op[1] + data
        elif op[0] == "banner":
            data = op[1] + data
        elif op[0] == "double":
            data = data + data
        elif op[0] == "drop":
            return
        super()._deliver(data)


@settings(max_examples=int(os.environ.get("TRISCAN_FUZZ_EXAMPLES", "40")) // 2 or 1)
@given(damages=st.lists(DAMAGE, min_size=1, max_size=40))
def test_damaged_replies_work_or_fail_as_device_errors_with_lasers_off(
        damages: list[tuple]) -> None:
    count("firmware replies")
    fw = VirtualFirmware()
    port = DamagingSerial(fw, damages)
    t0 = time.monotonic()
    ctl = None
    try:
        ctl = Controller(port, timeout=0.1, move_timeout=1.0, retries=1)
        ctl.set_laser(0, True)
        ctl.move_by(5.0)
        ctl.status()
        ctl.set_laser(0, False)
    except DeviceError as exc:
        message = str(exc)
        assert "\n" not in message
        assert port.port is None or str(port.port) in message or "board" in message \
            or "firmware" in message, message
    finally:
        if ctl is not None:
            ctl.close()
        port.close()
    # Each command has its deadline: a damaged link never hangs the caller.
    assert time.monotonic() - t0 < 20.0
    assert not any(fw.state_at().lasers), "a laser stayed on"
    fw.close()
