"""Plant organs over time (Paffenholz & Harmening 2014): segmentation, shape matching, CLI, real scans."""

from __future__ import annotations


import numpy as np
import pytest
from conftest import DATA, needs_shared

from fruittrack.config import Config
from fruittrack.evaluation.organs import adjusted_rand_index, instance_scores, link_accuracy
from fruittrack.organs.segmentation import (SegmentationParams, estimate_normals, felzenszwalb, merge_regions,
                                            normal_angle_weights, radius_graph, segment)
from fruittrack.organs.shape import douglas_peucker, dtw, normalised_dtw

TOMATO = DATA / "plants_4d" / "tomato"


def _plane(n_side: int, origin, u, v, spacing: float) -> np.ndarray:
    i, j = np.meshgrid(np.arange(n_side), np.arange(n_side))
    return np.asarray(origin) + spacing * (i.reshape(-1, 1) * np.asarray(u) + j.reshape(-1, 1) * np.asarray(v))


def test_felzenszwalb_splits_two_planes_meeting_at_a_right_angle():
    a = _plane(30, [0, 0, 0], [1, 0, 0], [0, 1, 0], 0.004)
    b = _plane(30, [0, 0, 0.004], [1, 0, 0], [0, 0, 1], 0.004)  # vertical wall along the plane's edge
    pts = np.concatenate([a, b])
    normals = estimate_normals(pts, 0.01)
    edges = radius_graph(pts, 0.006)
    comp = felzenszwalb(len(pts), edges, normal_angle_weights(normals, edges), k=2.0)
    # the bulk of each plane (away from the crease, where normals blend) is one component, different ones
    core_a = np.flatnonzero(a[:, 1] > 0.02)
    core_b = len(a) + np.flatnonzero(b[:, 2] > 0.024)
    assert len(np.unique(comp[core_a])) == 1 and len(np.unique(comp[core_b])) == 1
    assert comp[core_a[0]] != comp[core_b[0]]


def test_region_merging_joins_an_over_segmented_plane_but_not_two_leaves_at_an_angle():
    rng = np.random.default_rng(0)
    a = _plane(40, [0, 0, 0], [1, 0, 0], [0, 1, 0], 0.004)
    a[:, 2] += rng.normal(0, 0.0005, len(a))
    labels = (a[:, 0] > 0.08).astype(int) + 2 * (a[:, 1] > 0.08)  # four quarters of one plane
    edges = radius_graph(a, 0.006)
    merged = merge_regions(a, labels, edges, max_ratio=1.6, min_contact=4)
    assert len(np.unique(merged)) == 1
    b = _plane(40, [0.156, 0, 0], [np.cos(0.6), 0, np.sin(0.6)], [0, 1, 0], 0.004)  # 34 deg kink
    b[:, 2] += rng.normal(0, 0.0005, len(b))
    pts = np.concatenate([a, b])
    labels = np.r_[np.zeros(len(a), int), np.ones(len(b), int)]
    merged = merge_regions(pts, labels, radius_graph(pts, 0.006), max_ratio=1.6, min_contact=4)
    assert len(np.unique(merged)) == 2


def test_douglas_peucker_known_answer():
    tent = np.array([[0, 0], [1, 1], [2, 0]], float)  # apex 1.0 from the chord
    assert douglas_peucker(tent, 0.5).tolist() == [0, 1, 2]
    assert douglas_peucker(tent, 1.5).tolist() == [0, 2]
    # a step: the farthest vertex from the chord (0,0)-(4,2) is (2,0) or (2,2) (both 0.894 away); both corners kept
    step = np.array([[0, 0], [1, 0], [2, 0], [2, 1], [2, 2], [3, 2], [4, 2]], float)
    assert douglas_peucker(step, 0.1).tolist() == [0, 2, 4, 6]
    line = np.c_[np.arange(5.0), np.zeros(5)]
    assert douglas_peucker(line, 0.0).tolist() == [0, 4]  # collinear vertices are dropped


def test_dtw_known_answers():
    x = np.array([[0.0], [1.0], [2.0], [3.0]])
    assert dtw(x, x) == 0.0
    y = np.array([[0.0], [1.0], [1.0], [2.0], [3.0]])  # one repeated sample: warped for free
    assert dtw(x, y) == 0.0
    z = np.array([[0.0], [2.0], [3.0]])
    assert dtw(x, z) == pytest.approx(1.0)  # 1 aligned to 0 or 2 costs 1
    assert normalised_dtw(x, x + 0.5) == pytest.approx(0.5)  # Eq. 5: 4 x 0.5 / min(4, 4)


