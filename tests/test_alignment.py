"""Stable features and global registration of two sessions (Sec. III-D)."""

from __future__ import annotations

import numpy as np
import pytest

from fruittrack.alignment import GlobalRegistrationResult, global_register, stable_mask, stable_points
from fruittrack.errors import AlignmentError
from fruittrack.geometry import make_T
from fruittrack.odometry import rotation_angle


def _sample(meshes, rng, per_m2: float = 4000.0) -> np.ndarray:
    """Points uniformly on the surface of Open3D triangle meshes (numpy sampling: deterministic)."""
    pts = []
    for m in meshes:
        v = np.asarray(m.vertices)
        t = np.asarray(m.triangles)
        a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        n = rng.poisson(area * per_m2)
        tri = np.repeat(np.arange(len(t)), n)
        r1, r2 = rng.random(len(tri)), rng.random(len(tri))
        s = np.sqrt(r1)
        pts.append(a[tri] * (1 - s)[:, None] + b[tri] * (s * (1 - r2))[:, None] + c[tri] * (s * r2)[:, None])
    return np.vstack(pts)


def _clutter(seed: int, periodic: bool = False):
    """A 3 m x 1.5 m patch of floor with boxes, spheres and cylinders; ``periodic`` repeats one 0.5 m cell."""
    import open3d as o3d

    T = o3d.geometry.TriangleMesh
    rng = np.random.default_rng(seed)
    floor = T.create_box(3.0, 1.5, 0.01)
    floor.translate([0, 0, -0.01])
    meshes = [floor]
    cell = None
    for x0 in np.arange(0.0, 3.0, 0.5):
        if periodic and cell is not None:
            for m in cell:
                meshes.append(o3d.geometry.TriangleMesh(m).translate([x0, 0, 0]))
            continue
        objs = []
        for _ in range(4):
            kind = rng.integers(3)
            if kind == 0:
                m = T.create_box(*rng.uniform(0.05, 0.3, 3))
                m.rotate(o3d.geometry.get_rotation_matrix_from_xyz([0, 0, rng.uniform(0, np.pi)]))
            elif kind == 1:
                m = T.create_sphere(rng.uniform(0.04, 0.12), resolution=16)
                m.translate([0, 0, 0.1])
            else:
                m = T.create_cylinder(rng.uniform(0.02, 0.06), rng.uniform(0.2, 0.8), resolution=16)
                m.translate([0, 0, 0.4])
            m.translate([x0 + rng.uniform(0.05, 0.45), rng.uniform(0.1, 1.4), 0])
            objs.append(m)
        meshes += objs
        cell = [o3d.geometry.TriangleMesh(m).translate([-x0, 0, 0]) for m in objs] if x0 == 0.0 else cell
    return meshes


def _pair(seed: int, T: np.ndarray, periodic: bool = False, noise: float = 0.002):
    """target: x in [0.7, 3] m of the patch; source: an independent sampling of x in [0, 2] m (partial overlap),
    moved by T, with noise.

    Returns (source, target); the true T_target_from_source is inv(T).
    """
    meshes = _clutter(seed, periodic)
    rng = np.random.default_rng(seed + 100)
    target = _sample(meshes, rng)
    source = _sample(meshes, rng)
    target = target[target[:, 0] > 0.7]
    source = source[source[:, 0] < 2.0]
    source = source @ T[:3, :3].T + T[:3, 3] + rng.normal(0.0, noise, source.shape)
    return source, target


def _motion() -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
    t = np.array([0.3, -0.35, 0.1])
    t *= 0.5 / np.linalg.norm(t)
    return make_T(Rotation.from_rotvec(np.radians(10.0) * axis).as_matrix(), t)


def test_stable_band_is_inclusive():
    pts = np.array([[0, 0, -0.01], [0, 0, 0.0], [0, 0, 0.6], [0, 0, 1.2], [0, 0, 1.21]])
    assert stable_mask(pts).tolist() == [False, True, True, True, False]
    assert len(stable_points(pts, up_axis=2, min_m=0.5, max_m=2.0)) == 3
    assert stable_mask(pts[:, [2, 0, 1]], up_axis=0).tolist() == [False, True, True, True, False]


def test_recovers_half_a_metre_and_ten_degrees():
    T = _motion()
    source, target = _pair(0, T)
    res = global_register(source, target, voxel_size_m=0.02, max_iterations=20000, seed=0)
    assert isinstance(res, GlobalRegistrationResult) and res.ok
    E = res.T_target_from_source @ T  # identity when exact
    assert np.linalg.norm(E[:3, 3]) < 0.02
    assert np.degrees(rotation_angle(E[:3, :3])) < 1.0
    assert 0.5 < res.fitness < 0.8  # the overlap: x in [0.7, 2] of the source's [0, 2]
    assert res.structure_fitness > 0.5 and res.rmse_m < 0.02 and res.n_correspondences > 100
    assert res.feature_support >= 6 and res.ambiguity < 0.8


def test_is_deterministic():
    source, target = _pair(0, _motion())
    a = global_register(source, target, voxel_size_m=0.02, max_iterations=20000, seed=0)
    b = global_register(source, target, voxel_size_m=0.02, max_iterations=20000, seed=0)
    assert np.array_equal(a.T_target_from_source, b.T_target_from_source)
    assert a.fitness == b.fitness and a.rmse_m == b.rmse_m


def test_unrelated_cloud_is_refused():
    """Another patch of clutter on the same kind of floor: the floor alone fits (fitness ~0.6), nothing off it does,
    and only 0-1 feature matches agree with the best transform."""
    _, target = _pair(0, np.eye(4))
    other, _ = _pair(7, _motion())
    with pytest.raises(AlignmentError, match="refused|no consistent"):
        global_register(other, target, voxel_size_m=0.02, max_iterations=20000, seed=0)
    with pytest.raises(AlignmentError, match="refused|no consistent"):  # without the floor as well
        global_register(other[other[:, 2] > 0.02], target[target[:, 2] > 0.02], voxel_size_m=0.02,
                        max_iterations=20000, seed=0)


def test_repetitive_scene_is_refused_as_ambiguous():
    """Identical 0.5 m cells (a crop row): shifting by one cell fits as well as the truth."""
    source, target = _pair(3, _motion(), periodic=True)
    with pytest.raises(AlignmentError, match="ambiguous"):
        global_register(source, target, voxel_size_m=0.02, max_iterations=20000, seed=0)


def test_too_few_points_are_refused():
    with pytest.raises(AlignmentError, match="too few points"):
        global_register(np.zeros((10, 3)), np.random.default_rng(0).random((5000, 3)), voxel_size_m=0.02)
