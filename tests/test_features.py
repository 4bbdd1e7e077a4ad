"""Visual features and their interaction matrices (vision.features), pure math."""

import numpy as np
import pytest

from vision.exceptions import DegenerateFeatures, InvalidPoints
from vision.features import (
    FEATURE_NAMES,
    TASK_NAMES,
    TASK_ROWS,
    feature_error,
    moment_features,
    point_interaction_matrices,
    wrap_alpha,
)
from vision.geometry import move_camera, rotation_about, transform, viewing_pose
from vision.target import TargetModel

TARGET = TargetModel()
AREA_REF, DEPTH_REF = 0.05, 0.6

#: (name, camera-from-target pose): fronto-parallel, tilted 20 and 40 deg about each side's
#: axis, off-centre and generic (tilted about a skew axis, rotated about the optical axis).
POSES = {
    "fronto": viewing_pose(0.6),
    "tilt20_short_axis": viewing_pose(0.6, (0, 1, 0), 20.0),
    "tilt40_short_axis": viewing_pose(0.6, (0, 1, 0), 40.0),
    "tilt20_long_axis": viewing_pose(0.6, (1, 0, 0), 20.0),
    "tilt40_long_axis": viewing_pose(0.6, (1, 0, 0), 40.0),
    "off_centre": viewing_pose(0.7, (0, 1, 0), 0.0, offset=(0.12, -0.08)),
    "off_centre_tilted": viewing_pose(0.8, (1, 1, 0), 30.0, offset=(-0.15, 0.1)),
    "generic": (rotation_about((0, 0, 1), 0.7) @ rotation_about((1, -0.4, 0), 0.6), np.array([0.05, 0.03, 0.9])),
}


def features_of(points_camera, method="exact"):
    xy = points_camera[:, :2] / points_camera[:, 2:3]
    return moment_features(xy, points_camera[:, 2], area_ref=AREA_REF, depth_ref=DEPTH_REF, method=method)


def numeric_interaction(points_camera, h=1e-6):
    """(6, 6) finite-difference L: central differences of s under unit camera twists."""
    L = np.empty((6, 6))
    for k in range(6):
        twist = np.zeros(6)
        twist[k] = h
        s_plus = features_of(move_camera(points_camera, twist)).s
        s_minus = features_of(move_camera(points_camera, -twist)).s
        L[:, k] = feature_error(s_plus, s_minus) / (2 * h)
    return L


@pytest.mark.parametrize("pose_name", list(POSES))
def test_exact_interaction_matches_finite_differences(pose_name):
    R, t = POSES[pose_name]
    P = transform(R, t, TARGET.points)
    L = features_of(P).L
    L_num = numeric_interaction(P)
    for row, name in enumerate(FEATURE_NAMES):
        scale = np.max(np.abs(L_num[row]))
        assert scale > 0
        np.testing.assert_allclose(L[row], L_num[row], rtol=0, atol=1e-6 * scale, err_msg=f"{pose_name}: {name}")


def test_point_matrices_match_finite_differences():
    rng = np.random.default_rng(1)
    P = rng.uniform([-0.3, -0.3, 0.4], [0.3, 0.3, 1.5], size=(5, 3))
    Lx, Ly = point_interaction_matrices(P[:, :2] / P[:, 2:], P[:, 2])
    h = 1e-6
    for k in range(6):
        tw = np.zeros(6)
        tw[k] = h
        Pp, Pm = move_camera(P, tw), move_camera(P, -tw)
        dxy = (Pp[:, :2] / Pp[:, 2:] - Pm[:, :2] / Pm[:, 2:]) / (2 * h)
        np.testing.assert_allclose(Lx[:, k], dxy[:, 0], atol=1e-7)
        np.testing.assert_allclose(Ly[:, k], dxy[:, 1], atol=1e-7)


def test_random_point_sets_match_finite_differences():
    """Not only rectangles: any (non-planar too) point set, with its true depths."""
    rng = np.random.default_rng(7)
    for _ in range(5):
        P = rng.uniform([-0.25, -0.2, 0.5], [0.25, 0.2, 1.2], size=(4, 3))
        L, L_num = features_of(P).L, numeric_interaction(P)
        scale = np.max(np.abs(L_num), axis=1, keepdims=True)
        assert np.all(np.abs(L - L_num) <= 1e-6 * scale)


