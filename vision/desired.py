"""The goal of the servo: the desired features (s*, a*, Z*, the labelled pixels, the target),
and their file ``desired.json`` (schema ``vservo.vision.desired``, version 1).

The vision package owns the format: it computes the features, teaches the goal
(:meth:`vision.pipeline.VisionPipeline.teach`, :mod:`vision.teach`) and measures with the
target the file stores; the controller reads s* from the same file through
:func:`load_desired`, the one loader, whose one error is :class:`DesiredFormatError`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hal.files import file_problem, write_json
from vision.camera import CameraIntrinsics
from vision.correspondence import first_view_permutation
from vision.exceptions import VisionError
from vision.features import FEATURE_NAMES, moment_features
from vision.geometry import transform
from vision.pose import DEPTH_MODES, pnp_depths
from vision.target import TargetModel


class DesiredFormatError(VisionError, ValueError):
    """A desired-features file that cannot be a goal (unreadable; wrong schema, version or
    content): ``path``, ``reason``; the message is one line."""

    def __init__(self, path: str, reason: str):
        self.path = path
        self.reason = reason
        super().__init__(f"desired features {path}: {reason}")


@dataclass(frozen=True, eq=False)
class DesiredFeatures:
    """The goal: s_star (6,), area_ref a* = mu20 + mu02 and depth_ref Z* [m] at the desired
    view (a_n* = Z*), uv (4, 2) its labelled pixels, diagonal used for alpha, how the depths
    were obtained ("pose", "pnp" or "prior"), and the ``target`` it was taught with (stored in
    the file: ``vservo vision`` measures with that target; None in files from before it was)."""

    s_star: np.ndarray
    area_ref: float
    depth_ref: float
    uv: np.ndarray
    diagonal: tuple[int, int] = (0, 2)
    depth_mode: str = "pnp"
    target: TargetModel | None = None

    SCHEMA = "vservo.vision.desired"
    VERSION = 1

    @classmethod
    def from_normalized(cls, uv, xy, depths, *, diagonal=(0, 2), depth_mode: str, target: TargetModel | None = None) -> DesiredFeatures:
        """From labelled pixels, their normalised coordinates and depths [m] (of ``target``)."""
        z = np.asarray(depths, dtype=float)
        depth_ref = float(1.0 / np.mean(1.0 / z))
        xy = np.asarray(xy, dtype=float)
        xt = xy - xy.mean(axis=0)
        area_ref = float(np.sum(xt * xt))
        f = moment_features(xy, z, area_ref=area_ref, depth_ref=depth_ref, diagonal=diagonal)
        return cls(s_star=f.s, area_ref=area_ref, depth_ref=depth_ref, uv=np.asarray(uv, dtype=float),
                   diagonal=tuple(int(i) for i in diagonal), depth_mode=depth_mode, target=target)

    @classmethod
    def from_pixels(cls, uv, intrinsics: CameraIntrinsics, target: TargetModel | None = None, *,
                    depth_mode: str = "pnp", depth_prior: float | None = None, labelled: bool = False,
                    diagonal=(0, 2)) -> DesiredFeatures:
        """Teach from the dots' pixels (labelled afresh unless ``labelled``).  Depths by PnP of the
        target model, or ``depth_prior`` [m] for every point (``depth_mode="prior"``)."""
        target = target or TargetModel()
        uv = np.asarray(uv, dtype=float)
        xy = intrinsics.pixel_to_normalized(uv)
        if not labelled:
            perm = first_view_permutation(xy, target, depth_mode)
            uv, xy = uv[perm], xy[perm]
        if depth_mode == "pnp":
            depths, _ = pnp_depths(xy, target)
        elif depth_mode == "prior":
            if depth_prior is None or not depth_prior > 0:
                raise VisionError(f"depth_mode='prior' needs depth_prior > 0 [m], got {depth_prior}")
            depths = np.full(len(xy), float(depth_prior))
        else:
            raise VisionError(f"depth_mode must be one of {DEPTH_MODES}, got {depth_mode!r}")
        return cls.from_normalized(uv, xy, depths, diagonal=diagonal, depth_mode=depth_mode, target=target)

    @classmethod
    def from_pose(cls, R, t, intrinsics: CameraIntrinsics, target: TargetModel | None = None, *,
                  diagonal=(0, 2)) -> DesiredFeatures:
        """Goal from a desired camera-from-target pose (R, t): the model's dots projected, with
        their exact depths, labelled in the model's order."""
        target = target or TargetModel()
        P = transform(R, t, target.points)
        if np.any(P[:, 2] <= 0):
            raise VisionError(f"desired pose puts target dots behind the camera (depths {P[:, 2].tolist()})")
        xy = P[:, :2] / P[:, 2:3]
        uv = intrinsics.normalized_to_pixel(xy)
        return cls.from_normalized(uv, xy, P[:, 2], diagonal=diagonal, depth_mode="pose", target=target)

    # ---- JSON
    def to_dict(self) -> dict:
        return {
            "schema": self.SCHEMA, "version": self.VERSION,
            "feature_names": list(FEATURE_NAMES), "s_star": [float(v) for v in self.s_star],
            "area_ref": self.area_ref, "depth_ref": self.depth_ref,
            "uv": np.asarray(self.uv, dtype=float).tolist(), "diagonal": list(self.diagonal),
            "depth_mode": self.depth_mode,
            **({} if self.target is None else {"target": self.target.to_dict()}),
        }

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> DesiredFeatures:
        """The goal of a desired-features file's content, checked: the schema and version,
        ``s_star`` (6,) finite with a_n* > 0 and |alpha*| <= pi, ``uv`` (4, 2) finite,
        area_ref and depth_ref finite and > 0, the target if stored.  Raises
        :class:`DesiredFormatError` (``source`` names the file) for anything else."""
        if not isinstance(data, dict) or data.get("schema") != cls.SCHEMA:
            raise DesiredFormatError(source, f"schema is not {cls.SCHEMA!r}")
        if data.get("version") != cls.VERSION:
            raise DesiredFormatError(source, f"version {data.get('version')!r}, this code reads {cls.VERSION}")
        try:
            s_star = np.asarray(data["s_star"], dtype=float)
            uv = np.asarray(data["uv"], dtype=float)
            area_ref, depth_ref = float(data["area_ref"]), float(data["depth_ref"])
            diagonal = tuple(int(i) for i in data.get("diagonal", (0, 2)))
        except (KeyError, TypeError, ValueError) as exc:
            raise DesiredFormatError(source, f"bad or missing field: {exc}") from exc
        if s_star.shape != (len(FEATURE_NAMES),) or not np.all(np.isfinite(s_star)):
            raise DesiredFormatError(source, f"s_star must be {len(FEATURE_NAMES)} finite numbers, got {s_star.tolist()}")
        if not s_star[3] > 0 or abs(s_star[2]) > np.pi + 1e-9:
            raise DesiredFormatError(source, f"s_star has a_n* = {s_star[3]:g} (must be > 0) and alpha* = {s_star[2]:g} (must be in [-pi, pi])")
        if uv.shape != (4, 2) or not np.all(np.isfinite(uv)):
            raise DesiredFormatError(source, f"uv must be 4 finite pixel pairs, got shape {uv.shape}")
        for name, value in (("area_ref", area_ref), ("depth_ref", depth_ref)):
            if not (np.isfinite(value) and value > 0):
                raise DesiredFormatError(source, f"{name} = {value!r} must be finite and > 0")
        try:
            target = None if data.get("target") is None else TargetModel.from_dict(data["target"], f"{source}: target")
        except VisionError as exc:
            raise DesiredFormatError(source, str(exc)) from None
        return cls(s_star=s_star, area_ref=area_ref, depth_ref=depth_ref, uv=uv, diagonal=diagonal,
                   depth_mode=str(data.get("depth_mode", "pnp")), target=target)

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> DesiredFeatures:
        """The goal in the file ``path``, checked (:meth:`from_dict`); a file that cannot be
        read (missing, a folder, a FIFO, not JSON) raises :class:`DesiredFormatError` too."""
        path = str(path)
        problem = file_problem(path)  # a FIFO would block the read for ever
        if problem:
            raise DesiredFormatError(path, problem)
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:  # ValueError: not JSON, or not UTF-8 text at all (an image)
            raise DesiredFormatError(path, f"cannot read JSON: {exc}") from None
        return cls.from_dict(data, path)


def load_desired(path: str | Path) -> DesiredFeatures:
    """The goal in the desired-features file ``path``, checked (:meth:`DesiredFeatures.load`):
    the one loader of the format, for the programs, the tools and the experiments."""
    return DesiredFeatures.load(path)
