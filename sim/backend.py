"""The simulator as a scanner backend: virtual firmware, serial transport, camera.

``scanner`` finds this through the ``triscan.backends`` entry point and uses
it exactly like real hardware: a serial port object for the controller and a
:class:`~scanner.camera.Camera`.  The ground-truth calibration and mesh are
exposed for tests and benchmarks.
"""

from __future__ import annotations

from dataclasses import dataclass

from calibration.file import Calibration
from sim.camera import SimCamera
from sim.firmware import VirtualFirmware
from sim.objects import SimObject, load_object
from sim.render import Renderer
from sim.rig import Rig, default_rig
from sim.transport import VirtualSerial

__all__ = ["SimRig", "create_rig"]


@dataclass
class SimRig:
    """A complete simulated scanner.

    Attributes
    ----------
    port : VirtualSerial
        Open serial port to the virtual firmware (give it to ``Controller``).
    camera : SimCamera
        The camera.
    firmware : VirtualFirmware
        The virtual board (fault knobs live here).
    rig : Rig
        Exact geometry and optics.
    obj : SimObject
        The exact object mesh (turntable frame at angle 0).
    renderer : Renderer
        The renderer behind the camera.
    """

    port: VirtualSerial
    camera: SimCamera
    firmware: VirtualFirmware
    rig: Rig
    obj: SimObject
    renderer: Renderer

    @property
    def ground_truth(self) -> Calibration:
        """The exact calibration of the simulated scanner."""
        return self.rig.calibration()

    def describe(self) -> str:
        """One line saying what is simulated."""
        w, h = self.rig.camera.size
        return f"simulated scanner: {w}x{h} camera, object {self.obj.name}"

    def close(self) -> None:
        """Close camera, port and firmware."""
        self.camera.close()
        self.port.close()
        self.firmware.close()


def create_rig(
    *,
    object: str = "vase",
    seed: int = 0,
    width: int = 1280,
    height: int = 960,
    noise: bool = True,
    rig: Rig | None = None,
    latency_s: float = 0.0,
    **firmware_faults: float,
) -> SimRig:
    """Build a simulated scanner.

    Parameters
    ----------
    object : str
        Built-in object name or mesh file (millimetres).
    seed : int
        Seed for camera noise and firmware faults.
    width, height : int
        Camera resolution in pixels.
    noise : bool
        Camera shot and read noise.
    rig : Rig or None
        A custom rig instead of :func:`sim.rig.default_rig`.
    latency_s : float
        Camera latency, seconds.
    **firmware_faults
        Passed to :class:`VirtualFirmware` (``drop_reply``, ``garbage``, ``stall_after``).

    Raises
    ------
    InputError
        For an unknown object or unreadable mesh file.
    """
    obj = load_object(object)
    if rig is None:
        rig = default_rig(width=width, height=height, noise=noise)
    renderer = Renderer(rig, obj, seed=seed)
    firmware = VirtualFirmware(lasers=2, seed=seed, **firmware_faults)
    port = VirtualSerial(firmware, port_name="sim://")
    camera = SimCamera(renderer, firmware, latency_s=latency_s)
    return SimRig(port, camera, firmware, rig, obj, renderer)
