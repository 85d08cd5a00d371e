"""End-to-end ``fruittrack associate`` (issue: associate REF CUR)."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest

from fruittrack.alignment import stable_mask
from fruittrack.cli import main
from fruittrack.config import load_config
from fruittrack.outputs import read_map_output
from fruittrack.pipeline import run_associate, run_map

from conftest import needs_shared
from helpers import DATA, NO_MOT, ate_in_reference_frame, association_scores, id_votes, majority

pytestmark = pytest.mark.slow  # every test here maps and associates simulated or real sessions


@pytest.fixture(scope="module")
def ref_map(sim_pair_map):
    return sim_pair_map  # run_map(sim_pair[0], load_config()), shared with test_map_pipeline


@pytest.fixture(scope="module")
def associated(sim_pair, ref_map, tmp_path_factory):
    out = tmp_path_factory.mktemp("cur") / "assoc1"
    res = run_associate(ref_map, sim_pair[1], out, load_config())
    return out, res


@pytest.fixture(scope="module")
def easy_pair(tmp_path_factory):
    """A 4 m row in the easy regime: enough fruits that one error is not 6 %. Driven at 6 frames/s (121 frames per
    session, 3.3 cm per frame; the scene family draws 6-30 frames/s) instead of 15 (301 frames): the same row and
    fruits, each seen in fewer frames, under the same bounds."""
    from fruittrack.simulation import simulate

    root = tmp_path_factory.mktemp("easy")
    sessions = simulate(root / "sim", load_config(None, ["simulation.row_length_m=4.0", "simulation.fps=6", NO_MOT]),
                        sessions=2, seed=0, frames=None, regime="easy", contact_sheet=False, overwrite=False,
                        progress=None)
    run_map(sessions[0], root / "ref", load_config())
    run_associate(root / "ref", sessions[1], root / "cur", load_config())
    return sessions, root / "ref", root / "cur"


def test_easy_regime_masks_precision_recall(easy_pair):
    sessions, ref, cur = easy_pair
    s = association_scores(sessions[0], ref, sessions[1], cur)
    assert s["both"] >= 20
    # at most one fruit lost: the adaptive gate cuts a true pair that moved far more than the rest of its row
    # (a new id rather than a wrong one); no wrong id
    assert s["correct"] >= s["both"] - 1 and s["precision"] >= 0.97, s
    assert s["new_gt"] >= 2 and s["new_gt_given_new_ids"] == s["new_gt"], s


def test_associations_csv_statuses(easy_pair):
    sim_pair, ref_map, out = easy_pair
    rows = list(csv.DictReader(open(out / "associations.csv")))
    assert list(rows[0].keys()) == ["id", "status", "ref_x", "ref_y", "ref_z", "cur_x", "cur_y", "cur_z",
                                    "displacement_m"]
    status = {int(r["id"]): r["status"] for r in rows}
    ref_votes, _ = id_votes(sim_pair[0], ref_map)
    ref_ids = majority(ref_votes)
    gt_cur = {int(r["id"]): r["status"] for r in csv.DictReader(open(sim_pair[1] / "gt_fruits.csv"))}
    harvested = [g for g, s in gt_cur.items() if s == "harvested" and g in ref_ids]
    assert harvested, "the fixture should harvest at least one mapped fruit"
    # a harvested fruit's id can still go to a barely seen neighbour inside the wide gate (known weakness)
    missing = [g for g in harvested if status.get(ref_ids[g]) == "missing"]
    assert len(missing) >= 0.75 * len(harvested), (missing, harvested)
    ref_fruit_ids = set(read_map_output(ref_map).fruits.ids.tolist())
    for fid, s in status.items():
        assert (s == "new") == (fid not in ref_fruit_ids)
    assert (out / "T_ref_from_cur.txt").is_file() and (out / "association.png").is_file()


def test_trajectory_in_reference_frame(sim_pair, ref_map, associated):
    out, _ = associated
    assert ate_in_reference_frame(sim_pair[0], sim_pair[1], out) < 0.02


def test_reference_far_points_anchor_the_later_session(sim_pair, ref_map, associated, tmp_path):
    """The current session registers against the reference's static points: its stable band without the fruits,
    and the far structure (floor, pipes, next row). A reference without far points (older outputs) makes the
    current session register within the fruit gate only."""
    out, res = associated
    ref = read_map_output(ref_map)
    info = res.extra["alignment"]["static_points"]
    assert info["far"] > 1000 and info["near"] > 1000
    a = load_config().alignment
    band = stable_mask(ref.points, a.up_axis, a.stable_min_m, a.stable_max_m)
    assert info["near"] == int((band & (ref.labels == 0)).sum()) < int(band.sum())  # no fruit point among them
    old = tmp_path / "ref_without_far"
    shutil.copytree(ref_map, old)
    data = dict(np.load(old / "map.npz"))
    del data["far_points"]
    np.savez_compressed(old / "map.npz", **data)
    res2 = run_associate(old, sim_pair[1], tmp_path / "a", load_config())
    assert res2.extra["alignment"]["static_points"]["far"] == 0
    assert ate_in_reference_frame(sim_pair[0], sim_pair[1], tmp_path / "a") < 0.03


@needs_shared(DATA / "tum_fr1_xyz")
def test_unrelated_sequence_is_refused(ref_map, tmp_path, capsys):
    out = tmp_path / "nope"
    code = main(["-q", "associate", str(ref_map), str(DATA / "tum_fr1_xyz"), "--out", str(out),
                 "--global-registration", "--segmenter", "color", "--set", "dataset.max_frames=5"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and err.count("\n") == 0 and "Traceback" not in err, err
    assert not out.exists()


@needs_shared(DATA / "grap_orchard")
def test_real_orchard_hour_later_keeps_all_ids(tmp_path):
    sets = ["dataset.depth_min_m=0.3", "dataset.depth_max_m=3.0",
            # camera frame = base frame here (y down): every point is a stable feature of the static scene
            "alignment.stable_min_m=-100", "alignment.stable_max_m=100"]
    ref, cur = tmp_path / "ref", tmp_path / "cur"
    run_map(DATA / "grap_orchard" / "t121804", ref, load_config(None, sets))
    run_associate(ref, DATA / "grap_orchard" / "t123505", cur, load_config(None, sets))
    ref_ids = majority(id_votes(DATA / "grap_orchard" / "t121804", ref, 0.3, 3.0)[0])
    cur_ids = majority(id_votes(DATA / "grap_orchard" / "t123505", cur, 0.3, 3.0)[0])
    assert len(ref_ids) == 28 and len(cur_ids) == 28
    assert all(cur_ids[g] == ref_ids[g] for g in ref_ids)


def test_bootstrap_views_see_through_a_plant_spacing_alias(sim_pair, ref_map):
    """The depth views the bootstrap keeps (pipeline.bootstrap_submaps) agree with the reference where the later
    session really is, and see through the reference under a shift of one plant spacing along the row (the alias
    of a repeating row, registration.free_space_evidence): their poses, camera model and stride are right."""
    from fruittrack import pipeline
    from fruittrack.geometry import invert, make_T
    from fruittrack.io import Sequence
    from fruittrack.registration import free_space_consistency

    from helpers import gt_T

    cfg = load_config()
    ref = read_map_output(ref_map)
    seq = pipeline._open_sequence(sim_pair[1], cfg)
    _, _, n_frames, _, views = next(pipeline.bootstrap_submaps(seq, cfg, False))
    anchors_world, _, _ = pipeline.static_anchors(ref, cfg)
    T_ref_world_from_cur_world = invert(gt_T(sim_pair[0])) @ gt_T(sim_pair[1])
    T_true = T_ref_world_from_cur_world @ Sequence(sim_pair[1]).gt_poses[0]  # odometry frame = frame 0
    along_row = invert(gt_T(sim_pair[0]))[:3, 0]  # the scene's x axis in the reference world
    tol = 1.5 * pipeline.anchor_voxel_sizes_m(cfg, False)[-1]
    c_true, n_true = free_space_consistency(views, anchors_world, T_true, tol)
    spacing = cfg.simulation.plant_spacing_m
    c_alias = [free_space_consistency(views, anchors_world, make_T(None, k * spacing * along_row) @ T_true, tol)[0]
               for k in (-1, 1)]
    assert len(views.T_odom_from_cam) >= 10 and n_true > 10000, (len(views.T_odom_from_cam), n_frames, n_true)
    assert c_true > 0.65 and max(c_alias) < c_true - 0.1, (c_true, c_alias)  # measured 0.74 against 0.53-0.56
