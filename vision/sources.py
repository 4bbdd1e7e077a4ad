"""Image sources: replay of files, OpenCV capture devices (the simulator's camera is a third).

Protocol (:class:`ImageSource`), which any source follows, the simulator's camera included:

- ``read() -> (stamp, image)``: the next frame; ``stamp`` [s] on the monotonic clock of the
  process (or the replay's own time line), ``image`` an (H, W) or (H, W, 3) BGR uint8 array;
  raises :class:`~vision.exceptions.SourceExhausted` after the last frame of a finite source
  and :class:`~vision.exceptions.SourceError` when a frame cannot be read;
- iteration yields ``(stamp, image)`` until the source is exhausted;
- ``close()`` is idempotent; sources are context managers;
- ``name`` describes the source for logs.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from vision.exceptions import SourceError, SourceExhausted

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


class ImageSource(ABC):
    """Base of the image sources (see the module docstring for the protocol)."""

    name: str = "source"

    @abstractmethod
    def read(self) -> tuple[float, np.ndarray]:
        """Next (stamp [s], image)."""

    def close(self) -> None:
        """Release the source (idempotent)."""

    def __iter__(self) -> Iterator[tuple[float, np.ndarray]]:
        while True:
            try:
                yield self.read()
            except SourceExhausted:
                return

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class FileSource(ImageSource):
    """Replay of one image file or of a folder's images (sorted by name).

    period [s]: if given, frame k has stamp k * period (a reproducible time line); otherwise the
    stamp is the monotonic clock at read.  loop: start again after the last image.
    grey: read the images as single-channel."""

    def __init__(self, path: str | Path, *, period: float | None = None, loop: bool = False, grey: bool = False):
        self.path = Path(path)
        if self.path.is_dir():
            self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        elif self.path.is_file():
            self.files = [self.path]
        else:
            raise SourceError(str(path), "no such file or folder")
        if not self.files:
            raise SourceError(str(path), f"no image files ({', '.join(IMAGE_SUFFIXES)}) in the folder")
        if period is not None and not period > 0:
            raise SourceError(str(path), f"period must be > 0 [s], got {period}")
        self.name = f"files:{self.path}"
        self.period = period
        self.loop = loop
        self._flag = cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR
        self.index = 0  # frames read so far

    def __len__(self) -> int:
        return len(self.files)

    def read(self) -> tuple[float, np.ndarray]:
        if self.index >= len(self.files) and not self.loop:
            raise SourceExhausted(self.name, self.index)
        path = self.files[self.index % len(self.files)]
        image = cv2.imread(str(path), self._flag)
        if image is None:
            raise SourceError(self.name, f"cannot decode {path}")
        stamp = self.index * self.period if self.period is not None else time.monotonic()
        self.index += 1
        return float(stamp), image


class VideoCaptureSource(ImageSource):
    """An OpenCV ``VideoCapture``: a camera index (0, 1, ...), a device path, a video file or a
    stream URL.  width/height/fps: requested capture settings (the device may ignore them).
    The stamp is the monotonic clock just after the frame is grabbed."""

    def __init__(self, device: int | str = 0, *, width: int | None = None, height: int | None = None,
                 fps: float | None = None, api: int = cv2.CAP_ANY):
        self.name = f"capture:{device}"
        self._cap = cv2.VideoCapture(device, api)
        if not self._cap.isOpened():
            self._cap.release()
            raise SourceError(self.name, "cannot open (no such device or unsupported file)")
        for prop, value in ((cv2.CAP_PROP_FRAME_WIDTH, width), (cv2.CAP_PROP_FRAME_HEIGHT, height),
                            (cv2.CAP_PROP_FPS, fps)):
            if value is not None:
                self._cap.set(prop, value)
        self._is_file = isinstance(device, str) and Path(device).is_file()
        self.count = 0

    def read(self) -> tuple[float, np.ndarray]:
        if self._cap is None:
            raise SourceError(self.name, "closed")
        ok = self._cap.grab()
        stamp = time.monotonic()
        if ok:
            ok, image = self._cap.retrieve()
        if not ok:
            if self._is_file:
                raise SourceExhausted(self.name, self.count)
            raise SourceError(self.name, f"frame {self.count} could not be read")
        self.count += 1
        return stamp, image

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def open_source(spec: str | int, **options) -> ImageSource:
    """A source from a command-line style spec: an integer (camera index) or ``/dev/video*`` ->
    VideoCaptureSource; an image file or a folder -> FileSource; any other existing file
    (a video) or URL -> VideoCaptureSource."""
    if isinstance(spec, int) or (isinstance(spec, str) and spec.isdigit()):
        return VideoCaptureSource(int(spec), **options)
    path = Path(spec)
    if path.is_dir() or (path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES):
        return FileSource(path, **options)
    return VideoCaptureSource(str(spec), **options)