def plane_coefficients(R, t):
    """(A, B, C) of the target plane 1/Z = A x + B y + C in the camera frame."""
    n = R[:, 2]  # plane normal in the camera frame
    d = n @ t  # n . P = d for points P of the plane
    return n / d


@pytest.mark.parametrize("pose_name", ["tilt20_long_axis", "off_centre_tilted", "generic"])
def test_chain_rule_reproduces_method_closed_forms(pose_name):
    """docs/method.md §5 closed forms for x_g, y_g, alpha and a_n equal the chain rule."""
    R, t = POSES[pose_name]
    P = transform(R, t, TARGET.points)
    f = features_of(P)
    xy = P[:, :2] / P[:, 2:]
    A, B, C = plane_coefficients(R, t)
    xg, yg, alpha, a_n = f.s[:4]
    xt, yt = xy[:, 0] - xg, xy[:, 1] - yg
    n20, n02, n11 = (xt * xt).mean(), (yt * yt).mean(), (xt * yt).mean()
    iz = A * xg + B * yg + C
    L_xg = [-iz, 0, xg * iz + A * n20 + B * n11, xg * yg + n11, -(1 + xg**2 + n20), yg]
    L_yg = [0, -iz, yg * iz + A * n11 + B * n02, 1 + yg**2 + n02, -(xg * yg + n11), -xg]
    i, j = 0, 2
    l = np.hypot(*(xy[j] - xy[i]))
    xc, yc = (xy[i] + xy[j]) / 2
    rho = xc * np.sin(alpha) - yc * np.cos(alpha)
    lam = 1 / P[i, 2] - 1 / P[j, 2]
    L_alpha = [-lam * np.sin(alpha) / l, lam * np.cos(alpha) / l, lam * rho / l,
               -rho * np.sin(alpha), rho * np.cos(alpha), -1]
    Lx, Ly = point_interaction_matrices(xy, P[:, 2])
    L_a = 2 * (xt @ Lx + yt @ Ly)
    L_an = -(a_n / (2 * f.area)) * L_a
    np.testing.assert_allclose(f.L[0], L_xg, atol=1e-12)
    np.testing.assert_allclose(f.L[1], L_yg, atol=1e-12)
    np.testing.assert_allclose(f.L[2], L_alpha, atol=1e-12)
    np.testing.assert_allclose(f.L[3], L_an, atol=1e-12)


def test_paper_approximation_exact_when_parallel_and_wrong_when_tilted():
    # parallel to the image (any offset): the paper's rows 1-4 equal the exact rows, except the
    # centre of gravity which drops the n_ij terms (docs/method.md: about 2 % off even when parallel)
    P = transform(*POSES["off_centre"], TARGET.points)
    exact, paper = features_of(P), features_of(P, "paper")
    np.testing.assert_allclose(paper.L[2:], exact.L[2:], atol=1e-12)
    centre_gap = np.abs(paper.L[:2] - exact.L[:2]).max() / np.abs(exact.L[:2]).max()
    assert 1e-3 < centre_gap < 0.05
    # tilted: the approximation misses the translational coupling
    P = transform(*POSES["tilt40_long_axis"], TARGET.points)
    exact, paper = features_of(P), features_of(P, "paper")
    gap = np.abs(paper.L - exact.L).max(axis=1) / np.abs(exact.L).max(axis=1)
    assert gap[2] > 0.04 and gap[3] > 0.1 and gap[4:].max() > 0.5


def sx_sy(xy):
    return moment_features(xy, np.ones(len(xy)), area_ref=1.0, depth_ref=1.0).s[4:]


