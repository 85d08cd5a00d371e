"""track-video (colour only): point tracker, SfM (five-point init, PnP, BA), MOT files, the loop end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import DATA, absent_reason

from fruittrack.config import MonocularConfig
from fruittrack.evaluation.trajectory import align_sim3
from fruittrack.monocular import sfm
from fruittrack.monocular.mot_io import format_mot, read_mot
from fruittrack.monocular.point_tracker import LucasKanadeTracker

K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def _scene(n_cams=12, n_pts=150, seed=0):
    """Camera moving sideways past a 3D point cloud (like a robot along a row), T_cam_from_world."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-1.0, 2.5, n_pts), rng.uniform(-0.6, 0.6, n_pts), rng.uniform(1.5, 3.5, n_pts)]
    poses = []
    for k in range(n_cams):
        yaw = np.radians(2.0 * np.sin(k / 3))
        R = sfm.rotvec_to_R(np.array([0.01 * np.cos(k), yaw, 0.0]))
        c = np.array([0.12 * k, 0.02 * np.sin(k), 0.01 * k])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ c
        poses.append(T)
    return np.array(poses), X


def _observe(poses, X, noise_px, rng):
    cam, pt, px = [], [], []
    for c, T in enumerate(poses):
        uv, z = sfm.project_points(K, T, X)
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
        for j in np.flatnonzero(ok):
            cam.append(c)
            pt.append(j)
            px.append(uv[j] + rng.normal(0, noise_px, 2))
    return np.array(cam), np.array(pt), np.array(px)


def _centers(poses):
    return np.array([-T[:3, :3].T @ T[:3, 3] for T in poses])


def test_five_point_pnp_and_bundle_adjustment_recover_the_poses_up_to_similarity():
    rng = np.random.default_rng(1)
    poses, X = _scene()
    cam, pt, px = _observe(poses, X, 0.5, rng)
    # Five-point initialisation between frames 0 and 3 (world = camera 0, baseline 1).
    a, b = 0, 3
    common = np.intersect1d(pt[cam == a], pt[cam == b])
    pa = np.array([px[(cam == a) & (pt == j)][0] for j in common])
    pb = np.array([px[(cam == b) & (pt == j)][0] for j in common])
    init = sfm.two_view_init(K, pa, pb, threshold_px=1.0)
    assert init is not None and init.inliers.mean() > 0.75
    T_true = poses[b] @ np.linalg.inv(poses[a])
    t_true = T_true[:3, 3] / np.linalg.norm(T_true[:3, 3])
    assert np.degrees(np.arccos(np.clip(init.T_b_from_a[:3, 3] @ t_true, -1, 1))) < 2.0
    assert sfm.rotvec_to_R(np.zeros(3)).shape == (3, 3)
    Xw = np.full((len(X), 3), np.nan)
    Xw[common[init.inliers]] = init.X_a[init.inliers]
    est = {a: np.eye(4), b: init.T_b_from_a}
    # PnP for every other frame from the initial points.
    for c in range(len(poses)):
        if c in est:
            continue
        sel = (cam == c) & np.isfinite(Xw[pt]).all(axis=1)
        res = sfm.solve_pnp(K, Xw[pt[sel]], px[sel], 3.0, 12)
        assert res is not None, c
        est[c] = res[0]
    # Triangulate the remaining points, then bundle-adjust everything with a corrupted start.
    for j in range(len(X)):
        if np.isfinite(Xw[j]).all():
            continue
        cs = cam[pt == j]
        if len(cs) >= 2:
            Xw[j] = sfm.triangulate(K, [est[c] for c in cs], px[pt == j])
    ok = np.isfinite(Xw).all(axis=1)
    keep = ok[pt]
    remap = -np.ones(len(X), int)
    remap[ok] = np.arange(ok.sum())
    P0 = np.array([est[c] for c in range(len(poses))])
    P0[1:, :3, 3] += rng.normal(0, 0.01, (len(poses) - 1, 3))
    d = np.linalg.norm(_centers(P0[[a]]) - _centers(P0[[b]]))
    ba = sfm.bundle_adjust(K, P0, Xw[ok] + rng.normal(0, 0.01, (ok.sum(), 3)), cam[keep], remap[pt[keep]], px[keep],
                           np.array([a]), "huber", 2.0, 100, (a, b, float(d)))
    assert ba.final_rms_px < 0.8 < ba.initial_rms_px
    s, T = align_sim3(_centers(ba.poses), _centers(poses))
    aligned = _centers(ba.poses) @ T[:3, :3].T + T[:3, 3]
    path = np.sum(np.linalg.norm(np.diff(_centers(poses), axis=0), axis=1))
    assert np.sqrt(np.mean(np.sum((aligned - _centers(poses)) ** 2, axis=1))) < 0.002 * path


def test_lucas_kanade_follows_a_shifted_texture_and_rejects_a_changed_patch():
    rng = np.random.default_rng(0)
    import cv2

    base = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (5, 5), 1.5)
    shift = np.array([3.5, -2.25])
    frames = [base]
    for k in range(1, 4):
        M = np.float32([[1, 0, shift[0] * k], [0, 1, shift[1] * k]])
        frames.append(cv2.warpAffine(base, M, (320, 240), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT))
    frames[3][185:225, 250:290] = 0  # the patch around one point disappears in the last frame
    tr = LucasKanadeTracker(21, 3, 1.0, 30, 0.01, 1e-4)
    tr.set_window(frames)
    q = np.array([[0, 40.0, 40.0], [0, 262.0, 210.0], [2, 120.0 + 2 * shift[0], 150.0 + 2 * shift[1]]])
    P, V = tr.track(q)
    assert V[:, 0].all()
    assert np.allclose(P[3, 0], q[0, 1:] + 3 * shift, atol=0.1)
    assert V[:3, 1].all() and not V[3, 1]  # forward-backward check fails on the changed patch
    assert V[:, 2].all() and np.allclose(P[0, 2], [120.0, 150.0], atol=0.1)  # tracked backward from its query


