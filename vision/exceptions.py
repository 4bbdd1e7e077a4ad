"""Exceptions raised by the vision package.

One root, :class:`VisionError`, itself a :class:`hal.exceptions.VservoError` (the project's root
exception) so that a program can catch every vservo error in one place.  Each subclass carries
the data that explains the failure (counts, areas, values), so that a log line or a
``FeatureSet.lost_detail`` says *why* without re-running anything.
"""

from __future__ import annotations

from collections.abc import Sequence

from hal.errors import VservoError


class VisionError(VservoError):
    """Root of the errors raised by :mod:`vision`."""


class InvalidIntrinsics(VisionError, ValueError):
    """Camera intrinsics that cannot describe a camera (non-positive size or focal length...)."""

    def __init__(self, field: str, value: object, reason: str):
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"invalid camera intrinsics: {field}={value!r}: {reason}")


class InvalidPoints(VisionError, ValueError):
    """Image points with the wrong shape, non-finite values or a degenerate configuration."""

    def __init__(self, reason: str, shape: tuple[int, ...] | None = None):
        self.reason = reason
        self.shape = shape
        super().__init__(f"invalid image points{'' if shape is None else f' of shape {shape}'}: {reason}")


class DegenerateFeatures(VisionError):
    """The moment features are undefined: points coincide, zero area, diagonal of zero length."""

    def __init__(self, quantity: str, value: float):
        self.quantity = quantity
        self.value = value
        super().__init__(f"degenerate point configuration: {quantity} = {value:.3g}")


class PoseEstimationError(VisionError):
    """The target pose could not be estimated from the image points (PnP failed or behind camera)."""

    def __init__(self, reason: str, depths: Sequence[float] | None = None):
        self.reason = reason
        self.depths = None if depths is None else [float(z) for z in depths]
        super().__init__(f"target pose estimation failed: {reason}")


class DetectionError(VisionError):
    """Root of the dot-detection failures.  ``areas`` are the candidate blob areas [px]."""

    #: short machine-readable reason, used as ``FeatureSet.lost_reason``
    reason = "detection_failed"

    def __init__(self, message: str, *, expected: int, found: int, areas: Sequence[float] = ()):
        self.expected = expected
        self.found = found
        self.areas = [float(a) for a in areas]
        super().__init__(message)


class TooFewDots(DetectionError):
    """Fewer round blobs of dot size than expected (a dot is hidden, too small or too dark)."""

    reason = "too_few_dots"

    def __init__(self, *, expected: int, found: int, areas: Sequence[float] = (), rejected: int = 0):
        self.rejected = rejected
        super().__init__(
            f"found {found} dot(s), expected {expected} (blob areas {[round(a, 1) for a in areas]} px, "
            f"{rejected} blob(s) rejected by size)",
            expected=expected, found=found, areas=areas,
        )


class TooManyDots(DetectionError):
    """More round blobs of dot size than expected (clutter, reflections)."""

    reason = "too_many_dots"

    def __init__(self, *, expected: int, found: int, areas: Sequence[float] = ()):
        super().__init__(
            f"found {found} dots, expected {expected} (blob areas {[round(a, 1) for a in areas]} px)",
            expected=expected, found=found, areas=areas,
        )


class AmbiguousDots(DetectionError):
    """Too few dots and at least one blob looks like several merged dots (too large or not elliptic)."""

    reason = "ambiguous_dots"

    def __init__(self, *, expected: int, found: int, areas: Sequence[float] = (), suspects: Sequence[float] = ()):
        self.suspects = [float(a) for a in suspects]
        super().__init__(
            f"found {found} dot(s), expected {expected}; blob(s) of area {[round(a, 1) for a in suspects]} px "
            f"look like merged dots (all areas {[round(a, 1) for a in areas]} px)",
            expected=expected, found=found, areas=areas,
        )


class DotsOutOfImage(DetectionError):
    """Too few dots inside the image and some blob touches the border (the target leaves the view)."""

    reason = "out_of_image"

    def __init__(self, *, expected: int, found: int, on_border: int, areas: Sequence[float] = ()):
        self.on_border = on_border
        super().__init__(
            f"found {found} dot(s) inside the image, expected {expected}; {on_border} blob(s) touch the border",
            expected=expected, found=found, areas=areas,
        )


class SourceError(VisionError):
    """An image source could not be opened or read."""

    def __init__(self, source: str, reason: str):
        self.source = source
        self.reason = reason
        super().__init__(f"image source {source}: {reason}")


class SourceExhausted(SourceError):
    """A replay source has no more images (``read()`` after the last one)."""

    def __init__(self, source: str, count: int):
        self.count = count
        super().__init__(source, f"no more images after {count}")
