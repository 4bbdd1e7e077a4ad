"""vservo hardware abstraction layer: one interface to a six-axis arm, and the
platform plumbing shared by every program (command line, environment checks,
benchmark helpers)."""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

try:
    __version__ = _version("vservo")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
