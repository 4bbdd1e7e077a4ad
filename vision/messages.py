"""Messages published by the vision program: one feature set per processed image.

A frozen dataclass with a schema name and version, ``seq`` and ``stamp`` (publisher's wall
clock [s]); it round-trips through :mod:`hal.runtime.codec`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from hal.runtime.codec import MAX_TEXT_BYTES, StampedMessage, register, wire

N_FEATURES = 6
#: The most dots of a target (the bound of ``uv`` and ``depths``).
MAX_DOTS = 256


@register
@dataclass(frozen=True)
class FeatureSetMsg(StampedMessage):
    """Visual features of one image (see :class:`vision.pipeline.FeatureSet`).

    ``s`` (6,) the features (x_g, y_g, alpha, a_n, s_x, s_y) [-, -, rad, m, -, -],
    ``L`` (6, 6) their interaction matrix; ``uv`` (k, 2) [px] the detected dots,
    ``depths`` (k,) [m] the depths used. When ``valid`` is false, ``lost_reason`` says why
    (and ``s``/``L`` are zeros). ``image_seq`` / ``image_stamp`` identify the source image.
    """

    SCHEMA: ClassVar[str] = "vservo.vision.FeatureSet"
    VERSION: ClassVar[int] = 1

    image_seq: int = wire("u64")
    image_stamp: float = wire("f64")
    valid: bool = wire("bool")
    lost_reason: str = wire("str", max_len=MAX_TEXT_BYTES, clip=True)
    s: np.ndarray = wire("f64[]", (N_FEATURES,))
    L: np.ndarray = wire("f64[]", (N_FEATURES, N_FEATURES))
    uv: np.ndarray = wire("f64[]", ("k", 2), max_len=MAX_DOTS)
    depths: np.ndarray = wire("f64[]", ("k",), max_len=MAX_DOTS)

    def validate(self) -> None:
        if self.valid and self.lost_reason:
            raise ValueError(f"a valid feature set has no lost_reason (got {self.lost_reason!r})")
        if not self.valid and not self.lost_reason:
            raise ValueError("an invalid feature set must say why (lost_reason)")
        if self.valid and self.depths.size and (self.depths <= 0).any():
            raise ValueError("depths must be positive")
