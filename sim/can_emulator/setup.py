"""Build an emulated CAN arm, and a CAN driver + emulated arm pair on one bus, in process.

>>> pair = EmulatedCanSetup("cia402", robot="ur5e")        # doctest: +SKIP
>>> arm = pair.arm; arm.configure(); arm.activate()          # a CanArm, stepped clock
>>> arm.write(v); pair.advance(0.01)                         # driver cycles -> emulator SYNC

The pair shares a unique python-can ``virtual`` channel (one process) unless ``interface`` /
``channel`` name another bus (e.g. SocketCAN ``vcan0``).
"""

from __future__ import annotations

import itertools
import os

import can

EMULATORS = {
    "cia402": "sim.can_emulator.cia402_arm:EmulatedCia402Arm",
    "piper": "sim.can_emulator.piper_arm:EmulatedPiperArm",
}
_channel_numbers = itertools.count()
#: With the real-time clock in ONE process, the emulated arm's threads and the driver's
#: share the interpreter (and here two busy cores): a 20-50 ms hiccup of a thread is not a
#: dead drive. The pair's defaults loosen the supervision deadlines to ~0.25 s (explicit
#: driver_options win). Real hardware, or an emulator in its own process, keeps the
#: driver's tight defaults (3 cycles, 80 ms heartbeat timeout, 50 ms RPDO deadline).
REALTIME_IN_PROCESS_SUPERVISION = {
    "stale_limit": 25,
    "following_timeout": 0.25,
    "cia402": {"heartbeat_timeout": 0.25, "rpdo_deadline": 0.25},
    "piper": {"status_timeout": 0.25},
}


def unique_virtual_channel(prefix: str = "vservo") -> str:
    return f"{prefix}-{os.getpid()}-{next(_channel_numbers)}"


def make_joints(robot: str | None = "ur5e", q_initial=None, kinematic_n: int = 6, rendering: bool = False, scene=None):
    """The MuJoCo arm's joints (``robot``, in ``scene``, default its own scene file), or ideal
    joints when ``robot`` is None; ``rendering``: a world loaded for offscreen rendering (a
    rendered camera)."""
    from sim.can_emulator.joints import KinematicJoints, MujocoJoints

    if robot is None:
        return KinematicJoints(q_initial if q_initial is not None else [0.0] * kinematic_n)
    return MujocoJoints.for_robot(robot, q_initial=q_initial, rendering=rendering, scene=scene)


def make_emulator(protocol: str, bus: can.BusABC, joints, **options):
    """The emulated arm speaking ``protocol`` ("cia402", "piper") on ``bus``."""
    import importlib

    if protocol not in EMULATORS:
        raise ValueError(f"no emulator for protocol {protocol!r}; known: {sorted(EMULATORS)}")
    module_name, _, cls = EMULATORS[protocol].partition(":")
    return getattr(importlib.import_module(module_name), cls)(bus, joints, **options)


class EmulatedCanSetup:
    """A :class:`hal.can.driver.CanArm` and an emulated arm on one bus.

    ``protocol``: "cia402" | "piper"; ``robot``: MuJoCo model of the emulated joints and
    of the driver (None: ideal joints, driver on ``driver_robot``); ``clock``: "stepped"
    (deterministic: the driver's cycles step the emulator) or "realtime" (both threaded);
    ``rate`` [Hz]: driver cycle rate (= emulator period); ``driver_options`` /
    ``emulator_options``: extra constructor arguments.
    """

    def __init__(
        self,
        protocol: str = "cia402",
        robot: str | None = "ur5e",
        *,
        clock: str = "stepped",
        rate: float = 250.0,
        interface: str = "virtual",
        channel: str | None = None,
        q_initial=None,
        driver_robot: str = "ur5e",
        driver_options: dict | None = None,
        emulator_options: dict | None = None,
    ) -> None:
        from hal.can.driver import CanArm

        self.protocol = protocol
        self.channel = channel if channel is not None else unique_virtual_channel()
        self.joints = make_joints(robot, q_initial)
        self.emulator_bus = can.Bus(interface=interface, channel=self.channel)
        self.emulator = make_emulator(
            protocol, self.emulator_bus, self.joints, clock=clock, period=1.0 / rate, **(emulator_options or {})
        )
        self.emulator.start()
        options = dict(driver_options or {})
        if clock == "realtime":  # see REALTIME_IN_PROCESS_SUPERVISION
            options.setdefault("stale_limit", REALTIME_IN_PROCESS_SUPERVISION["stale_limit"])
            options.setdefault("following_timeout", REALTIME_IN_PROCESS_SUPERVISION["following_timeout"])
            loose = dict(REALTIME_IN_PROCESS_SUPERVISION[protocol])
            loose.update(options.get("protocol_options", {}))
            options["protocol_options"] = loose
        self.arm = CanArm(
            robot if robot is not None else driver_robot,
            protocol=protocol,
            interface=interface,
            channel=self.channel,
            clock=clock,
            rate=rate,
            **options,
        )

    def advance(self, duration: float) -> int:
        """Stepped: run the driver's cycles for ``duration`` [s] (the emulator follows);
        before configure(), or after the driver is closed, the emulator advances alone."""
        if self.arm.link is None:
            self.emulator.advance(duration)
            return 0
        return self.arm.advance(duration)

    def close(self) -> None:
        self.arm.shutdown()
        self.emulator.close()
        close = getattr(self.joints, "close", None)
        if close:
            close()

    def __enter__(self) -> EmulatedCanSetup:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["EMULATORS", "EmulatedCanSetup", "make_emulator", "make_joints", "unique_virtual_channel"]
