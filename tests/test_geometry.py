"""geometry: rotations, rigid inverse, voxel keys and box IoU against closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from fruittrack.geometry import (VOXEL_KEY_BITS, VOXEL_KEY_OFFSET, box_iou, invert, make_T, orthonormalize,
                                 rotation_angle, rotation_angle_deg, so3_exp, voxel_keys)


def _Rz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_so3_exp_of_known_axis_angles():
    np.testing.assert_allclose(so3_exp(np.array([0.0, 0.0, np.pi / 2])), _Rz(np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(so3_exp(np.array([0.0, 0.0, 0.3])), _Rz(0.3), atol=1e-15)
    np.testing.assert_allclose(so3_exp(np.array([np.pi, 0.0, 0.0])), np.diag([1.0, -1.0, -1.0]), atol=1e-15)
    assert np.array_equal(so3_exp(np.zeros(3)), np.eye(3))
    w = np.array([1e-5, -2e-5, 3e-5])  # the series branch: first order, I + [w]x
    skew = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    np.testing.assert_allclose(so3_exp(w), np.eye(3) + skew, atol=1e-9)
    axis = np.array([1.0, 2.0, 2.0]) / 3.0  # a rotation vector's angle is its norm, its axis is fixed
    R = so3_exp(0.7 * axis)
    assert rotation_angle(R) == pytest.approx(0.7, abs=1e-12)
    np.testing.assert_allclose(R @ axis, axis, atol=1e-15)


def test_rotation_angle_and_degrees():
    assert rotation_angle(_Rz(0.25)) == pytest.approx(0.25, abs=1e-12)
    assert rotation_angle(np.eye(4)) == 0.0
    assert rotation_angle_deg(make_T(_Rz(np.pi / 3))) == pytest.approx(60.0, abs=1e-9)


def test_invert_composes_to_identity():
    T = make_T(so3_exp(np.array([0.3, -0.2, 0.9])), [1.0, -2.0, 0.5])
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-15)
    np.testing.assert_allclose(T @ invert(T), np.eye(4), atol=1e-15)
    np.testing.assert_allclose(invert(T), np.linalg.inv(T), atol=1e-14)


def test_orthonormalize_projects_onto_so3():
    R = _Rz(0.4) + 1e-3 * np.arange(9).reshape(3, 3)
    T = orthonormalize(make_T(R, [1.0, 2.0, 3.0]))
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-15)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    assert T[3].tolist() == [0.0, 0.0, 0.0, 1.0] and T[:3, 3].tolist() == [1.0, 2.0, 3.0]


def _unpack(keys: np.ndarray) -> np.ndarray:
    mask = (1 << VOXEL_KEY_BITS) - 1
    return np.stack([(keys >> (2 * VOXEL_KEY_BITS)) & mask, (keys >> VOXEL_KEY_BITS) & mask, keys & mask],
                    axis=1) - VOXEL_KEY_OFFSET


def test_voxel_keys_of_boundary_points():
    p = np.array([[0.0, -0.0, 0.1], [-1e-12, 0.0999999, -0.1], [0.25, -0.25, 1.0]])
    np.testing.assert_array_equal(_unpack(voxel_keys(p, 0.1)), [[0, 0, 1], [-1, 0, -1], [2, -3, 10]])
    big = np.array([[-(2.0 ** 20) + 0.5, 2.0 ** 20 - 0.5, 0.0]])  # the extremes that still pack
    np.testing.assert_array_equal(_unpack(voxel_keys(big, 1.0)), [[-(2 ** 20), 2 ** 20 - 1, 0]])
    # the two formulas disagree within rounding of a boundary: 0.3 / 0.1 = 2.9999999999999996 but
    # 0.3 * (1 / 0.1) = 0.3 * 10.0 = 3.0; each caller keeps the one its outputs were made with
    x = np.array([[0.3, 0.0, 0.0]])
    assert _unpack(voxel_keys(x, 0.1))[0, 0] == 2
    assert _unpack(voxel_keys(x, 0.1, by_reciprocal=True))[0, 0] == 3


def test_box_iou_of_known_boxes():
    a = np.array([[0.0, 0.0, 2.0, 2.0]])
    b = np.array([[1.0, 1.0, 3.0, 3.0], [0.0, 0.0, 2.0, 2.0], [5.0, 5.0, 6.0, 6.0], [0.0, 0.0, 1.0, 2.0]])
    expect = [[1.0 / 7.0, 1.0, 0.0, 0.5]]  # no +1 pixel: areas are (x2 - x1) * (y2 - y1)
    for empty in ("zero", "nan", "trackeval"):
        np.testing.assert_allclose(box_iou(a, b, empty=empty), expect, rtol=1e-15)
    assert box_iou(np.zeros((0, 4)), b).shape == (0, 4)
    point = np.array([[1.0, 1.0, 1.0, 1.0]])  # an empty box: what each convention makes of 0 / 0
    assert box_iou(point, point, empty="zero")[0, 0] == 0.0
    assert np.isnan(box_iou(point, point, empty="nan")[0, 0])
    assert box_iou(point, point, empty="trackeval")[0, 0] == 0.0
    with pytest.raises(ValueError):
        box_iou(a, b, empty="plus_one")
