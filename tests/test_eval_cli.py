"""``fruittrack eval`` end to end on hand-built GT and prediction folders of two sessions.

Scene: fruits 1, 2, 3 in the reference session; in the current one fruit 3 is harvested and fruit 4 is new.
Reference run: ids 10, 20, 30, always right, plus one false positive. Current (associate) run: fruit 1 keeps 10
(11 in the last frame: an intra switch), fruit 2 gets a new id 25, fruit 4 is 40 (missed once), one false positive.
The runs' world frame is their first pose; the GT world is elsewhere.
"""

import json

import numpy as np
import pytest

from fruittrack.cli import main
from fruittrack.evaluation import run_eval
from fruittrack.config import Config
from fruittrack.errors import InputError
from fruittrack.geometry import invert, make_T, quat_xyzw_to_R, transform
from fruittrack.io import format_kitti_poses, write_label_png
from fruittrack.outputs import FruitTable, MapProducts, write_labelled_ply, write_map_products

H, W, F = 40, 80, 6
X = {1: 5, 2: 25, 3: 45, 4: 62}  # column of each fruit's 8x8 box
CENTRES = {k: np.array([0.2 * k, 0.6, 1.0]) for k in X}
T0 = make_T(quat_xyzw_to_R(np.array([0, 0, 0.38268343, 0.92387953])), [1.0, 2.0, 0.5])  # GT world of frame 0


def box(m, i, x):
    m[10:18, x:x + 8] = i


def gt_poses():
    return np.stack([T0 @ make_T(None, [0.05 * k, 0, 0]) for k in range(F)])


def sphere_points(c, rng, n=200, r=0.04):
    d = rng.normal(size=(n, 3))
    return c + r * d / np.linalg.norm(d, axis=1, keepdims=True)


def write_gt(root, fruits, status, S=None, rows=None):
    """S: gt_T_scene_from_world of the session (the GT world is then inv(S) of the common frame); rows: {id: row}
    for gt_visibility.csv."""
    rng = np.random.default_rng(0)
    world = np.eye(4) if S is None else invert(S)
    (root / "instances_masks").mkdir(parents=True)
    for f in range(F):
        m = np.zeros((H, W), np.int32)
        for k in fruits:
            box(m, k, X[k])
        write_label_png(root / "instances_masks" / f"{f:06d}.png", m)
    (root / "gt_poses.txt").write_text(format_kitti_poses(world[None] @ gt_poses()))
    if S is not None:
        (root / "gt_T_scene_from_world.txt").write_text("".join(" ".join(f"{v:.17g}" for v in r) + "\n" for r in S[:3]))
    if rows is not None:
        (root / "gt_visibility.csv").write_text("id,row,frames_visible,max_pixels\n" + "".join(
            f"{k},{r},1,1\n" for k, r in rows.items()))
    pts = np.concatenate([sphere_points(T0[:3, :3] @ CENTRES[k] + T0[:3, 3], rng) for k in fruits]
                         + [rng.uniform(-1, 3, (100, 3))])
    labels = np.concatenate([np.full(200, k) for k in fruits] + [np.zeros(100, int)])
    pts = transform(world, pts)
    write_labelled_ply(root / "gt_map.ply", pts, np.zeros((len(pts), 3), np.uint8), labels)
    (root / "gt_labels.txt").write_text("".join(f"{v}\n" for v in labels))
    (root / "gt_fruits.csv").write_text("id,x,y,z,diameter_m,color,status\n" + "".join(
        f"{k},0,0,0,0.08,red,{s}\n" for k, s in status.items()))


