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
    """Root of the dot-detection failures: ``found`` dots where ``expected`` were wanted,
    ``areas`` the candidate blob areas [px]. The message says "found N dot(s), expected M"
    and then the subclass's ``detail``; ``inside`` (the dots inside the image) is said after
    the count when it matters."""

    #: short machine-readable reason, used as ``FeatureSet.lost_reason``
    reason = "detection_failed"

    def __init__(self, detail: str, *, expected: int, found: int, areas: Sequence[float] = (), inside: bool = False):
        self.expected = expected
        self.found = found
        self.areas = [float(a) for a in areas]
        super().__init__(f"found {found} dot(s){' inside the image' if inside else ''}, expected {expected}{detail}")


def _px(areas: Sequence[float]) -> list[float]:
    """Blob areas rounded to 0.1 px, for a message."""
    return [round(float(a), 1) for a in areas]


class TooFewDots(DetectionError):
    """Fewer round blobs of dot size than expected (a dot is hidden, too small or too dark)."""

    reason = "too_few_dots"

    def __init__(self, *, expected: int, found: int, areas: Sequence[float] = (), rejected: int = 0):
        self.rejected = rejected
        detail = f" (blob areas {_px(areas)} px, {rejected} blob(s) rejected by size)"
        super().__init__(detail, expected=expected, found=found, areas=areas)


class TooManyDots(DetectionError):
    """More round blobs of dot size than expected (clutter, reflections)."""

    reason = "too_many_dots"

    def __init__(self, *, expected: int, found: int, areas: Sequence[float] = ()):
        super().__init__(f" (blob areas {_px(areas)} px)", expected=expected, found=found, areas=areas)


class AmbiguousDots(DetectionError):
    """Too few dots and at least one blob looks like several merged dots (too large or not elliptic)."""

    reason = "ambiguous_dots"

    def __init__(self, *, expected: int, found: int, areas: Sequence[float] = (), suspects: Sequence[float] = ()):
        self.suspects = [float(a) for a in suspects]
        detail = f"; blob(s) of area {_px(suspects)} px look like merged dots (all areas {_px(areas)} px)"
        super().__init__(detail, expected=expected, found=found, areas=areas)


class DotsOutOfImage(DetectionError):
    """Too few dots inside the image and some blob touches the border (the target leaves the view)."""

    reason = "out_of_image"

    def __init__(self, *, expected: int, found: int, on_border: int, areas: Sequence[float] = ()):
        self.on_border = on_border
        super().__init__(f"; {on_border} blob(s) touch the border", expected=expected, found=found, areas=areas, inside=True)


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