def test_third_order_features_invariant_to_translation_and_scale_rotation_turns_them():
    rng = np.random.default_rng(3)
    xy = rng.normal(scale=0.1, size=(4, 2))
    ref = sx_sy(xy)
    assert np.linalg.norm(ref) > 1e-3
    for shift, scale in [((0.1, -0.2), 1.0), ((0, 0), 2.5), ((-0.3, 0.05), 0.4)]:
        np.testing.assert_allclose(sx_sy(xy * scale + shift), ref, atol=1e-12)
    for theta in (0.3, -1.2, np.pi / 2, 2.5):
        c, s = np.cos(theta), np.sin(theta)
        turned = sx_sy(xy @ np.array([[c, -s], [s, c]]).T)
        # norm invariant; the vector turns by -theta (not rotation-invariant, see features.py)
        np.testing.assert_allclose(np.linalg.norm(turned), np.linalg.norm(ref), rtol=1e-12)
        np.testing.assert_allclose(turned, np.array([[c, s], [-s, c]]) @ ref, atol=1e-12)


def test_features_other_than_alpha_invariant_to_point_order():
    P = transform(*POSES["generic"], TARGET.points)
    ref = features_of(P)
    rng = np.random.default_rng(5)
    for _ in range(5):
        perm = rng.permutation(4)
        f = features_of(P[perm])
        keep = [0, 1, 3, 4, 5]
        np.testing.assert_allclose(f.s[keep], ref.s[keep], atol=1e-14)
        np.testing.assert_allclose(f.L[keep], ref.L[keep], atol=1e-12)


def test_area_feature_equals_reference_depth_at_reference_area():
    P = transform(*POSES["tilt20_long_axis"], TARGET.points)
    f = features_of(P)
    f2 = moment_features(P[:, :2] / P[:, 2:], P[:, 2], area_ref=f.area, depth_ref=0.6)
    assert f2.s[3] == pytest.approx(0.6)


def test_alpha_error_wraps_to_a_full_turn():
    """α is the angle of the oriented diagonal: its error lives on (-π, π] (docs/method.md §5), so a
    half turn is a real error of π, never read as none (which would servo to the twin)."""
    s = np.zeros(6)
    s_star = np.zeros(6)
    for a, expected in [(0.1, 0.1), (np.pi / 2, np.pi / 2), (-np.pi / 2, -np.pi / 2), (np.pi - 0.1, np.pi - 0.1),
                        (np.pi, np.pi), (-np.pi, np.pi), (np.pi + 0.1, -np.pi + 0.1), (3 * np.pi / 2 + 0.1, -np.pi / 2 + 0.1),
                        (2 * np.pi + 0.1, 0.1), (np.radians(134.0), np.radians(134.0))]:
        s[2] = a
        assert feature_error(s, s_star)[2] == pytest.approx(expected)
    e = feature_error(np.ones((3, 6)) * 2.0, np.zeros(6))
    assert e.shape == (3, 6) and np.all(e[:, [0, 1, 3, 4, 5]] == 2.0)
    w = wrap_alpha(np.linspace(-10, 10, 1001))
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.exp(1j * w), np.exp(1j * np.linspace(-10, 10, 1001)), atol=1e-12)
    assert isinstance(wrap_alpha(3.0), float) and wrap_alpha(np.pi) == np.pi


def test_task_rows_cover_all_features_in_push_order():
    assert TASK_NAMES == ("centre", "alpha", "area", "third_order")
    rows = [r for name in TASK_NAMES for r in TASK_ROWS[name]]
    assert rows == list(range(len(FEATURE_NAMES)))


def test_stacked_matrix_well_conditioned_at_fronto_parallel_pose():
    sv = features_of(transform(*POSES["fronto"], TARGET.points)).singular_values()
    assert sv[-1] > 0.05 and sv[0] / sv[-1] < 50


def test_stacked_matrix_singular_near_20_8_deg_tilt_about_short_side_axis():
    """docs/method.md: tilting the 0.20 x 0.14 m rectangle about its short-side axis makes the stacked
    6x6 singular near 20.8 deg; about its long-side axis it stays well conditioned."""
    tilts = np.arange(15.0, 26.0, 0.1)
    smallest = [features_of(transform(*viewing_pose(0.6, (0, 1, 0), a), TARGET.points)).singular_values()[-1]
                for a in tilts]
    at = tilts[int(np.argmin(smallest))]
    assert abs(at - 20.8) < 0.3
    fronto_smallest = features_of(transform(*POSES["fronto"], TARGET.points)).singular_values()[-1]
    assert min(smallest) < 0.01 * fronto_smallest
    long_axis = [features_of(transform(*viewing_pose(0.6, (1, 0, 0), a), TARGET.points)).singular_values()[-1]
                 for a in (10.0, 20.0, 20.8, 30.0, 40.0)]
    assert min(long_axis) > 0.05


