"""The compiled pose and moment features (vision/_frame_math.c) against their Python twins:
the same numbers (bits where Python's sum() adds left to right, CPython 3.11), and None
exactly where the Python function raises."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from vision.exceptions import DegenerateFeatures, PoseEstimationError
from vision.features import _moment_terms_python, moment_features, moment_terms
from vision.geometry import rotation_about, transform
from vision.pose import _ippe_floats_python, ippe_floats
from vision.target import TargetModel

frame_math = pytest.importorskip("vision._frame_math", reason="vision._frame_math was not built (no C compiler at install)")

TARGET = TargetModel()
#: CPython 3.12 made sum() of floats compensated: the twins then agree to rounding, not to the bit
BITWISE = sys.version_info < (3, 12)


def same(compiled, python) -> None:
    a, b = np.asarray(compiled, dtype=float), np.asarray(python, dtype=float)
    if BITWISE:
        assert a.tobytes() == b.tobytes(), np.max(np.abs(a - b))
    else:
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)


def random_views(rng, count):
    """Normalised images of the target from random poses (tilts up to 75 deg, any roll), in front of the camera."""
    for _ in range(count):
        axis = rng.normal(size=3)
        R = rotation_about((0, 0, 1), rng.uniform(-np.pi, np.pi)) @ rotation_about(axis, rng.uniform(0, 1.3))
        t = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(0.25, 2.0)])
        points = transform(R, t, TARGET.points)
        if np.all(points[:, 2] > 0.05):
            yield points[:, :2] / points[:, 2:], points[:, 2]


def test_compiled_ippe_is_the_python_ippe():
    rng = np.random.default_rng(0)
    count = 0
    for xy, _ in random_views(rng, 400):
        xs, ys = xy.T.tolist()
        try:
            python = _ippe_floats_python(xs, ys, TARGET)
        except PoseEstimationError:
            assert frame_math.ippe(*xs, *ys, TARGET.width, TARGET.height) is None
            continue
        depths, R, t, squared = ippe_floats(xs, ys, TARGET)
        same([*depths, *R[0], *R[1], *R[2], *t, squared],
             [*python[0], *python[1][0], *python[1][1], *python[1][2], *python[2], python[3]])
        count += 1
    assert count > 350


def test_compiled_ippe_returns_none_where_python_raises():
    aligned = ([0.0, 0.1, 0.2, 0.3], [0.0, 0.1, 0.2, 0.3])
    mirrored = ([-0.1, 0.1, 0.1, -0.1], [0.1, 0.1, -0.1, -0.1])  # the target seen from its back
    crossed = ([-0.1, 0.1, -0.1, 0.1], [-0.1, -0.1, 0.1, 0.1])  # its centre would be behind the camera
    for xs, ys in (aligned, mirrored, crossed):
        with pytest.raises(PoseEstimationError):
            _ippe_floats_python(xs, ys, TARGET)
        assert frame_math.ippe(*xs, *ys, TARGET.width, TARGET.height) is None
        with pytest.raises(PoseEstimationError):
            ippe_floats(xs, ys, TARGET)  # the compiled None, then the Python error
    with pytest.raises(TypeError):
        frame_math.ippe(0.0, 0.1, 0.2)
    with pytest.raises(TypeError):
        frame_math.ippe(*"abcdefgh", 0.1, 0.1)


@pytest.mark.parametrize("exact", [True, False])
def test_compiled_moment_terms_are_the_python_moment_terms(exact):
    rng = np.random.default_rng(1)
    count = 0
    for n in (3, 4, 5, 8, 64):
        for _ in range(60):
            xy = rng.normal(scale=0.2, size=(n, 2))
            z = rng.uniform(0.2, 3.0, n)
            i, j = rng.choice(n, 2, replace=False).tolist()
            args = (*xy.T.tolist(), z.tolist(), i, j)
            refs = dict(area_ref=float(rng.uniform(0.01, 0.2)), depth_ref=float(rng.uniform(0.3, 1.0)), exact=exact)
            python = _moment_terms_python(*args, **refs)
            compiled = moment_terms(*args, **refs)
            assert frame_math.moment_terms(*args, refs["area_ref"], refs["depth_ref"], exact) is not None
            same([*compiled[0], *compiled[1], *compiled[2:5], *compiled[5]],
                 [*python[0], *python[1], *python[2:5], *python[5]])
            count += 1
    assert count == 300
    # beyond 64 points: the Python function
    xy, z = rng.normal(scale=0.2, size=(65, 2)), rng.uniform(0.2, 3.0, 65)
    assert frame_math.moment_terms(*xy.T.tolist(), z.tolist(), 0, 2, 0.1, 0.6, exact) is None
    assert moment_terms(*xy.T.tolist(), z.tolist(), 0, 2, area_ref=0.1, depth_ref=0.6, exact=exact) is not None


def test_compiled_moment_terms_return_none_where_python_raises():
    square = ([0.1, -0.1, -0.1, 0.1], [0.1, 0.1, -0.1, -0.1])  # isotropic: I1 = 0
    point = ([0.1] * 4, [0.2] * 4)  # no area
    diagonal = ([0.0, 0.1, 0.0, 0.3], [0.0, 0.2, 0.0, 0.1])  # ends 0 and 2 coincide
    for xs, ys in (square, point, diagonal):
        with pytest.raises(DegenerateFeatures):
            _moment_terms_python(xs, ys, [1.0] * 4, 0, 2, area_ref=0.1, depth_ref=0.6)
        assert frame_math.moment_terms(xs, ys, [1.0] * 4, 0, 2, 0.1, 0.6, True) is None
        with pytest.raises(DegenerateFeatures):
            moment_features(np.array([xs, ys]).T, 1.0, area_ref=0.1, depth_ref=0.6)
    for bad in ((np.zeros(4), [0.0] * 4, [1.0] * 4), ([0.0] * 4, [0.0] * 3, [1.0] * 4), (["a"] * 4, [0.0] * 4, [1.0] * 4)):
        with pytest.raises(TypeError):
            frame_math.moment_terms(*bad, 0, 2, 0.1, 0.6, True)
    assert frame_math.moment_terms([0.0, 0.1, 0.2], [0.0, 0.3, 0.1], [1.0] * 3, 0, 3, 0.1, 0.6, True) is None
