"""Per-fruit size (fruittrack.fruit_size, issue 16): the sphere fit on caps of known radius, its refusals, the hue,
the fruits.csv columns, ``--export-fruits``, and diameters against truth on simulated and real data."""

from __future__ import annotations

import numpy as np
import pytest

from fruittrack.fruit_size import (QUALITY_FEW_POINTS, QUALITY_OK, QUALITY_PARTIAL, center_behind_surface,
                                   circular_mean_hue_deg, fit_sphere_algebraic, fit_sphere_robust, hue_deg_of_rgb,
                                   measure_fruit, sphere_volume_m3)
from fruittrack.config import MeasurementConfig
from fruittrack.outputs import FruitTable, read_fruits_csv, read_labelled_ply, read_map_output

from conftest import DATA, needs_shared

CENTER = np.array([0.3, -0.2, 1.2])  # a fruit 1.2 m in front of a camera at the origin looking along +z
CAMERA = np.zeros((1, 3))
M = MeasurementConfig()  # the defaults


def cap(radius_m: float, half_angle_deg: float, n: int, noise_m: float, seed: int = 0) -> np.ndarray:
    """Points on the part of a sphere within ``half_angle_deg`` of the direction towards the camera, with
    Gaussian noise along the radius."""
    rng = np.random.default_rng(seed)
    toward = (CAMERA[0] - CENTER) / np.linalg.norm(CAMERA[0] - CENTER)
    share = (1 - np.cos(np.radians(half_angle_deg))) / 2  # of the sphere's area
    d = rng.normal(size=(int(3 * n / share) + 100, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    d = d[d @ toward >= np.cos(np.radians(half_angle_deg))][:n]
    assert len(d) == n
    return CENTER + d * (radius_m + rng.normal(0, noise_m, n))[:, None]


@pytest.mark.parametrize("half_angle_deg", [180, 90, 60])
def test_sphere_fit_recovers_the_radius_of_noisy_caps(half_angle_deg):
    # 4 cm radius, 1 mm noise (an RGB-D camera's at under a metre), a few hundred points
    pts = cap(0.04, half_angle_deg, 300, 0.001)
    fit = fit_sphere_robust(pts, M.huber_k, M.max_iterations)
    assert abs(fit.radius_m - 0.04) < 0.002, fit.radius_m
    assert np.linalg.norm(fit.center - CENTER) < 0.004
    assert fit.radius_std_m < 0.05 * fit.radius_m  # the cap constrains it: quality ok
    size = measure_fruit(pts, CAMERA, 0.05, M)
    assert size.quality == QUALITY_OK and abs(size.diameter_m - 0.08) < 0.004


def test_robust_fit_sets_stray_points_aside():
    pts = cap(0.04, 60, 200, 0.0005, seed=1)
    # a leaf 2 cm in front of the fruit carries its label on 15 % of the points
    stray = pts[:30] + np.array([0.0, 0.0, -0.02])
    noisy = np.vstack([pts[30:], stray])
    robust = fit_sphere_robust(noisy, M.huber_k, M.max_iterations)
    assert abs(robust.radius_m - 0.04) < 0.003, robust.radius_m
    _, r_lsq = fit_sphere_algebraic(noisy)
    assert abs(r_lsq - 0.04) > abs(robust.radius_m - 0.04)  # least squares alone is pulled away


def test_small_or_flat_caps_are_flagged_and_keep_the_fallback():
    few = cap(0.04, 60, 8, 0.001)
    assert measure_fruit(few, CAMERA, 0.07, M) == measure_fruit(few, CAMERA, 0.07, M)
    s = measure_fruit(few, CAMERA, 0.07, M)
    assert (s.quality, s.diameter_m, s.fit) == (QUALITY_FEW_POINTS, 0.07, None)
    # 20 degree caps with 2 mm noise: their sagitta (2.4 mm) is the noise's, the radius is hardly constrained
    for seed in range(3):
        flat = measure_fruit(cap(0.04, 20, 200, 0.002, seed), CAMERA, 0.07, M)
        assert flat.quality == QUALITY_PARTIAL and flat.diameter_m == 0.07 and flat.fit is not None
    # coplanar points (a leaf labelled as the fruit): no sphere
    rng = np.random.default_rng(2)
    plane = np.column_stack([rng.uniform(0, 0.05, (50, 2)), np.full(50, 1.0)])
    with pytest.raises(ValueError, match="coplanar"):
        fit_sphere_algebraic(plane)
    assert measure_fruit(plane, CAMERA, 0.07, M).quality == QUALITY_PARTIAL


def test_min_points_below_a_determined_fit_is_a_config_error():
    from fruittrack.config import load_config
    from fruittrack.errors import ConfigError

    assert load_config(None, ["measurement.min_points=5"]).measurement.min_points == 5
    with pytest.raises(ConfigError, match="min_points"):
        load_config(None, ["measurement.min_points=4"])


def test_center_must_lie_behind_the_surface_seen():
    pts = cap(0.04, 60, 200, 0.0005)
    fit = fit_sphere_robust(pts, M.huber_k, M.max_iterations)
    assert center_behind_surface(fit, pts, CAMERA)
    # the same cap "seen" from behind the fruit: a concave surface to that camera, refused
    behind = (2 * CENTER)[None]
    assert not center_behind_surface(fit, pts, behind)
    assert measure_fruit(pts, behind, 0.07, M).quality == QUALITY_PARTIAL


def test_volume_and_circular_hue():
    assert sphere_volume_m3(0.1) == pytest.approx(np.pi / 6 * 1e-3)
    assert np.isnan(sphere_volume_m3(np.nan))
    # red on both sides of the hue wrap: the circular mean is red (about 0), not cyan (180)
    reds = np.array([[255, 0, 8], [255, 8, 0], [255, 0, 16], [255, 16, 0]], np.uint8)
    assert abs(circular_mean_hue_deg(reds)) < 1.0
    assert hue_deg_of_rgb(np.array([[0, 255, 0]]))[0] == pytest.approx(120.0)
    assert np.isnan(circular_mean_hue_deg(np.full((5, 3), 128, np.uint8)))  # greys carry no hue


def test_fruits_csv_round_trip_and_old_files(tmp_path):
    t = FruitTable(np.array([3, 7]), np.array([[0.1, 0.2, 0.3], [1.0, 2.0, 3.0]]), np.array([12, 4]),
                   np.array([0, 5]), np.array([20, 9]), np.array([0.081234, 0.05]), None,
                   volume_m3=sphere_volume_m3(np.array([0.081234, 0.05])), n_views=np.array([12, 4]),
                   quality=np.array([QUALITY_OK, QUALITY_FEW_POINTS]), hue_mean_deg=np.array([-12.5, 101.25]))
    path = tmp_path / "fruits.csv"
    path.write_text(t.to_csv())
    assert path.read_text().splitlines()[0] == ("id,x,y,z,n_observations,first_frame,last_frame,diameter_m,"
                                                "volume_m3,n_views,quality,hue_deg")
    back = read_fruits_csv(path)
    np.testing.assert_array_equal(back.ids, t.ids)
    np.testing.assert_allclose(back.diameter_m, t.diameter_m, atol=1e-6)
    np.testing.assert_allclose(back.volume_m3, t.volume_m3, rtol=1e-6)
    np.testing.assert_array_equal(back.n_views, t.n_views)
    assert back.quality.tolist() == ["ok", "few_points"]
    np.testing.assert_allclose(back.hue_mean_deg, t.hue_mean_deg, atol=1e-3)
    assert back.to_csv() == path.read_text()
    # a fruits.csv of an older version (no measurement columns) still reads, without them
    old = tmp_path / "old.csv"
    old.write_text("id,x,y,z,n_observations,first_frame,last_frame,diameter_m\n3,0.1,0.2,0.3,12,0,20,0.08\n")
    o = read_fruits_csv(old)
    assert o.quality is None and o.volume_m3 is None and o.diameter_m.tolist() == [0.08]
    bad = tmp_path / "bad.csv"
    bad.write_text(path.read_text().replace(",ok,", ",great,"))
    from fruittrack.errors import InputError

    with pytest.raises(InputError, match="bad.csv: quality 'great'; expected one of ok, partial, few_points"):
        read_fruits_csv(bad)


def test_simulated_map_diameters_against_truth(sim_pair, sim_pair_map):
    """The default map of the small simulated row: diameters within 10 % (median) of the simulator's truth for
    fruits seen in >= 10 frames, most of them from the sphere fit; no per-fruit PLYs without the flag."""
    from fruittrack.evaluation.size import size_errors

    e = size_errors(sim_pair[0], sim_pair_map)
    seen = e.n_views >= 10
    assert seen.sum() >= 5
    assert np.median(e.relative_error[seen]) < 0.10, e.relative_error[seen]
    assert (e.quality[seen] == QUALITY_OK).mean() >= 0.5
    assert not (sim_pair_map / "fruits").exists()


def test_export_fruits_writes_each_fruits_points(sim_pair, tmp_path):
    from fruittrack.cli import main

    out = tmp_path / "exported"
    assert main(["-q", "map", str(sim_pair[0]), "--out", str(out), "--export-fruits",
                 "--set", "dataset.max_frames=12"]) == 0
    m = read_map_output(out)
    assert len(m.fruits) and sorted(p.name for p in (out / "fruits").iterdir()) == sorted(
        f"{i}.ply" for i in m.fruits.ids.tolist())
    for fid in m.fruits.ids.tolist():
        pts, cols, labels = read_labelled_ply(out / "fruits" / f"{fid}.ply")
        own = m.labels == fid
        np.testing.assert_allclose(pts, m.points[own], atol=1e-6)
        np.testing.assert_array_equal(cols, m.colors[own])
        assert (labels == fid).all()
    from fruittrack.config import load_config

    assert load_config(out / "config.yaml").measurement.export_fruits


ORCHARD = DATA / "grap_orchard"
BALLS = {18: 0.060, 19: 0.120}  # labels.yaml: reference spheres (tennis balls), mm


@needs_shared(ORCHARD)
@pytest.mark.parametrize("hour", ["t121804", "t123505"])
def test_real_orchard_reference_balls_within_10_percent(hour, tmp_path):
    """The two tennis balls of the real orchard frame (one frame: a static vehicle, so one view per fruit), GT
    masks, the fruit gate widened to the trees' 1-2 m: both diameters within 10 %."""
    from fruittrack.config import load_config
    from fruittrack.pipeline import run_map

    from helpers import id_votes

    seq = ORCHARD / hour
    cfg = load_config(None, ["dataset.depth_min_m=0.3", "dataset.depth_max_m=3.0", "segmentation.method=masks"])
    run_map(seq, tmp_path / "orchard", cfg)
    fruits = read_map_output(tmp_path / "orchard").fruits
    votes, _ = id_votes(seq, tmp_path / "orchard", 0.3, 3.0)
    diam = dict(zip(fruits.ids.tolist(), fruits.diameter_m))
    assert (fruits.n_views == 1).all()
    for gid, truth in BALLS.items():
        d = diam[votes[gid].most_common(1)[0][0]]
        assert abs(d - truth) < 0.10 * truth, (gid, d)