def test_mot_file_round_trip(tmp_path):
    f = np.array([1, 1, 2, 3])
    ids = np.array([5, 2, 5, 7])
    boxes = np.array([[10.0, 20.0, 30.0, 60.0], [0.0, 0.0, 5.0, 5.0], [11.5, 20.25, 31.5, 61.0], [100, 50, 140, 90.0]])
    conf = np.array([0.9, 0.5, 0.75, 1.0])
    p = tmp_path / "t.txt"
    p.write_text(format_mot(f, ids, boxes, conf))
    r = read_mot(p)
    order = np.lexsort((ids, f))
    assert np.array_equal(r.frame, f[order]) and np.array_equal(r.ids, ids[order])
    assert np.allclose(r.boxes_xyxy, boxes[order], atol=0.005) and np.allclose(r.conf, conf[order])
    assert p.read_text().splitlines()[0] == "1,2,1.00,1.00,5.00,5.00,0.5000,-1,-1,-1"
    g = tmp_path / "gt.txt"
    g.write_text(format_mot(f, ids, boxes, np.array([1, 0, 1, 1]), gt=True))
    rg = read_mot(g, gt=True)
    assert np.array_equal(rg.conf, np.array([0, 1, 1, 1])[np.argsort(order)][order] * 0 + np.array([0, 1, 1, 1]))
    bad = tmp_path / "bad.txt"
    bad.write_text("0,1,1,1,5,5,1\n")
    from fruittrack.errors import InputError

    with pytest.raises(InputError, match="1-based"):
        read_mot(bad)


@pytest.mark.slow
def test_track_video_cli_on_a_simulated_row_with_gt_boxes(tmp_path):
    from fruittrack.cli import main

    sim = tmp_path / "sim"
    assert main(["-q", "simulate", str(sim), "--sessions", "1", "--frames", "40", "--no-contact-sheet",
                 "--set", "simulation.row_length_m=1.2"]) == 0
    seq = sim / "session_0"
    gt = read_mot(seq / "gt" / "gt.txt", gt=True)
    assert len(gt) and set(np.unique(gt.frame)) <= set(range(1, 41)) and (seq / "det" / "det.txt").is_file()
    out = tmp_path / "out"
    assert main(["-q", "track-video", str(seq), "--det", str(seq / "gt" / "gt.txt"), "--out", str(out)]) == 0
    for name in ("tracks.txt", "poses.txt", "poses_tum.txt", "landmarks.ply", "fruits.csv", "tracks.png",
                 "landmarks_top.png", "summary.json", "config.yaml"):
        assert (out / name).is_file(), name
    assert json.loads((out / "summary.json").read_text())["kind"] == "track-video"
    assert main(["-q", "eval", str(seq), "--pred", str(out)]) == 0
    m = json.loads((out / "eval" / "metrics.json").read_text())
    assert m["mot"]["hota"]["HOTA"] > 0.6
    c = m["counting"]
    assert abs(c["pred_count"] - c["gt_count"]) <= max(2, 0.25 * c["gt_count"])
    t = m["trajectory"]
    assert t["alignment"] == "sim3" and t["ate_rmse_m"] < 0.03 * t["path_length_m"]
    # the 2D baseline on the same boxes: its ids, each in at least min_frames_per_fruit boxes, are the fruits
    base = tmp_path / "iou"
    assert main(["-q", "track-video", str(seq), "--det", str(seq / "gt" / "gt.txt"), "--method", "iou", "--out",
                 str(base)]) == 0
    rows = read_mot(base / "tracks.txt")
    ids, per_id = np.unique(rows.ids, return_counts=True)
    assert len(ids) == json.loads((base / "summary.json").read_text())["fruits"] > 0
    assert per_id.min() >= MonocularConfig().min_frames_per_fruit
    assert main(["-q", "eval", str(seq), "--pred", str(base)]) == 0
    assert json.loads((base / "eval" / "metrics.json").read_text())["mot"]["hota"]["HOTA"] > 0.6


@pytest.mark.slow
def test_track_video_on_a_colour_only_copy_of_tum_fr1_xyz(tmp_path):
    """Real Kinect frames with no fruits: the SfM runs on generic corners alone, no depth is read (the copy has
    none), and the poses match the motion-capture ground truth after a Sim(3) alignment."""
    import shutil

    from fruittrack.cli import main

    src = DATA / "tum_fr1_xyz"
    if not (src / "rgb").is_dir():
        pytest.skip(absent_reason(src / "rgb"))
    seq = tmp_path / "tum_rgb_only"
    shutil.copytree(src / "rgb", seq / "rgb")
    for name in ("params.yaml", "gt_poses.txt"):
        shutil.copy(src / name, seq / name)
    out = tmp_path / "out"
    assert main(["-q", "track-video", str(seq), "--boxes", "none", "--out", str(out)]) == 0
    assert (out / "tracks.txt").read_text() == ""
    assert main(["-q", "eval", str(seq), "--pred", str(out)]) == 0
    t = json.loads((out / "eval" / "metrics.json").read_text())["trajectory"]
    assert t["frames"] == 35 and t["alignment"] == "sim3"
    assert t["ate_rmse_m"] < 0.02 * t["path_length_m"]  # measured 5.6 mm on a 0.38 m path (1.5 %)
    assert t["rpe_trans_rmse_m"] < 0.0135  # a camera standing still scores 13.5 mm per frame