def write_pred(root, per_frame, map_ids, obs, associate=False):
    """per_frame: list over frames of {fruit: pred id}; map_ids: {pred id: fruit}; obs: {pred id: n_observations}."""
    rng = np.random.default_rng(1)
    (root / "masks").mkdir(parents=True)
    for f, ids in enumerate(per_frame):
        m = np.zeros((H, W), np.int32)
        for k, pid in ids.items():
            if k == "fp":
                m[30:36, 40:46] = pid
            else:
                box(m, pid, X[k])
        write_label_png(root / "masks" / f"{f:06d}.png", m)
    pred_from_gt = invert(T0)  # the run's world is its first pose
    pts = np.concatenate([transform(pred_from_gt, sphere_points(T0[:3, :3] @ CENTRES[k] + T0[:3, 3], rng))
                          for k in map_ids.values()])
    labels = np.concatenate([np.full(200, pid) for pid in map_ids])
    ids = np.array(sorted(obs))
    fruits = FruitTable(ids, np.zeros((len(ids), 3)), np.array([obs[i] for i in ids]), np.zeros(len(ids), int),
                        np.zeros(len(ids), int), np.full(len(ids), 0.08))
    poses = pred_from_gt[None] @ gt_poses()
    write_map_products(root, MapProducts(pts, np.zeros((len(pts), 3), np.uint8), labels, poses,
                                         [f"{f:06d}" for f in range(F)], fruits))
    (root / "summary.json").write_text(json.dumps({"frames": F, "fruits": len(ids), "seconds": 0.3, "fps": 20.0,
                                                   "stage_ms": {"segmentation": 10.0, "odometry": 30.0}}))
    if associate:
        (root / "associations.csv").write_text("id,status,ref_x,ref_y,ref_z,cur_x,cur_y,cur_z,displacement_m\n")


@pytest.fixture(autouse=True)
def _restore_logging():
    """The CLI installs a stderr handler on the 'fruittrack' logger; drop it so later tests do not log into a
    stream pytest has closed."""
    import logging

    logger = logging.getLogger("fruittrack")
    saved = (list(logger.handlers), logger.level, logger.propagate)
    yield
    logger.handlers[:], logger.level, logger.propagate = saved


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    base = tmp_path_factory.mktemp("eval")
    write_gt(base / "gt_ref", [1, 2, 3], {1: "present", 2: "present", 3: "present"})
    write_gt(base / "gt_cur", [1, 2, 4], {1: "present", 2: "present", 3: "harvested", 4: "new"})
    ref_frames = [{1: 10, 2: 20, 3: 30} for _ in range(F)]
    ref_frames[2]["fp"] = 90
    write_pred(base / "pred_ref", ref_frames, {10: 1, 20: 2, 30: 3}, {10: 6, 20: 6, 30: 6, 90: 1})
    cur_frames = [{1: 10, 2: 25, 4: 40} for _ in range(F)]
    cur_frames[5][1] = 11
    del cur_frames[2][4]
    cur_frames[3]["fp"] = 99
    write_pred(base / "pred_cur", cur_frames, {10: 1, 25: 2, 40: 4}, {10: 5, 11: 1, 25: 6, 40: 5, 99: 1},
               associate=True)
    return base


