"""Intrinsics files in three formats, read and written: a user's existing calibration works unchanged.

- ``vservo``: the JSON of :class:`vision.camera.CameraIntrinsics` (``.json``);
- ``opencv``: OpenCV's calibration YAML (a ``%YAML`` header, ``!!opencv-matrix``; the keys of
  OpenCV's calibration sample: ``image_width``, ``image_height``, ``camera_matrix``,
  ``distortion_coefficients``), read and written by ``cv2.FileStorage``;
- ``ros``: ROS's ``camera_info`` YAML (camera_calibration_parsers: ``image_width``,
  ``image_height``, ``camera_name``, ``camera_matrix``, ``distortion_model`` (``plumb_bob`` or
  ``rational_polynomial``), ``distortion_coefficients``, ``rectification_matrix``,
  ``projection_matrix``; each matrix as ``rows``, ``cols``, ``data``).

:func:`load_intrinsics` tells the format from the file's content; :func:`save_intrinsics` from
``fmt`` or else the suffix (``.json`` vservo, ``.yaml``/``.yml`` ROS). A file that is not one of
them, or that holds a camera vservo cannot use (a fisheye ``equidistant`` model, a rectified
stereo camera), is refused with :class:`~vision.exceptions.InvalidIntrinsics` saying why.

For the programs: :func:`load_checked_intrinsics` (``--intrinsics FILE``: the file checked,
then plausible values, :func:`check_intrinsics`) and :func:`default_intrinsics` (the simulated
camera of a robot model).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from hal.files import file_problem
from vision.camera import CameraIntrinsics
from vision.exceptions import InvalidIntrinsics

FORMATS = ("vservo", "opencv", "ros")
#: ROS distortion models by coefficient count (the ones CameraIntrinsics' OpenCV model covers)
ROS_MODELS = {"plumb_bob": (5,), "rational_polynomial": (8,)}


def _refuse(path, reason: str) -> InvalidIntrinsics:
    return InvalidIntrinsics("file", str(path), reason)


#: what a file that is none of :data:`FORMATS` is told
NOT_INTRINSICS = "neither vservo JSON, OpenCV calibration YAML nor ROS camera_info YAML"


def detect_format(text: str) -> str:
    """``vservo``, ``opencv`` or ``ros`` from a file's text (:class:`ValueError` otherwise)."""
    head = text.lstrip()
    if head.startswith("{"):
        return "vservo"
    if head.startswith("%YAML") or "!!opencv-matrix" in text:
        return "opencv"
    if "camera_matrix" in text:
        return "ros"
    raise ValueError(NOT_INTRINSICS)


def load_intrinsics(path: str | Path) -> CameraIntrinsics:
    """Intrinsics from a file of any of :data:`FORMATS` (told by its content); a binary file
    (an image given by mistake) is refused as none of them."""
    try:
        text = Path(path).read_text()
    except UnicodeDecodeError:
        raise _refuse(path, f"a binary file (an image?), {NOT_INTRINSICS}") from None
    except OSError as exc:
        raise _refuse(path, f"cannot read intrinsics: {exc.strerror or exc}") from None
    try:
        fmt = detect_format(text)
    except ValueError as exc:
        raise _refuse(path, str(exc)) from None
    if fmt == "vservo":
        return CameraIntrinsics.from_dict(_mapping(path, text, json.loads, json.JSONDecodeError, "intrinsics JSON"))
    return _load_opencv(path) if fmt == "opencv" else _load_ros(path, text)


def _mapping(path, text: str, parse, parse_error, what: str) -> dict:
    """``parse(text)``, which must give a mapping (else refused, saying ``what`` it should be)."""
    try:
        data = parse(text)
    except parse_error as exc:
        raise _refuse(path, f"{what} is not valid: {' '.join(str(exc).split())}") from None
    if not isinstance(data, dict):
        raise _refuse(path, f"{what} must be a mapping (an object)")
    return data


def _intrinsics(path, width, height, K, dist) -> CameraIntrinsics:
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise _refuse(path, f"the camera matrix must be 3x3, got shape {K.shape}")
    if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]):
        raise _refuse(path, f"a skewed camera matrix (K[0,1] = {K[0, 1]:g}) is not supported")
    coeffs = None if dist is None else tuple(float(c) for c in np.asarray(dist, dtype=float).ravel())
    if coeffs is not None and len(coeffs) == 0:
        coeffs = None
    try:
        return CameraIntrinsics(int(width), int(height), K[0, 0], K[1, 1], K[0, 2], K[1, 2], coeffs)
    except (TypeError, ValueError) as exc:
        raise _refuse(path, str(getattr(exc, "reason", exc))) from None