def test_box_mot_ignores_predictions_on_fruits_of_the_row_behind(tmp_path):
    from fruittrack.evaluation import mot as mot_mod
    from fruittrack.evaluation.video import box_mot_frames

    # Frames 1-10: fruit 1 (row of interest) and fruit 2 (flag 0); the tracker follows both, with an id switch on
    # fruit 1 at frame 6.
    f = np.repeat(np.arange(1, 11), 2)
    gt_ids = np.tile([1, 2], 10)
    boxes = np.array([[10.0 + k, 10, 50 + k, 50] if i == 1 else [200.0, 100, 230, 130] for k, i in zip(f, gt_ids)])
    g = tmp_path / "gt.txt"
    g.write_text(format_mot(f, gt_ids, boxes, np.where(gt_ids == 1, 1, 0), gt=True))
    pred_ids = np.where(gt_ids == 1, np.where(f <= 5, 7, 8), 9)
    p = tmp_path / "tracks.txt"
    p.write_text(format_mot(f, pred_ids, boxes, np.ones(len(f))))
    gts, preds, sims, matches, kept = box_mot_frames(read_mot(g, gt=True), read_mot(p), 10)
    assert all(list(x) == [1] for x in gts) and kept == {7, 8}  # id 9 lay on the ignored fruit only
    data = mot_mod.mot_data_from_arrays(gts, preds, sims)
    h = mot_mod.hota(data)
    assert h.deta == pytest.approx(1.0) and h.assa == pytest.approx(0.5)  # two halves of one GT track


def test_a_fruit_seen_through_leaves_gets_a_loose_point_near_its_centre_that_never_moves_the_poses():
    """Box centres of a partly occluded fruit miss its centre by up to a third of the box: the pixel-strict test
    rejects them, the box-relative one keeps a point for re-identification, and resection does not use it."""
    from fruittrack.config import Config
    from fruittrack.monocular.loop import WindowedSfM
    from fruittrack.monocular.pipeline import loop_params

    rng = np.random.default_rng(3)
    poses, _ = _scene(n_cams=10)
    st = WindowedSfM(K, 640, 480, None, loop_params(Config()))
    st.poses = {f: T for f, T in enumerate(poses)}
    X_true = np.array([0.6, 0.1, 2.0])
    lm = st._new_landmark(True)
    for f, T in enumerate(poses):
        uv = sfm.project_points(K, T, X_true[None])[0][0]
        half = 600 * 0.08 / 2.0 / 2  # an 8 cm orange at 2 m: a 24 px box
        shift = rng.uniform(-1, 1, 2) * (0.3 * 2 * half if f in (2, 5, 7) else 1.0)  # three frames half hidden
        st._add_obs(lm, f, uv + shift)
        lm.boxes[f] = np.r_[uv - half, uv + half]
    st._triangulate()
    assert lm.X is not None and lm.loose
    assert np.linalg.norm(lm.X - X_true) < 0.03 * np.linalg.norm(X_true)
    # Bundle adjustment leaves it out: nothing to adjust, the poses stay as they were.
    st.init_pair = (0, 9)
    before = {f: T.copy() for f, T in st.poses.items()}
    st._ba(set(range(1, 10)), 5)
    assert all(np.array_equal(st.poses[f], before[f]) for f in before) and st.ba_runs == 0


def test_fragments_of_one_fruit_are_joined_and_a_neighbour_one_box_away_is_not():
    from fruittrack.config import Config
    from fruittrack.monocular.loop import WindowedSfM
    from fruittrack.monocular.pipeline import loop_params

    poses, _ = _scene(n_cams=12)
    st = WindowedSfM(K, 640, 480, None, loop_params(Config()))
    st.poses = {f: T for f, T in enumerate(poses)}
    half = 600 * 0.04 / 2.0 / 2  # a 4 cm fruit at 2 m: a 12 px box

    def fragment(X_point, X_boxes, frames, bias_px=0.0):
        lm = st._new_landmark(True)
        lm.X = np.asarray(X_point, float)
        for f in frames:
            uv = sfm.project_points(K, poses[f], np.asarray(X_boxes, float)[None])[0][0] + bias_px
            lm.boxes[f] = np.r_[uv - half, uv + half]
            lm.scores[f] = 1.0
        return lm

    fruit = np.array([0.6, 0.1, 2.0])
    a = fragment(fruit, fruit, range(0, 5))
    # The same fruit after an occlusion: its point 2 cm off (depth error of a box-centre triangulation), boxes
    # shifted by 3 px (the visible part changed).
    b = fragment(fruit + [0.0, 0.0, 0.02], fruit, range(7, 12), bias_px=3.0)
    # A neighbour 4 cm beside it (one fruit diameter: boxes touching), seen only later.
    c = fragment(fruit + [0.04, 0.0, 0.0], fruit + [0.04, 0.0, 0.0], range(8, 12))
    st._merge_fragments()
    assert set(a.boxes) == set(range(0, 5)) | set(range(7, 12)) and not b.boxes
    assert set(c.boxes) == set(range(8, 12)) and st.stats["fragments_joined"] == 1


