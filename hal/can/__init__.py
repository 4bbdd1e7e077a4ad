"""The CAN arm: a driver behind :class:`hal.arm.interface.ArmInterface` (backend ``"can"``)
with pluggable protocols (CANopen CiA 402 CSV, AgileX PiPER).

Modules: :mod:`hal.can.driver` (CanArm), :mod:`hal.can.protocol` (base class, registry),
:mod:`hal.can.cia402` / :mod:`hal.can.piper` (pure frame codecs),
:mod:`hal.can.cia402_protocol` / :mod:`hal.can.piper_protocol` (protocols),
:mod:`hal.can.monitor` (``vservo can-monitor``), :mod:`hal.tools.bench.can` (``vservo bench can``),
:mod:`hal.can.bus` (opening a bus, one-line errors), :mod:`hal.can.supervision` (following
error, stalled feedback, bad frames), :mod:`hal.can.virtual_bus` (``vservo can-bus``: a
virtual bus shared by processes through python-can's ``remote`` interface),
:mod:`hal.can.logs` (the CAN programs' logging).  User documentation: docs/can.md.
Imported lazily: ``import hal.can`` does not import python-can or canopen.
"""