def _load_opencv(path) -> CameraIntrinsics:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise _refuse(path, "OpenCV cannot parse this YAML")

        def first(*names):
            for name in names:
                node = fs.getNode(name)
                if not node.empty():
                    return node
            return None

        K = first("camera_matrix", "cameraMatrix", "K")
        dist = first("distortion_coefficients", "dist_coeffs", "distCoeffs", "D")
        width, height = first("image_width"), first("image_height")
        size = first("image_size", "imageSize")
        if K is None:
            raise _refuse(path, "no camera_matrix in this OpenCV YAML")
        if width is not None and height is not None:
            w, h = width.real(), height.real()
        elif size is not None and size.isSeq() and size.size() == 2:
            w, h = size.at(0).real(), size.at(1).real()
        else:
            raise _refuse(path, "no image_width / image_height in this OpenCV YAML")
        return _intrinsics(path, w, h, K.mat(), None if dist is None else dist.mat())
    finally:
        fs.release()


def _ros_matrix(path, data: dict, name: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    node = data.get(name)
    if not isinstance(node, dict) or "data" not in node:
        raise _refuse(path, f"camera_info YAML: {name} must have rows, cols and data")
    values = np.asarray(node["data"], dtype=float)
    rows, cols = int(node.get("rows", 1)), int(node.get("cols", values.size))
    if values.size != rows * cols or (shape is not None and (rows, cols) != shape):
        raise _refuse(path, f"camera_info YAML: {name} is {rows}x{cols} with {values.size} values")
    return values.reshape(rows, cols)


def _load_ros(path, text: str) -> CameraIntrinsics:
    import yaml

    data = _mapping(path, text, yaml.safe_load, yaml.YAMLError, "camera_info YAML")
    missing = [k for k in ("image_width", "image_height", "camera_matrix") if k not in data]
    if missing:
        raise _refuse(path, f"camera_info YAML lacks {', '.join(missing)}")
    K = _ros_matrix(path, data, "camera_matrix", (3, 3))
    model = data.get("distortion_model", "plumb_bob")
    dist = _ros_matrix(path, data, "distortion_coefficients") if "distortion_coefficients" in data else None
    if model not in ROS_MODELS:
        raise _refuse(path, f"distortion model {model!r} is not supported (vservo's camera model takes {', '.join(ROS_MODELS)})")
    if dist is not None and dist.size not in ROS_MODELS[model] and np.any(dist):
        raise _refuse(path, f"{model} needs {ROS_MODELS[model][0]} distortion coefficients, got {dist.size}")
    if "rectification_matrix" in data and not np.allclose(_ros_matrix(path, data, "rectification_matrix", (3, 3)), np.eye(3)):
        raise _refuse(path, "a rectified (stereo) camera_info is not supported: its rectification_matrix is not the identity")
    return _intrinsics(path, data["image_width"], data["image_height"], K, dist)


def format_for(path: str | Path, fmt: str | None = None) -> str:
    """The format to write ``path`` in: ``fmt`` if given, else by suffix (.json vservo, .yaml/.yml ROS)."""
    if fmt is not None:
        if fmt not in FORMATS:
            raise ValueError(f"intrinsics format {fmt!r} is not one of {', '.join(FORMATS)}")
        return fmt
    suffix = Path(path).suffix.lower()
    if suffix == ".json":
        return "vservo"
    if suffix in (".yaml", ".yml"):
        return "ros"
    raise ValueError(f"cannot tell the intrinsics format from {Path(path).name!r}: name it .json or .yaml, or give the format")


def save_intrinsics(intrinsics: CameraIntrinsics, path: str | Path, fmt: str | None = None, *,
                    camera_name: str = "camera", rms_px: float | None = None) -> str:  # fmt: skip
    """Write ``intrinsics`` to ``path`` in ``fmt`` (:func:`format_for`); returns the format.
    The file is written whole or not at all (a temporary file renamed)."""
    fmt = format_for(path, fmt)
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent if str(path.parent) else ".", prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        if fmt == "vservo":
            intrinsics.save(tmp)
        elif fmt == "opencv":
            _save_opencv(intrinsics, tmp, rms_px)
        else:
            Path(tmp).write_text(_ros_text(intrinsics, camera_name))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return fmt


def _distortion(intrinsics: CameraIntrinsics, size: int) -> np.ndarray:
    d = np.zeros(size) if intrinsics.distortion is None else np.asarray(intrinsics.distortion, dtype=float)
    return np.pad(d, (0, max(0, size - d.size)))


def _save_opencv(intrinsics: CameraIntrinsics, path: str, rms_px: float | None) -> None:
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    try:
        fs.write("image_width", intrinsics.width)
        fs.write("image_height", intrinsics.height)
        fs.write("camera_matrix", np.asarray(intrinsics.K, dtype=float))
        size = 5 if intrinsics.distortion is None or len(intrinsics.distortion) <= 5 else len(intrinsics.distortion)
        fs.write("distortion_coefficients", _distortion(intrinsics, size).reshape(1, -1))
        if rms_px is not None:
            fs.write("avg_reprojection_error", float(rms_px))
    finally:
        fs.release()


def _ros_text(intrinsics: CameraIntrinsics, camera_name: str) -> str:
    import yaml

    n = 5 if intrinsics.distortion is None or len(intrinsics.distortion) <= 5 else 8
    if intrinsics.distortion is not None and len(intrinsics.distortion) > 8:
        raise ValueError(f"ROS camera_info takes 5 or 8 distortion coefficients, these intrinsics have {len(intrinsics.distortion)}")
    K = np.asarray(intrinsics.K, dtype=float)
    P = np.hstack((K, np.zeros((3, 1))))

    def matrix(a: np.ndarray) -> dict:
        a = np.atleast_2d(a)
        return {"rows": int(a.shape[0]), "cols": int(a.shape[1]), "data": [float(v) for v in a.ravel()]}

    data = {
        "image_width": intrinsics.width, "image_height": intrinsics.height, "camera_name": camera_name,
        "camera_matrix": matrix(K), "distortion_model": "plumb_bob" if n == 5 else "rational_polynomial",
        "distortion_coefficients": matrix(_distortion(intrinsics, n)),
        "rectification_matrix": matrix(np.eye(3)), "projection_matrix": matrix(P),
    }  # fmt: skip
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)