def test_a_fruit_seen_through_a_gap_is_one_landmark_and_a_touching_neighbour_is_not():
    """Seed 0's missed fruit (GT 7): seen only in part, in runs of 6 and 3 boxes; the second run's boxes shrank to
    5-12 px as the gap closed, their centres 0.4-1.4 of their own diagonal from the first run's point. Half a box
    diagonal kept them apart, so neither run reached V_min = 8 boxes. The centre of a visible part of a fruit lies
    inside the fruit's disc, whose diameter the larger side of its largest box bounds from below: the sliver joins
    the fruit (9 boxes: counted), and a touching neighbour's sliver, outside that disc, stays apart."""
    from fruittrack.config import Config
    from fruittrack.monocular.loop import WindowedSfM
    from fruittrack.monocular.pipeline import loop_params

    poses, _ = _scene(n_cams=12)
    st = WindowedSfM(K, 640, 480, None, loop_params(Config()))
    st.poses = {f: T for f, T in enumerate(poses)}
    diameter_m, fruit = 0.08, np.array([0.6, 0.1, 2.0])

    def fragment(frames, center, offset_rel, size_rel):
        """Boxes around the projection of ``center`` moved by ``offset_rel`` and sized ``size_rel`` of the fruit's
        image diameter (a sliver of a fruit: small, off its centre)."""
        lm = st._new_landmark(True)
        for f in frames:
            uv, z = sfm.project_points(K, poses[f], center[None])
            d_px = K[0, 0] * diameter_m / z[0]
            c, half = uv[0] + np.array(offset_rel) * d_px, size_rel * d_px / 2
            lm.boxes[f], lm.scores[f] = np.r_[c - half, c + half], 1.0
        return lm

    a = fragment(range(0, 6), fruit, (0.0, 0.0), 1.0)
    a.X = fruit.copy()
    sliver = fragment(range(7, 10), fruit, (0.33, 0.0), 0.3)  # its right rim: 1/3 of a diameter off the centre
    neighbour = fragment(range(7, 10), fruit + [diameter_m, 0, 0], (-0.33, 0.0), 0.3)  # the left rim of the next
    assert st._box_distances(fruit[None], sliver)[0] > 0.5  # the old test: half the sliver's diagonal
    st._merge_fragments()
    assert set(a.boxes) == set(range(0, 6)) | set(range(7, 10)) and not sliver.boxes
    assert len(a.boxes) >= Config().monocular.min_frames_per_fruit
    assert set(neighbour.boxes) == set(range(7, 10)) and st.stats["fragments_joined"] == 1


def test_a_fruit_whose_visible_part_jumps_between_two_frames_is_one_landmark_and_a_neighbour_taking_over_is_not():
    """Seeds 5 and 7's duplicates (GT fruits 29 and 33, GT boxes): a fruit seen in part (its box 37x20 px) until
    an occluder uncovers it, whole from the next frame on (74x83 px: IoU 0.11). The two fragments get loose
    points (box centres wander over the fruit), up to 0.9 of the fruit's extent from the other's boxes: beyond
    half the extent, so both stayed and the fruit was counted twice. B starts in the frame right after A ends,
    within the fruit's extent, and A's box moved with the points lies inside B's: one fruit. A touching neighbour
    that appears in that next frame, as close by the projections, does not continue the box: two fruits."""
    from fruittrack.config import Config
    from fruittrack.monocular.loop import WindowedSfM
    from fruittrack.monocular.pipeline import loop_params

    poses, _ = _scene(n_cams=12)
    diameter_m, fruit = 0.08, np.array([0.6, 0.1, 2.0])

    def state():
        st = WindowedSfM(K, 640, 480, None, loop_params(Config()))
        st.poses = {f: T for f, T in enumerate(poses)}
        return st

    def fragment(st, frames, center, offset_rel, size_rel, X):
        """Boxes around the projection of ``center`` moved by ``offset_rel`` and sized ``size_rel`` (w, h) of the
        fruit's image diameter; a loose point at ``X``."""
        lm = st._new_landmark(True)
        lm.X, lm.loose = np.asarray(X, float), True
        for f in frames:
            uv, z = sfm.project_points(K, poses[f], center[None])
            d_px = K[0, 0] * diameter_m / z[0]
            c, half = uv[0] + np.array(offset_rel) * d_px, np.array(size_rel) * d_px / 2
            lm.boxes[f], lm.scores[f] = np.r_[c - half, c + half], 1.0
        return lm

    def part(st):  # the upper left part of the fruit, frames 0-5, its loose point 15 cm too deep
        return fragment(st, range(0, 6), fruit, (-0.3, -0.25), (0.4, 0.5), fruit + [-0.03, -0.02, 0.15])

    def score(st, a, b):  # the joining test's distance of two loose points (both ways)
        return max(st._box_distances(a.X[None], b, np.array([st._fruit_extent(a.X, (a, b))]))[0],
                   st._box_distances(b.X[None], a, np.array([st._fruit_extent(b.X, (a, b))]))[0])

    st = state()
    a = part(st)
    whole = fragment(st, range(6, 12), fruit, (0, 0), (1, 1), fruit + [0.02, 0.01, -0.1])
    assert 0.5 < score(st, a, whole) <= 1.0  # the old test (half the extent) kept them apart
    st._merge_fragments()
    assert set(a.boxes) == set(range(12)) and not whole.boxes and st.stats["fragments_joined"] == 1

    st = state()
    a = part(st)
    beside = fruit + [diameter_m, 0, 0]
    neighbour = fragment(st, range(6, 12), beside, (0, 0), (1, 1), beside + [-0.045, 0.0, -0.05])
    assert 0.5 < score(st, a, neighbour) <= 1.0 and not st._boxes_continue(a, neighbour)
    st._merge_fragments()
    assert set(a.boxes) == set(range(6)) and set(neighbour.boxes) == set(range(6, 12))
    assert st.stats["fragments_joined"] == 0