def test_cli_two_sessions_prints_tables_and_writes_metrics(sessions, capsys):
    b = sessions
    rc = main(["eval", str(b / "gt_cur"), "--pred", str(b / "pred_cur"), "--ref-gt", str(b / "gt_ref"),
               "--ref-pred", str(b / "pred_ref")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "Table III" in out and "Table IV" in out and "Table I " in out and "HOTA" in out
    assert "89.47" in out  # detection accuracy 17/19
    metrics = json.loads((b / "pred_cur" / "eval" / "metrics.json").read_text())
    assert list(metrics) == ["schema_version", "fruittrack_version", "gt", "pred", "sequence", "ref_gt", "ref_pred",
                             "reference", "frames", "detection", "association", "inter_association", "map",
                             "counting", "trajectory", "mot", "runtime", "skipped", "config"]
    d = metrics["detection"]
    assert (d["tp"], d["fp"], d["fn"]) == (17, 1, 1)
    assert d["accuracy"] == pytest.approx(17 / 19) and d["precision"] == pytest.approx(17 / 18)
    a = metrics["association"]
    assert (a["tp"], a["fn"]) == (13, 1) and a["f1"] == pytest.approx(26 / 27)
    i = metrics["inter_association"]
    assert (i["tp"], i["fn"], i["ignored"], i["new_fruits"]) == (5, 7, 5, 1)
    m = metrics["map"]
    assert (m["tpm"], m["wpm"], m["tn"], m["fn"], m["fp"]) == (1, 0, 1, 1, 0)
    assert m["accuracy"] == pytest.approx(1.0) and m["accuracy_total"] == pytest.approx(2 / 3)
    assert m["f1"] == pytest.approx(2 / 3) and m["alignment"] == "first_pose_of_reference"
    c = metrics["counting"]
    assert (c["gt_count"], c["pred_count"], c["pred_count_confirmed"]) == (3, 5, 3)
    assert (c["missed_fruits"], c["duplicate_tracks"], c["spurious_tracks"]) == (0, 1, 1)
    assert metrics["trajectory"]["ate_rmse_m"] == pytest.approx(0, abs=1e-6)
    assert metrics["runtime"]["fps"] == 20.0
    assert metrics["mot"]["clear"]["IDSW"] == 1 and metrics["mot"]["hota"]["HOTA"] > 0.5
    assert metrics["skipped"] == {}
    assert metrics["frames"]["evaluated"] == F
    mot = b / "pred_cur" / "eval" / "mot"
    assert (mot / "gt/FRUIT-train/gt_cur/gt/gt.txt").read_text().startswith("1,1,6,11,8,8,1,1,1\n")
    assert (mot / "trackers/FRUIT-train/fruittrack/data/gt_cur.txt").is_file()
    assert "| Sequence |" in (b / "pred_cur" / "eval" / "metrics.md").read_text()
    # the default eval folder is replaced on the next run
    assert main(["eval", str(b / "gt_cur"), "--pred", str(b / "pred_cur")]) == 0
    metrics = json.loads((b / "pred_cur" / "eval" / "metrics.json").read_text())
    assert metrics["inter_association"] is None and "map" in metrics["skipped"]


def test_cli_single_session_explicit_out_and_overwrite(sessions, tmp_path, capsys):
    b = sessions
    out = tmp_path / "ev"
    args = ["eval", str(b / "gt_ref"), "--pred", str(b / "pred_ref"), "--out", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "Table III" in text and "Table IV" not in text
    r = json.loads((out / "metrics.json").read_text())
    assert (r["detection"]["tp"], r["detection"]["fp"], r["detection"]["fn"]) == (18, 1, 0)
    assert (r["association"]["tp"], r["association"]["fn"]) == (15, 0)
    assert main(args) == 1
    assert "exists" in capsys.readouterr().err
    assert main(args + ["--overwrite"]) == 0


@pytest.mark.skipif(not __import__("fruittrack.evaluation.mot", fromlist=["x"]).trackeval_available(),
                    reason="trackeval is not importable")
def test_trackeval_crosscheck_in_metrics(sessions, tmp_path):
    cfg = Config()
    cfg.evaluation.trackeval_crosscheck = True
    rep = run_eval(sessions / "gt_cur", sessions / "pred_cur", cfg, out=tmp_path / "ev")
    assert rep.mot.trackeval["max_abs_difference"] < 1e-9
    assert rep.mot.trackeval["IDSW"] == 1


def test_bad_inputs(sessions, tmp_path, capsys):
    b = sessions
    assert main(["eval", str(b / "gt_cur"), "--pred", str(tmp_path / "nope")]) == 1
    assert "not a folder" in capsys.readouterr().err
    with pytest.raises(InputError, match="--ref-pred"):
        run_eval(b / "gt_cur", b / "pred_cur", Config(), ref_gt=b / "gt_ref")
    # a predicted frame the GT does not have
    bad = tmp_path / "pred_bad"
    (bad / "masks").mkdir(parents=True)
    write_label_png(bad / "masks" / "999999.png", np.zeros((H, W), np.int32))
    with pytest.raises(InputError, match="no ground-truth mask"):
        run_eval(b / "gt_cur", bad, Config(), out=tmp_path / "o1")
    # a predicted mask of the wrong size
    write_label_png(bad / "masks" / "999999.png", np.zeros((H, W), np.int32))
    (bad / "masks" / "999999.png").unlink()
    write_label_png(bad / "masks" / "000000.png", np.zeros((H + 1, W), np.int32))
    with pytest.raises(InputError, match="expected 80x40"):
        run_eval(b / "gt_cur", bad, Config(), out=tmp_path / "o2")
    # GT labels not matching the GT map
    gt_bad = tmp_path / "gt_bad"
    gt_bad.mkdir()
    (gt_bad / "gt_map.ply").write_bytes((b / "gt_cur" / "gt_map.ply").read_bytes())
    (gt_bad / "gt_labels.txt").write_text("1\n2\n")
    with pytest.raises(InputError, match="expected one id per point"):
        run_eval(gt_bad, b / "pred_cur", Config(), out=tmp_path / "o3")
    # nothing to compare with
    empty = tmp_path / "gt_empty"
    empty.mkdir()
    with pytest.raises(InputError, match="nothing to evaluate"):
        run_eval(empty, b / "pred_cur", Config(), out=tmp_path / "o4")


def test_missing_prediction_frames_count_as_empty(sessions, tmp_path):
    import shutil

    pred = tmp_path / "pred"
    shutil.copytree(sessions / "pred_ref", pred)
    (pred / "map.npz").unlink()  # without map.npz the frames are the predicted PNGs
    (pred / "masks" / "000001.png").unlink()
    (pred / "masks" / "000004.png").unlink()
    (pred / "masks" / "000005.png").unlink()
    rep = run_eval(sessions / "gt_ref", pred, Config(), out=tmp_path / "ev")
    # frames 0..3 evaluated (4, 5 are after the last predicted frame), frame 1 without predictions
    assert rep.frames["evaluated"] == 4 and rep.frames["missing_pred_masks"] == 1 and rep.frames["not_evaluated"] == 2
    assert (rep.detection.tp, rep.detection.fn, rep.detection.fp) == (9, 3, 1)
    assert rep.map is None and rep.trajectory is not None  # poses.txt still there


def test_other_rows_are_ignored(sessions, tmp_path):
    gt = tmp_path / "gt_rows"
    write_gt(gt, [1, 2, 4], {1: "present", 2: "present", 4: "new"}, rows={1: 0, 2: 0, 4: 1})
    rep = run_eval(gt, sessions / "pred_cur", Config(), out=tmp_path / "ev")
    # fruit 4 (row 1) and its five predictions 40 drop out; the background FP stays
    assert (rep.detection.tp, rep.detection.fp, rep.detection.fn) == (12, 1, 0)
    assert rep.frames["ignored_gt_fruits"] == 1 and rep.frames["ignored_predictions"] == 5
    assert rep.counting.gt_count == 2 and rep.counting.gt_count_fruits_csv == 2
    cfg = Config()
    cfg.evaluation.gt_rows = []
    rep = run_eval(gt, sessions / "pred_cur", cfg, out=tmp_path / "ev2")
    assert (rep.detection.tp, rep.detection.fp, rep.detection.fn) == (17, 1, 1)


def test_map_alignment_through_scene_transforms(sessions, tmp_path):
    """Each GT session in its own world frame (as the simulator writes it): the associate run's map reaches the
    current GT world through the reference's first pose and both gt_T_scene_from_world."""
    S_ref = make_T(None, [0.3, -0.2, 0.1])
    S_cur = make_T(quat_xyzw_to_R(np.array([0, 0, 0.2, 0.98])), [2.0, 1.0, 0.0])
    ref_gt, cur_gt = tmp_path / "gt_ref", tmp_path / "gt_cur"
    write_gt(ref_gt, [1, 2, 3], {1: "present", 2: "present", 3: "present"}, S=S_ref)
    write_gt(cur_gt, [1, 2, 4], {1: "present", 2: "present", 3: "harvested", 4: "new"}, S=S_cur)
    # the runs are unchanged: their world is the reference's first base frame, wherever the GT worlds are
    ref_pred = sessions / "pred_ref"
    rep = run_eval(cur_gt, sessions / "pred_cur", Config(), ref_gt=ref_gt, ref_pred=ref_pred, out=tmp_path / "ev")
    assert rep.map.alignment == "first_pose_of_reference+gt_T_scene_from_world"
    assert (rep.map.tpm, rep.map.tn, rep.map.fn) == (1, 1, 1)
    (cur_gt / "gt_T_scene_from_world.txt").unlink()  # without it the current map lands in the wrong place
    rep = run_eval(cur_gt, sessions / "pred_cur", Config(), ref_gt=ref_gt, ref_pred=ref_pred, out=tmp_path / "ev2")
    assert rep.map.alignment == "first_pose_of_reference" and rep.map.matched == 0
