"""vservo's hardware side and its plumbing, in rooms that import downwards only (README "Layout"):

- :mod:`hal.arm`: the arm interface, the joint-limit model, the command watchdog, the
  backend registry (the cores every arm backend builds on);
- :mod:`hal.can`: the CAN arm driver and its protocols (CiA 402, PiPER);
- :mod:`hal.robot`: the kinematic model (Pinocchio), loaded without the simulator;
- :mod:`hal.runtime`: the Zenoh runtime (codec, keys, node runtime, configuration, access
  control, certificates), which imports nothing else of vservo;
- :mod:`hal.messages`: the HAL's interface over Zenoh; :mod:`hal.node`,
  :mod:`hal.camera_node`: the HAL and camera programs;
- :mod:`hal.tools`: the ``vservo`` command line, ``doctor``, ``status`` and ``bench``.
"""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("vservo")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