def _row_with_a_returning_fruit(reidentify_returning: bool, neighbour_only: bool = False):
    """A simulated row, as the 6 m rows' duplicates: the camera 0.6 m from the fruits, moving 1.3 cm per frame
    along the row (13 px per frame); an 8 cm fruit seen through a gap in the leaves in frames 0-11 (its left 40 %),
    hidden in frames 12-25 (longer than a window of 8 frames), back from frame 26 (emerging from the leaf's edge:
    its right part first, then whole). Each landmark's point is a surface point of the part it was queried on (the
    centre of a cut box): 0.6 diameters apart. With ``neighbour_only`` the returning landmark is a touching
    neighbour instead (one diameter to the right, the same views). Returns the loop's state after the joining
    steps of the video's end, and the two landmarks."""
    from dataclasses import replace

    from fruittrack.config import Config
    from fruittrack.monocular.loop import WindowedSfM
    from fruittrack.monocular.pipeline import loop_params

    n, diameter = 40, 0.08
    poses = []
    for k in range(n):
        T = np.eye(4)
        T[:3, 3] = -np.array([0.013 * k, 0.0, 0.0])
        poses.append(T)
    st = WindowedSfM(K, 640, 480, None, replace(loop_params(Config()), reidentify_returning=reidentify_returning))
    st.poses = dict(enumerate(poses))
    st.frames_seen = list(range(n))
    fruit = np.array([0.24, 0.0, 0.6])

    def landmark(frames, center, point_offset, cut):
        lm = st._new_landmark(True)
        lm.X = center + np.asarray(point_offset) * diameter
        for f in frames:
            box = sfm.sphere_boxes(K, np.array([poses[f]]), center, diameter / 2)[0][0]
            lm.boxes[f], lm.scores[f] = cut(box, f - frames[0]), 1.0
            lm.obs[f] = sfm.project_points(K, poses[f], lm.X[None])[0][0]
        return lm

    def left_part(box, k):  # the gap in the leaves shows the fruit's left 40 %
        return np.r_[box[0], box[1], box[0] + 0.4 * (box[2] - box[0]), box[3]]

    def emerging(box, k):  # the leaf's edge uncovers the fruit from its right side, 13 px a frame
        return np.r_[max(box[0], box[2] - 13.0 * (k + 1)), box[1:]]

    a = landmark(range(0, 12), fruit, (-0.3, 0.0, -0.4), left_part)
    back = fruit + [diameter, 0.0, 0.0] if neighbour_only else fruit
    b = landmark(range(26, 40), back, (0.3, 0.0, -0.4), emerging)
    st._merge_fragments()
    if st.p.reidentify_returning:
        st._join_returning()
    return st, a, b


def test_a_fruit_hidden_for_longer_than_a_window_is_counted_once_and_a_touching_neighbour_is_not_joined():
    """The 6 m rows' duplicates (session 9: 2-7 a row with GT boxes): a fruit hidden behind leaves for longer than
    a window came back as a new landmark, and the points, surface points of the parts seen, as far apart as a
    touching neighbour's, kept the joining rules from reaching it. One sphere holds the boxes of both landmarks,
    no larger than the whole fruit's own: one fruit, one id. A touching neighbour in the same views needs a sphere
    holding both fruits: two fruits."""
    v_min = MonocularConfig().min_frames_per_fruit
    st, a, b = _row_with_a_returning_fruit(reidentify_returning=False)  # the old code: counted twice
    assert len(st._result().fruits) == 2 and st.stats["fragments_joined"] == 0
    st, a, b = _row_with_a_returning_fruit(reidentify_returning=True)
    fruits = st._result().fruits
    assert len(fruits) == 1 and fruits[0] is a and set(a.boxes) == set(range(0, 12)) | set(range(26, 40))
    assert not b.boxes and st.stats["returning_fruits_joined"] == 1 and len(a.boxes) >= v_min
    st, a, b = _row_with_a_returning_fruit(reidentify_returning=True, neighbour_only=True)
    assert len(st._result().fruits) == 2 and st.stats["returning_fruits_joined"] == 0
    assert set(a.boxes) == set(range(0, 12)) and set(b.boxes) == set(range(26, 40))


def test_the_sphere_fitted_to_the_boxes_of_a_fruit_is_its_centre_and_size_whatever_part_the_boxes_show():
    poses, _ = _scene(n_cams=12)
    center, radius = np.array([0.6, 0.1, 2.0]), 0.04
    boxes, _ = sfm.sphere_boxes(K, poses, center, radius)
    uv, _ = sfm.project_points(K, poses[0], center[None])
    assert boxes[0, 0] < uv[0, 0] < boxes[0, 2] and boxes[0, 1] < uv[0, 1] < boxes[0, 3]
    cut = boxes.copy()
    cut[::2, 0] = (cut[::2, 0] + cut[::2, 2]) / 2  # every other view shows the right half only
    for b in (boxes, cut):
        X, r = sfm.fit_sphere_to_boxes(K, poses, b, center + [0.03, -0.02, 0.1])
        assert np.linalg.norm(X - center) < 0.1 * radius and abs(r - radius) < 0.05 * radius

@pytest.mark.slow
def test_seed_5_row_with_gt_boxes_counts_its_fruits_once(tmp_path):
    """End to end on bench_track_video.py's seed-5 row (2 m, 150 frames, GT boxes): GT fruit 29, seen through
    leaves until its box jumps from 37x20 to 74x83 px (frames 121-122), was two fruits (11 counted of 10). With
    the continuation join: 10 of 10, no duplicate, no miss."""
    from fruittrack.cli import main

    sim = tmp_path / "sim"
    assert main(["-q", "simulate", str(sim), "--sessions", "1", "--frames", "150", "--seed", "5",
                 "--no-contact-sheet", "--set", "simulation.row_length_m=2.0"]) == 0
    seq, out = sim / "session_0", tmp_path / "out"
    assert main(["-q", "track-video", str(seq), "--det", str(seq / "gt" / "gt.txt"), "--out", str(out)]) == 0
    assert main(["-q", "eval", str(seq), "--pred", str(out)]) == 0
    c = json.loads((out / "eval" / "metrics.json").read_text())["counting"]
    assert (c["pred_count"], c["gt_count"], c["duplicate_tracks"], c["missed_fruits"]) == (10, 10, 0, 0)


