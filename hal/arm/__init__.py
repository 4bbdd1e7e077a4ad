"""The arm, whatever its backend: :mod:`~hal.arm.interface` (lifecycle, command rules),
:mod:`~hal.arm.limits` (the one joint-limit model and the ramp-and-guard step),
:mod:`~hal.arm.watchdog` (command freshness), :mod:`~hal.arm.backends` (name -> backend
class) and :mod:`~hal.arm.errors`.  Pure numpy: importing it loads no simulator, camera
library or transport."""