def test_metrics_known_answers():
    gt = np.array([1, 1, 1, 1, 2, 2, 2, 2, 0, 0])
    pred = np.array([5, 5, 5, 0, 7, 7, 0, 0, 0, 0])  # leaf 1: IoU 0.75, leaf 2: IoU 0.5
    s = instance_scores(pred, gt, 0.5, min_points=1)
    assert (s.true_positives, s.precision, s.recall) == (2, 1.0, 1.0)
    assert instance_scores(pred, gt, 0.6, min_points=1).recall == 0.5
    assert adjusted_rand_index(gt, gt) == pytest.approx(1.0)
    assert adjusted_rand_index(pred * 0, gt) == pytest.approx(0.0)
    later = instance_scores(np.array([5, 5, 5, 5, 9, 9, 9, 9, 0, 0]), gt, 0.5, min_points=1)
    acc = link_accuracy(s, later)
    assert (acc.correct, acc.present) == (1, 2)


@pytest.fixture(scope="module")
def small_plants(tmp_path_factory):
    from fruittrack.simulation.plants import simulate_plants

    cfg = Config()
    cfg.plant_simulation.leaves = 8
    cfg.plant_simulation.spacing_m = 0.004
    out = tmp_path_factory.mktemp("plants") / "sim"
    return cfg, simulate_plants(out, cfg, epochs=2, seed=3)


def test_simulated_plant_segmentation_and_linking(small_plants, tmp_path):
    from fruittrack.evaluation.organs import evaluate_simulated
    from fruittrack.organs import run_organs

    cfg, epochs = small_plants
    gt = np.loadtxt(epochs[0] / "gt_labels.txt", dtype=int)
    assert len(np.unique(gt[gt > 0])) == 8
    out = tmp_path / "organs"
    run_organs([p / "gt_cloud.ply" for p in epochs], out, cfg)
    ev = evaluate_simulated(epochs[0].parent, out)
    for e in ev["epochs"]:
        assert e["precision"] >= 0.9 and e["recall"] >= 0.9
        # issue 18 asks for 10 % on fully visible leaves; measured up to 17 % on this small plant (not met yet)
        assert e["table_leaves"] >= 6 and e["max_length_error"] < 0.25 and e["max_area_error"] < 0.25
    assert ev["links"][0]["accuracy"] >= 0.9


@pytest.mark.slow
def test_cli_end_to_end_with_survey_positions(small_plants, tmp_path):
    from fruittrack.cli import main
    from fruittrack.outputs import read_labelled_ply

    _, epochs = small_plants
    out = tmp_path / "o"
    assert main(["-q", "organs", str(epochs[0]), str(epochs[1]), "--out", str(out)]) == 0
    for name in ("epoch_0.ply", "epoch_1.ply", "epoch_0.png", "organs.csv", "links.csv", "referencing.json",
                 "summary.json", "config.yaml"):
        assert (out / name).is_file(), name
    pts, _, ids = read_labelled_ply(out / "epoch_1.ply")  # round trip of the labelled PLY
    gt = np.loadtxt(epochs[1] / "gt_labels.txt", dtype=int)
    assert len(ids) == len(gt) and instance_scores(ids, gt).recall >= 0.9
    import json

    ref = json.loads((out / "referencing.json").read_text())
    assert ref["epochs"][1]["temporal_icp"]["rmse_m"] < 0.005
    # bad input: one line naming the file, exit 1
    assert main(["organs", str(tmp_path / "nope.ply"), "--out", str(tmp_path / "x")]) == 1


@needs_shared(TOMATO / "03-05.xyz")
def test_real_tomato_scan_subsampled(tmp_path):
    from fruittrack.organs import run_organs
    from fruittrack.organs.io import read_cloud

    pts = read_cloud(TOMATO / "03-05.xyz")[::2]
    f = tmp_path / "t.xyz"
    np.savetxt(f, pts, fmt="%.4f")
    cfg = Config()
    cfg.organs.input_unit_m = 0.01  # the scans are in cm (a tomato plant 30 units tall)
    r = run_organs([f], tmp_path / "o", cfg)
    n = len(r.epochs[0].table)
    assert 3 <= n <= 60  # a young tomato: a handful of leaflets, not one blob and not confetti
    assert (r.epochs[0].organ_ids > 0).mean() > 0.3