class _QueryEcho:
    """A point tracker that sees every queried point, unmoved, in every window frame (for association tests)."""

    T = 2

    def track(self, q):
        P = np.repeat(np.asarray(q, float)[None, :, 1:], self.T, axis=0)
        return P, np.ones(P.shape[:2], bool)


def _two_frame_state(boxes_0, boxes_1, assign_0):
    from fruittrack.config import Config
    from fruittrack.monocular.loop import WindowedSfM
    from fruittrack.monocular.pipeline import loop_params

    st = WindowedSfM(K, 640, 480, _QueryEcho(), loop_params(Config()))
    for f, B in enumerate((boxes_0, boxes_1)):
        B = np.array(B, float).reshape(-1, 4)
        st.frame_boxes[f] = (B, np.ones(len(B)))
    st.assign[0] = dict(assign_0)
    for lid in sorted(set(assign_0.values())):
        st.landmarks[lid] = __import__("fruittrack.monocular.loop", fromlist=["Landmark"]).Landmark(lid, True)
    st.next_fruit_id = max(assign_0.values()) + 1
    return st


@pytest.mark.parametrize("behind_had_a_box", [True, False])
def test_a_point_that_slides_onto_the_fruit_in_front_leaves_it_and_the_box_stays_with_its_fruit(behind_had_a_box):
    """Seed 0's duplicate (GT fruit 16, and fruit 45 in the same row): fruit 1, cut by the top image border, has a
    box but its point is lost (Lucas-Kanade fails at the border); fruit 2, of the row behind, is seen through a gap
    inside fruit 1's box, then hidden by it. Its point stays on fruit 1's surface. Before, that point covered fruit
    1's box, which went to fruit 2 for the rest of the row (one fruit, two ids). Now the point has left its fruit
    (the box does not continue fruit 2's box, or, when fruit 2 had no box, it continues fruit 1's) and the box
    continues fruit 1."""
    big_0, big_1, small_0 = [140, 0, 234, 27], [124, 0, 218, 26], [148, 10, 164, 21]
    boxes_0 = [big_0, small_0] if behind_had_a_box else [big_0]
    st = _two_frame_state(boxes_0, [big_1], {0: 1, 1: 2} if behind_had_a_box else {0: 1})
    if not behind_had_a_box:
        st.landmarks[2] = __import__("fruittrack.monocular.loop", fromlist=["Landmark"]).Landmark(2, True)
    tracks = {1: (np.full((2, 2), np.nan), np.zeros(2, bool)),
              2: (np.array([[152.1, 15.4], [142.5, 15.2]]), np.ones(2, bool))}
    st._associate([0, 1], tracks)
    assert st.assign[1] == {0: 1}
    assert not tracks[2][1][1] and st.stats["points_left_fruit"] == 1
    assert tracks[1][1][1]  # fruit 1's point queried again at its box centre


def test_a_point_that_follows_its_fruit_keeps_covering_its_box():
    """The rule does not cut a fruit's own track: its box moved with its point (and grew by 14 px at the image
    border), the point stays and covers it."""
    st = _two_frame_state([[600, 100, 626, 160]], [[586, 100, 640, 160]], {0: 1})
    tracks = {1: (np.array([[613.0, 130.0], [599.0, 130.0]]), np.ones(2, bool))}
    st._associate([0, 1], tracks)
    assert st.assign[1] == {0: 1} and tracks[1][1][1] and "points_left_fruit" not in st.stats


def test_a_strict_point_joins_a_fragment_whose_loose_point_is_off():
    """Seed 0's other duplicate (GT fruit 43): a fruit seen in part before and after an occlusion. The first
    fragment's point is strict (its tracked point, explained to the pixel); the second's is loose and off by more
    than its boxes (their centres wander over the fruit). The strict point's projection decides: joined. Before,
    both projections had to fall within half a box diagonal."""
    from fruittrack.config import Config
    from fruittrack.monocular.loop import WindowedSfM
    from fruittrack.monocular.pipeline import loop_params

    poses, _ = _scene(n_cams=12)
    st = WindowedSfM(K, 640, 480, None, loop_params(Config()))
    st.poses = {f: T for f, T in enumerate(poses)}
    half = 600 * 0.04 / 2.0 / 2
    fruit = np.array([0.6, 0.1, 2.0])

    def fragment(X_point, frames, loose):
        lm = st._new_landmark(True)
        lm.X, lm.loose = np.asarray(X_point, float), loose
        for f in frames:
            uv = sfm.project_points(K, poses[f], fruit[None])[0][0]
            lm.boxes[f], lm.scores[f] = np.r_[uv - half, uv + half], 1.0
        return lm

    a = fragment(fruit, range(0, 5), loose=False)
    b = fragment(fruit + [0.06, 0.0, -0.1], range(7, 12), loose=True)  # projects ~1.5 box diagonals off
    assert st._box_distances(b.X[None], a)[0] > 0.5 >= st._box_distances(a.X[None], b)[0]
    st._merge_fragments()
    assert set(a.boxes) == set(range(0, 5)) | set(range(7, 12)) and not b.boxes
    # Two loose points must both agree (both ways), as before.
    a2 = fragment(fruit + [0.3, 0, 0], range(0, 5), loose=True)
    b2 = fragment(fruit + [0.36, 0.0, -0.1], range(7, 12), loose=True)
    st._merge_fragments()
    assert a2.boxes and b2.boxes


