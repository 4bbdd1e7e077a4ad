"""Messages published by the vision program: one feature set per processed image.

A frozen dataclass with a schema name and version, ``seq`` and ``stamp`` (publisher's wall
clock [s]); it round-trips through :mod:`hal.codec`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from hal.codec import Field, Message, register

N_FEATURES = 6


@register
@dataclass(frozen=True)
class FeatureSetMsg(Message):
    """Visual features of one image (see :class:`vision.pipeline.FeatureSet`).

    ``s`` (6,) the features (x_g, y_g, alpha, a_n, s_x, s_y) [-, -, rad, m, -, -],
    ``L`` (6, 6) their interaction matrix; ``uv`` (k, 2) [px] the detected dots,
    ``depths`` (k,) [m] the depths used. When ``valid`` is false, ``lost_reason`` says why
    (and ``s``/``L`` are zeros). ``image_seq`` / ``image_stamp`` identify the source image.
    """

    SCHEMA: ClassVar[str] = "vservo.vision.FeatureSet"
    VERSION: ClassVar[int] = 1
    FIELDS: ClassVar[tuple[Field, ...]] = (
        Field("seq", "u64"),
        Field("stamp", "f64"),
        Field("image_seq", "u64"),
        Field("image_stamp", "f64"),
        Field("valid", "bool"),
        Field("lost_reason", "str"),
        Field("s", "f64[]", (N_FEATURES,)),
        Field("L", "f64[]", (N_FEATURES, N_FEATURES)),
        Field("uv", "f64[]", ("k", 2)),
        Field("depths", "f64[]", ("k",)),
    )

    seq: int
    stamp: float
    image_seq: int
    image_stamp: float
    valid: bool
    lost_reason: str
    s: np.ndarray
    L: np.ndarray
    uv: np.ndarray
    depths: np.ndarray

    def validate(self) -> None:
        if self.valid and self.lost_reason:
            raise ValueError(f"a valid feature set has no lost_reason (got {self.lost_reason!r})")
        if not self.valid and not self.lost_reason:
            raise ValueError("an invalid feature set must say why (lost_reason)")
        if self.valid and self.depths.size and (self.depths <= 0).any():
            raise ValueError("depths must be positive")