def load_checked_intrinsics(path: str | Path) -> CameraIntrinsics:
    """The intrinsics a program is given (``--intrinsics FILE``): :func:`load_intrinsics`,
    checked (:func:`check_intrinsics`); :class:`ValueError` naming the file for anything else:
    no such file, not a regular file (a FIFO would block the read), not intrinsics (an image
    given by mistake), bad values."""
    from hal.errors import VservoError

    problem = file_problem(path)
    if problem:
        raise ValueError(f"intrinsics {path}: {problem}")
    try:
        intrinsics = load_intrinsics(path)
    except VservoError as exc:
        raise ValueError(f"intrinsics {path}: {exc}") from None
    check_intrinsics(intrinsics, str(path))
    return intrinsics


def check_intrinsics(intr, source: str) -> None:
    """Finite positive focal lengths [px], the principal point [px] inside the image, a
    positive size; :class:`ValueError` with the source and the value otherwise."""
    values = [intr.fx, intr.fy, intr.cx, intr.cy]
    if not all(np.isfinite(v) for v in values) or not (intr.fx > 0 and intr.fy > 0):
        raise ValueError(f"intrinsics {source}: focal lengths must be finite and > 0 and the principal point finite (fx {intr.fx}, fy {intr.fy}, cx {intr.cx}, cy {intr.cy})")
    if not (intr.width > 0 and intr.height > 0 and 0 <= intr.cx <= intr.width and 0 <= intr.cy <= intr.height):
        raise ValueError(f"intrinsics {source}: principal point ({intr.cx}, {intr.cy}) outside the {intr.width}x{intr.height} image")


def default_intrinsics(robot: str, width: int = 640, height: int = 480) -> CameraIntrinsics:
    """Intrinsics of the simulated eye-in-hand camera of ``robot`` (its MJCF's fovy)."""
    import xml.etree.ElementTree as ET

    from hal.robot import robot_path

    for cam in ET.parse(robot_path(robot)).getroot().iter("camera"):
        if cam.get("name") == "eye_in_hand":
            return CameraIntrinsics.from_fovy(width, height, float(cam.get("fovy", "45")))
    raise ValueError(f"robot {robot!r} has no eye_in_hand camera: give --intrinsics")