def test_a_corner_that_slides_after_an_edge_is_triangulated_from_its_observations_before_the_edge():
    """A corner at a T-junction (leaf edge over the background) slides once the edge passes it: the pixel-strict
    test rejects the whole track; the point of the best pair of observations finds the consistent part, which
    gives the point, and the rest leaves the landmark. (A DLT on all ten first, as before for loose fruit points,
    found no point at 6-8 px per frame and a point 4 % too far at 4 px per frame.)"""
    from fruittrack.config import Config
    from fruittrack.monocular.loop import WindowedSfM
    from fruittrack.monocular.pipeline import loop_params

    poses, _ = _scene(n_cams=10)
    X_true = np.array([0.5, -0.1, 2.2])
    for slide_px in (4.0, 8.0):
        st = WindowedSfM(K, 640, 480, None, loop_params(Config()))
        st.poses = {f: T for f, T in enumerate(poses)}
        rng = np.random.default_rng(0)
        lm = st._new_landmark(False)
        for f, T in enumerate(poses):
            uv = sfm.project_points(K, T, X_true[None])[0][0] + rng.normal(0, 0.3, 2)
            st._add_obs(lm, f, uv + ([0.0, 0.0] if f < 6 else [slide_px * (f - 5), 0.0]))
        st._triangulate()
        assert lm.X is not None and np.linalg.norm(lm.X - X_true) < 0.005 * np.linalg.norm(X_true)
        assert sorted(lm.obs) == list(range(6)) and st.stats["corner_observations_dropped"] == 4
        assert all(-1 not in st.frame_obs[f] for f in range(6, 10))
    # A track explained in fewer than half its frames (it wanders by ~10 px after the 4th) gets no point. (A
    # steady slide would not do: it is the track of a point at another depth.)
    lm2 = st._new_landmark(False)
    for f, T in enumerate(poses):
        uv = sfm.project_points(K, T, X_true[None])[0][0]
        st._add_obs(lm2, f, uv + (np.zeros(2) if f < 4 else rng.normal(0, 10.0, 2)))
    st._triangulate()
    assert lm2.X is None


def test_the_last_frames_of_a_window_are_resected_from_the_corners_its_first_frames_triangulate(monkeypatch):
    """Seed 0 with emulator boxes: frames 34-35, the last of a window, came out turned by 4 and 9 degrees (ATE 2.2 %
    of the path): resected from the 31-44 landmarks of earlier windows still tracked, a third of them explained,
    while the window's ~150 new corners had no point until the window's end. Now each posed frame gives the
    corners it completes a provisional point for the next frames. Here the old landmarks leave the image after
    frame 3: frames 4-7 are posed from the window's own corners, to 0.3 degrees and half a step of the truth; the
    provisional points are cleared afterwards (the window's triangulation replaces them)."""
    from fruittrack.config import Config
    from fruittrack.monocular.loop import WindowedSfM
    from fruittrack.monocular.pipeline import loop_params

    n, step_m = 8, 0.03
    poses = []
    for k in range(n):
        R = sfm.rotvec_to_R(np.array([0.0, np.radians(0.5 * np.sin(k)), 0.0]))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ np.array([step_m * k, 0.0, 0.0])
        poses.append(T)

    def window(provisional: bool):
        rng = np.random.default_rng(0)
        st = WindowedSfM(K, 640, 480, None, loop_params(Config()))
        st.poses = {0: poses[0]}
        if not provisional:
            monkeypatch.setattr(st, "_provisional_points", lambda f: [])
        X_old = np.c_[rng.uniform(-1.2, -0.6, 20), rng.uniform(-0.5, 0.5, 20), rng.uniform(1.5, 2.5, 20)]
        X_new = np.c_[rng.uniform(-0.8, 1.2, 200), rng.uniform(-0.6, 0.6, 200), rng.uniform(1.0, 3.0, 200)]
        tracks = {}
        for X, old in ((X_old, True), (X_new, False)):
            for x in X:
                lm = st._new_landmark(False)
                lm.X = x.copy() if old else None
                vis = np.arange(n) < 4 if old else np.ones(n, bool)
                pts = np.array([sfm.project_points(K, T, x[None])[0][0] for T in poses]) + rng.normal(0, 0.3, (n, 2))
                tracks[lm.id] = (pts, vis)
                for t in np.flatnonzero(vis):
                    st._add_obs(lm, int(t), pts[t])
        st._resect_window(list(range(n)), tracks)
        return st

    st = window(provisional=True)
    assert sorted(st.poses) == list(range(n))
    for t in range(1, n):
        R_err = st.poses[t][:3, :3] @ poses[t][:3, :3].T
        assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.3
        assert np.linalg.norm(_centers([st.poses[t]])[0] - _centers([poses[t]])[0]) < 0.5 * step_m
    assert sum(lm.X is not None for lm in st.landmarks.values()) == 20
    assert sorted(window(provisional=False).poses) == [0, 1, 2, 3]