def test_degenerate_and_invalid_inputs_raise_specific_errors():
    with pytest.raises(DegenerateFeatures):
        moment_features(np.zeros((4, 2)), np.ones(4), area_ref=1, depth_ref=1)
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * 0.1
    with pytest.raises(DegenerateFeatures):  # isotropic second moments: s_x, s_y undefined
        moment_features(square, np.ones(4), area_ref=1, depth_ref=1)
    good = square * [1.4, 1.0]
    with pytest.raises(InvalidPoints):
        moment_features(good, -np.ones(4), area_ref=1, depth_ref=1)
    with pytest.raises(InvalidPoints):
        moment_features(good[:, :1], np.ones(4), area_ref=1, depth_ref=1)
    with pytest.raises(InvalidPoints):
        moment_features(good * np.nan, np.ones(4), area_ref=1, depth_ref=1)
    with pytest.raises(ValueError):
        moment_features(good, np.ones(4), area_ref=1, depth_ref=1, method="nope")


def test_each_call_returns_its_own_arrays():
    """s and L are fresh per call (a caller may keep or modify them): no shared buffer."""
    xy = transform(*POSES["generic"], TARGET.points)
    first = features_of(xy)
    s_copy, L_copy = first.s.copy(), first.L.copy()
    second = features_of(xy * [1.0, 1.0, 1.1])
    assert not np.shares_memory(first.s, second.s) and not np.shares_memory(first.L, second.L)
    assert not np.shares_memory(first.s, first.L)
    np.testing.assert_array_equal(first.s, s_copy)
    np.testing.assert_array_equal(first.L, L_copy)


@pytest.mark.parametrize("path", ["installed", "numpy"])
def test_interaction_is_the_chain_rule_on_the_derivative_of_s(path, monkeypatch):
    """L (the compiled one, written row by row with G never formed, where the install built it;
    and the numpy one) against G @ [L_x; L_y] with G the central differences of s over the
    normalised points; its last column is (y_g, -x_g, -1, 0, ...) exactly."""
    import vision.features

    if path == "numpy":
        monkeypatch.setattr(vision.features, "_compiled_moment_terms", None)
    rng = np.random.default_rng(11)
    xy = transform(*POSES["generic"], TARGET.points)
    xy = xy[:, :2] / xy[:, 2:]
    z = rng.uniform(0.5, 1.0, 4)
    f = moment_features(xy, z, area_ref=AREA_REF, depth_ref=DEPTH_REF)
    s, L = f.s, f.L
    h = 1e-7
    G = np.empty((6, 8))  # ds / d(x_1..4, y_1..4)
    for k in range(8):
        step = np.zeros(8)
        step[k] = h
        plus = moment_features((xy.T.reshape(-1) + step).reshape(2, 4).T, z, area_ref=AREA_REF, depth_ref=DEPTH_REF).s
        minus = moment_features((xy.T.reshape(-1) - step).reshape(2, 4).T, z, area_ref=AREA_REF, depth_ref=DEPTH_REF).s
        G[:, k] = feature_error(plus, minus) / (2 * h)
    Lx, Ly = point_interaction_matrices(xy, z)
    numeric = G @ np.vstack([Lx, Ly])
    np.testing.assert_allclose(L, numeric, rtol=0, atol=1e-6 * np.abs(numeric).max())
    if path == "installed" and vision.features._compiled_moment_terms is not None:  # written out in C
        assert L[0, 5] == s[1] and L[1, 5] == -s[0] and L[2, 5] == -1.0 and L[3, 5] == 0.0
        assert L[0, 1] == 0.0 and L[1, 0] == 0.0
    else:
        np.testing.assert_allclose(L[:4, 5], [s[1], -s[0], -1.0, 0.0], rtol=0, atol=1e-12)