def test_the_initialisation_uses_the_corners_and_not_the_unconfirmed_fruits():
    """Seed 3 with emulator boxes (not a fixture row): the first window's essential matrix, from corners and the
    fruits' observations (box centres of a detector's boxes, jittering by pixels, against its 1 px threshold), had
    frame 6 turned by 2.9 degrees and its translation 9.5 degrees off: the map never recovered (ATE 19-20 % of the
    path, 81 frames without a pose). From the corners alone: 0.43 and 1.0 degrees at frame 7, ATE 0.75 %. Here:
    a camera moving 1.5 cm per frame past 60 corners (0.3 px tracking noise) and 40 fruits (3 px box-centre
    noise): the pair's pose is within 0.5 degrees (rotation) and 2.5 degrees (translation direction) of the truth,
    and no fruit gets a point from the initialisation."""
    from fruittrack.config import Config
    from fruittrack.monocular.loop import WindowedSfM
    from fruittrack.monocular.pipeline import loop_params

    n = 8
    poses = []
    for k in range(n):
        T = np.eye(4)
        T[:3, 3] = -np.array([0.015 * k, 0.0, 0.0])
        poses.append(T)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        st = WindowedSfM(K, 640, 480, None, loop_params(Config()))
        st.init_ref = 0
        X_corner = np.c_[rng.uniform(-0.5, 0.5, 60), rng.uniform(-0.4, 0.4, 60), rng.uniform(0.5, 1.5, 60)]
        X_fruit = np.c_[rng.uniform(-0.5, 0.5, 40), rng.uniform(-0.4, 0.4, 40), rng.uniform(0.5, 1.0, 40)]
        for X, fruit, noise_px in ((X_corner, False, 0.3), (X_fruit, True, 3.0)):
            for x in X:
                lm = st._new_landmark(fruit)
                for f in range(n):
                    st._add_obs(lm, f, sfm.project_points(K, poses[f], x[None])[0][0] + rng.normal(0, noise_px, 2))
        st.cont = {lid: None for lid in st.landmarks}
        st._try_initialize(list(range(n)))
        assert st.initialized and st.init_pair[0] == 0
        b = st.init_pair[1]
        R_err = st.poses[b][:3, :3] @ poses[b][:3, :3].T
        assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.5
        t, t_true = st.poses[b][:3, 3], poses[b][:3, 3]
        assert np.degrees(np.arccos(t @ t_true / np.linalg.norm(t) / np.linalg.norm(t_true))) < 2.5
        assert all(lm.X is None for lm in st.landmarks.values() if lm.fruit)
        assert sum(lm.X is not None for lm in st.landmarks.values()) >= Config().monocular.init_min_points


def test_two_view_refinement_brings_a_minimal_sample_model_back_to_the_truth():
    """RANSAC keeps the model of its best minimal sample. Here a model turned by 1.1 degrees and a translation 5
    degrees off (5 px rms on 150 tracks with 0.3 px noise) comes back to within 0.1 degree and 1 degree of the
    truth in 15 evaluations; the baseline stays 1 and every inlier is kept. (scipy's Huber loss of 2 px, the
    bundle adjustment's, did not move it: 5.3 -> 5.6 px rms in 50 evaluations.)"""
    rng = np.random.default_rng(1)
    X = np.c_[rng.uniform(-0.6, 0.6, 150), rng.uniform(-0.4, 0.4, 150), rng.uniform(0.8, 2.0, 150)]
    T_b = np.eye(4)
    T_b[:3, :3] = sfm.rotvec_to_R(np.array([0.0, np.radians(0.5), 0.0]))
    T_b[:3, 3] = -T_b[:3, :3] @ np.array([0.1, 0.0, 0.0])
    pa = sfm.project_points(K, np.eye(4), X)[0] + rng.normal(0, 0.3, (150, 2))
    pb = sfm.project_points(K, T_b, X)[0] + rng.normal(0, 0.3, (150, 2))
    off = np.eye(4)
    off[:3, :3] = sfm.rotvec_to_R(np.array([np.radians(1.0), 0.0, np.radians(0.5)]))  # 5 px rms
    T_off = off @ T_b
    t_dir = sfm.rotvec_to_R(np.array([0.0, 0.0, np.radians(5.0)])) @ T_b[:3, 3]
    T_off[:3, 3] = t_dir / np.linalg.norm(t_dir)
    X_off = np.array([sfm.triangulate(K, [np.eye(4), T_off], np.stack([pa[i], pb[i]])) for i in range(150)])
    res = sfm.refine_two_view(K, pa, pb, sfm.TwoViewResult(T_off, X_off, np.ones(150, bool)), 1.0, 15)
    R_err = res.T_b_from_a[:3, :3] @ T_b[:3, :3].T
    assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.1
    t, t_true = res.T_b_from_a[:3, 3], T_b[:3, 3]
    assert abs(np.linalg.norm(t) - 1) < 1e-9
    assert np.degrees(np.arccos(t @ t_true / np.linalg.norm(t_true))) < 1.0
    assert res.inliers.all()


def test_only_confirmed_fruits_carry_the_poses():
    from fruittrack.config import Config
    from fruittrack.monocular.loop import WindowedSfM
    from fruittrack.monocular.pipeline import loop_params

    cfg = Config()
    st = WindowedSfM(K, 640, 480, None, loop_params(cfg))
    lm = st._new_landmark(True)
    lm.boxes = {f: np.zeros(4) for f in range(cfg.monocular.min_frames_per_fruit - 1)}
    assert not st._carries_poses(lm)
    lm.boxes[99] = np.zeros(4)
    assert st._carries_poses(lm)
    lm.loose = True
    assert not st._carries_poses(lm) and st._carries_poses(st._new_landmark(False))


def test_track_video_cli_limits_blas_to_one_thread_unless_the_user_chose(monkeypatch):
    pytest.importorskip("threadpoolctl")
    from threadpoolctl import threadpool_info

    from fruittrack.cli import one_blas_thread

    for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.delenv(v, raising=False)
    before = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    with one_blas_thread():
        inside = [i for i in threadpool_info() if i["user_api"] == "blas"]
        assert len(inside) >= 2 and all(i["num_threads"] == 1 for i in inside)  # numpy's and scipy's OpenBLAS
    after = {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}
    assert all(after[k] == n for k, n in before.items())
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    with one_blas_thread():
        assert {i["filepath"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == after
