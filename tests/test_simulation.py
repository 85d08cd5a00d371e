"""The simulator: layout, determinism, exact ground truth, session evolution, errors and atomic output."""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path

import numpy as np
import pytest

from fruittrack.cli import main
from fruittrack.config import Config, load_config
from fruittrack.geometry import backproject, rotation_angle_deg, transform
from fruittrack.io import Sequence

open3d = pytest.importorskip("open3d")


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _fruits(session: Path) -> dict[int, dict]:
    return {int(r["id"]): r for r in csv.DictReader(open(session / "gt_fruits.csv"))}


def _visibility(session: Path) -> dict[int, dict]:
    rows = csv.DictReader(open(session / "gt_visibility.csv"))
    return {int(r["id"]): {k: int(v) for k, v in r.items()} for r in rows}


def _S(session: Path) -> np.ndarray:
    return np.loadtxt(session / "gt_T_scene_from_world.txt")


def _fruit_scene(vertices: np.ndarray, triangles: np.ndarray):
    s = open3d.t.geometry.RaycastingScene()
    s.add_triangles(open3d.core.Tensor(vertices.astype(np.float32)), open3d.core.Tensor(triangles.astype(np.uint32)))
    return s


# --------------------------------------------------------------------------------------------- layout, CLI


@pytest.mark.slow
def test_cli_writes_layout_deterministically(tmp_path, capsys):
    args = ["-q", "simulate", "--sessions", "2", "--seed", "0", "--frames", "6", "--set", "simulation.row_length_m=1.0"]
    assert main(args[:2] + [str(tmp_path / "a")] + args[2:]) == 0
    assert main(args[:2] + [str(tmp_path / "b")] + args[2:]) == 0
    out = capsys.readouterr().out
    assert f"wrote {tmp_path / 'a' / 'session_0'}" in out
    a, b = _tree_digest(tmp_path / "a"), _tree_digest(tmp_path / "b")
    assert a == b  # byte-identical, every file
    for name in ("contact_sheet.png", "config.yaml", "session_0/params.yaml", "session_1/gt_poses.txt",
                 "session_1/poses.txt", "session_1/gt_fruits.csv", "session_1/gt_map.ply", "session_1/gt_labels.txt",
                 "session_1/gt_T_scene_from_world.txt", "session_0/rgb/000000.png", "session_0/depth/000005.png",
                 "session_0/instances_masks/000005.png"):
        assert name in a, name
    assert not any(k.startswith("session_2") for k in a)
    for k in range(2):
        seq = Sequence(tmp_path / "a" / f"session_{k}")
        assert len(seq) == 6 and seq.stems[0] == "000000"
        assert (seq.camera.width, seq.camera.height) == (640, 480)
        np.testing.assert_allclose(seq.camera.K, [[615, 0, 320], [0, 615, 240], [0, 0, 1]])
        np.testing.assert_allclose(seq.gt_poses[0], np.eye(4), atol=1e-9)
        assert seq.read_depth(3).dtype == np.float32 and seq.read_mask(3).max() > 0
        # The camera looks along base +y and down; base z is up.
        z_cam_in_base = seq.camera.T_base_from_cam[:3, 2]
        assert z_cam_in_base[1] > 0.9 and z_cam_in_base[2] < 0
    cfg = load_config(tmp_path / "a" / "config.yaml")
    assert cfg.simulation.row_length_m == 1.0 and cfg.seed == 0
    # A different seed gives a different row.
    assert main(args[:2] + [str(tmp_path / "c")] + args[2:5] + ["1"] + args[6:]) == 0
    assert _tree_digest(tmp_path / "c")["session_0/gt_fruits.csv"] != a["session_0/gt_fruits.csv"]


def test_trajectory_speed_and_jitter(sim_pair_clean):
    seq = Sequence(sim_pair_clean[0])
    P = seq.gt_poses
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    assert abs(steps.mean() - 0.2 / 15) < 0.001  # 0.2 m/s at 15 frames/s
    assert steps.max() < 0.02
    assert P[-1, 0, 3] > 0.9 * 0.2 / 15 * (len(P) - 1)  # forward = base x
    # Small smooth jitter in height and heading, not zero.
    assert 0.0005 < np.ptp(P[:, 2, 3]) < 0.03
    yaw = np.degrees(np.arctan2(P[:, 1, 0], P[:, 0, 0]))
    assert 0.05 < np.ptp(yaw) < 3.0


def test_sessions_start_offset(sim_pair_clean):
    S0, S1 = _S(sim_pair_clean[0]), _S(sim_pair_clean[1])
    rel = np.linalg.inv(S0) @ S1
    sim = Config().simulation
    assert 0.3 * sim.start_offset_m < np.linalg.norm(rel[:2, 3]) < 3 * sim.start_offset_m + 0.02
    assert 0.3 * sim.start_offset_deg < rotation_angle_deg(rel[:3, :3]) < 2 * sim.start_offset_deg + 1.0
    # Both world frames keep z up.
    for S in (S0, S1):
        assert S[2, 2] > 0.999


def test_portrait(tmp_path):
    from fruittrack.simulation import simulate

    cfg = Config()
    cfg.simulation.portrait = True
    cfg.simulation.row_length_m = 0.5
    (s,) = simulate(tmp_path / "p", cfg, sessions=1, seed=3, frames=2, contact_sheet=False)
    seq = Sequence(s)
    assert (seq.camera.width, seq.camera.height) == (480, 640)
    assert seq.read_rgb(0).shape == (640, 480, 3)
    np.testing.assert_allclose(seq.camera.K[:2, 2], [240, 320])
    # Still looking along base +y at the row.
    assert seq.camera.T_base_from_cam[1, 2] > 0.9


# --------------------------------------------------------------------------------------------- exact ground truth


def test_backprojection_lands_on_fruit_surface(sim_pair_clean):
    """Noise off: fruit pixels back-projected with gt_poses, extrinsics and K lie on that fruit's true mesh."""
    from fruittrack.simulation import scene as sc
    from fruittrack.simulation import session_states
    from conftest import SIM_SEED, small_sim_config

    _, states = session_states(small_sim_config(False).simulation, SIM_SEED, 2)
    checked = 0
    for k, session in enumerate(sim_pair_clean):
        seq = Sequence(session)
        S = _S(session)
        fruits = {f.id: f for f in states[k][0].fruits}
        scenes = {}
        for i in range(0, len(seq), 15):
            depth, labels = seq.read_depth(i), seq.read_mask(i)
            T = S @ seq.gt_poses[i] @ seq.camera.T_base_from_cam
            for fid in np.unique(labels[labels > 0]):
                v, u = np.nonzero((labels == fid) & (depth > 0))
                assert len(u) == (labels == fid).sum()  # no holes without noise
                p = transform(T, backproject(u.astype(float), v.astype(float), depth[v, u], seq.camera.K))
                if fid not in scenes:
                    scenes[fid] = _fruit_scene(*sc.fruit_mesh(fruits[int(fid)]))
                dist = scenes[fid].compute_distance(open3d.core.Tensor(p.astype(np.float32))).numpy()
                assert dist.max() < 0.01, (k, i, fid, dist.max())
                assert np.median(dist) < 0.001  # only the 1 mm depth quantisation remains
                checked += 1
    assert checked > 50


def test_noisy_depth_is_close_but_not_exact(sim_pair, sim_pair_clean):
    a, b = Sequence(sim_pair[0]), Sequence(sim_pair_clean[0])
    d, c = a.read_depth(10), b.read_depth(10)
    both = (d > 0) & (c > 0) & (c < 1.0)
    err = d[both] - c[both]
    assert 0.0008 < err.std() < 0.006  # sigma = 1 mm + 2.5 mm/m^2 z^2 (+ quantisation)
    assert abs(np.median(err)) < 0.001
    holes = ((d == 0) & (c > 0)).mean()
    assert 0.01 < holes < 0.15  # random holes and holes at depth jumps
    assert not ((c == 0) & (d > 0)).any()  # without noise, 0 only where no surface was hit
    # Colour noise: the same pixel differs between the noisy and the clean render.
    assert np.abs(a.read_rgb(10).astype(int) - b.read_rgb(10).astype(int)).mean() > 1.0
    # The noisy and clean runs share the scene and trajectory.
    np.testing.assert_array_equal(a.gt_poses, b.gt_poses)
    np.testing.assert_array_equal(a.read_mask(10), b.read_mask(10))


def test_back_row_beyond_gate_front_row_inside(sim_pair_clean):
    seq = Sequence(sim_pair_clean[0])
    vis = _visibility(sim_pair_clean[0])
    rows = {fid: v["row"] for fid, v in vis.items()}
    front, back = [], []
    for i in range(0, len(seq), 10):
        depth, labels = seq.read_depth(i), seq.read_mask(i)
        for fid in np.unique(labels[labels > 0]):
            d = depth[labels == fid]
            (back if rows[int(fid)] == 1 else front).append(d)
    assert len(back) > 20 and len(front) > 10
    assert min(d.min() for d in back) > 1.0  # beyond the 0.4-1.0 m gate
    assert all(0.4 < np.median(d) < 1.0 for d in front)
    assert sum(v["frames_visible"] > 0 for v in vis.values() if v["row"] == 1) > 5


def test_gt_map_matches_fruit_surfaces(sim_pair_clean):
    from fruittrack.simulation import scene as sc
    from fruittrack.simulation import session_states
    from conftest import SIM_SEED, small_sim_config

    session = sim_pair_clean[1]
    pcd = open3d.io.read_point_cloud(str(session / "gt_map.ply"))
    pts = np.asarray(pcd.points)
    labels = np.loadtxt(session / "gt_labels.txt", dtype=np.int64)
    assert len(pts) == len(labels) > 1000
    assert (labels == 0).sum() > (labels > 0).sum() > 200  # fruits and some background
    vis = _visibility(session)
    ids = set(np.unique(labels[labels > 0]).tolist())
    assert ids and all(vis[i]["row"] == 0 for i in ids)  # the row of interest only (depth gate)
    _, states = session_states(small_sim_config(False).simulation, SIM_SEED, 2)
    fruits = {f.id: f for f in states[1][0].fruits}
    Sinv = np.linalg.inv(_S(session))
    for fid in sorted(ids)[:8]:
        v, t = sc.fruit_mesh(fruits[fid])
        dist = _fruit_scene(transform(Sinv, v), t).compute_distance(
            open3d.core.Tensor(pts[labels == fid].astype(np.float32))).numpy()
        assert dist.max() < 0.01


# --------------------------------------------------------------------------------------------- sessions


def test_ids_harvest_new_between_sessions(sim_pair_clean):
    s0, s1 = sim_pair_clean
    f0, f1 = _fruits(s0), _fruits(s1)
    assert list(csv.reader(open(s1 / "gt_fruits.csv")))[0] == ["id", "x", "y", "z", "diameter_m", "color", "status"]
    assert {r["status"] for r in f0.values()} == {"present"}
    status = {fid: r["status"] for fid, r in f1.items()}
    harvested = {i for i, s in status.items() if s == "harvested"}
    new = {i for i, s in status.items() if s == "new"}
    present = {i for i, s in status.items() if s == "present"}
    assert harvested and new and present
    assert harvested | present == set(f0)  # every old fruit is either still there or harvested
    assert min(new) > max(f0)  # new ids above all previous ones
    # Harvested fruits never appear in the later session; every id in its masks is a current fruit.
    seq = Sequence(s1)
    seen = set()
    for i in range(0, len(seq), 3):
        seen |= set(np.unique(seq.read_mask(i)).tolist())
    seen.discard(0)
    assert not seen & harvested
    assert seen <= present | new and seen & present and seen & new
    # Fruits grow and ripen (colour names move toward yellow/orange/red).
    grow = [float(f1[i]["diameter_m"]) / float(f0[i]["diameter_m"]) for i in present]
    assert 1.0 <= min(grow) and 1.03 < np.mean(grow) < 1.2
    assert all(0.05 <= float(r["diameter_m"]) <= 0.13 for r in f0.values())
    ripe0 = np.mean([f0[i]["color"] != "green" for i in present])
    ripe1 = np.mean([f1[i]["color"] != "green" for i in present])
    assert ripe1 > ripe0


def test_same_id_same_fruit_across_sessions(sim_pair_clean):
    """A fruit's id agrees between sessions: the pixels with that id in session 1, mapped into session 0's world,
    lie near the session-0 fruit of the same id (moved by the between-session displacement only)."""
    s0, s1 = sim_pair_clean
    f0 = _fruits(s0)
    T01 = np.linalg.inv(_S(s0)) @ _S(s1)
    seq = Sequence(s1)
    checked = 0
    for i in range(0, len(seq), 20):
        depth, labels = seq.read_depth(i), seq.read_mask(i)
        T = T01 @ seq.gt_poses[i] @ seq.camera.T_base_from_cam
        for fid in np.unique(labels[labels > 0]):
            fid = int(fid)
            if fid not in f0 or (labels == fid).sum() < 200:
                continue
            v, u = np.nonzero(labels == fid)
            c = transform(T, backproject(u.astype(float), v.astype(float), depth[v, u], seq.camera.K)).mean(0)
            c0 = np.array([float(f0[fid][k]) for k in "xyz"])
            assert np.linalg.norm(c - c0) < 0.25
            checked += 1
    assert checked >= 5


def _displacements(s0: Path, s1: Path) -> np.ndarray:
    f0, f1 = _fruits(s0), _fruits(s1)
    S0, S1 = _S(s0), _S(s1)
    out = []
    for fid, r in f1.items():
        if r["status"] == "present":
            a = transform(S0, np.array([[float(f0[fid][k]) for k in "xyz"]]))
            b = transform(S1, np.array([[float(r[k]) for k in "xyz"]]))
            out.append(np.linalg.norm(a - b))
    return np.array(out)


def test_displacement_regimes(sim_pair_clean, tmp_path):
    from fruittrack.simulation import simulate

    easy = _displacements(*sim_pair_clean)
    assert len(easy) > 50
    assert 0.025 < easy.mean() < 0.035  # default 0.03 (Lobefaro et al. 2025, Table V: 2.95 +- 2.77 cm)
    assert 0.5 * easy.mean() < easy.std() < 1.1 * easy.mean()
    cfg = Config()
    cfg.simulation.row_length_m = 3.0
    paths = simulate(tmp_path / "hard", cfg, sessions=2, seed=5, frames=1, regime="hard", contact_sheet=False)
    hard = _displacements(*paths)
    assert len(hard) > 100
    assert 0.15 < hard.mean() < 0.19  # Lobefaro et al. 2025, Table V row 4: 17.64 +- 13.47 cm
    assert load_config(paths[0].parent / "config.yaml").simulation.displacement_m == pytest.approx(0.17)
    paths = simulate(tmp_path / "easy", cfg, sessions=2, seed=5, frames=1, regime="easy", contact_sheet=False)
    assert 0.025 < _displacements(*paths).mean() < 0.035


def test_static_parts_never_move(sim_pair_clean):
    """Pots, stems, pipes and floor are the same in both sessions (the stable features for the alignment)."""
    s0, s1 = sim_pair_clean
    a, b = Sequence(s0), Sequence(s1)
    # Render-level check: map session 1's first frame's background pixels below the lowest fruit zone into
    # session 0's world; they must coincide with session 0's geometry at the same place (pot tops, stems, floor).
    from fruittrack.simulation import scene as sc
    from fruittrack.simulation import session_states
    from conftest import SIM_SEED, small_sim_config

    sim = small_sim_config(False).simulation
    row, states = session_states(sim, SIM_SEED, 2)
    static = sc.static_parts(row)
    pots = [p for p in static if p.kind in ("pot", "stem", "pipe")]
    v = np.concatenate([p.vertices for p in pots])
    offs = np.cumsum([0] + [len(p.vertices) for p in pots])[:-1]
    t = np.concatenate([p.triangles + o for p, o in zip(pots, offs)])
    scene = _fruit_scene(v, t)
    for seq, S in ((a, _S(s0)), (b, _S(s1))):
        depth, labels = seq.read_depth(0), seq.read_mask(0)
        T = S @ seq.gt_poses[0] @ seq.camera.T_base_from_cam
        vv, uu = np.nonzero((depth > 0) & (depth < 0.75) & (labels == 0))
        p = transform(T, backproject(uu.astype(float), vv.astype(float), depth[vv, uu], seq.camera.K))
        p = p[p[:, 2] < 0.33]  # pots are below the fruit zone (fruits from 0.3 m)
        dist = scene.compute_distance(open3d.core.Tensor(p.astype(np.float32))).numpy()
        assert len(p) > 500 and np.median(dist) < 0.002


# --------------------------------------------------------------------------------------------- errors, atomicity


@pytest.mark.parametrize("args, code, needle", [
    (["--sessions", "0"], 2, "sessions"),
    (["--frames", "0"], 2, "frames"),
    (["--regime", "medium"], 2, "regime"),
    (["--set", "simulation.row_length_m=-1"], 1, "simulation.row_length_m"),
    (["--set", "simulation.harvest_fraction=2"], 1, "simulation.harvest_fraction"),
    (["--set", "simulation.nope=1"], 1, "unknown setting"),
])
def test_bad_arguments_one_line_errors(tmp_path, capsys, args, code, needle):
    out = tmp_path / "out"
    assert main(["simulate", str(out), "--frames", "2"] + args) == code
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and not out.exists()
    last = err.splitlines()[-1]  # click prints its usage lines before the one error line of usage errors
    assert needle in last and last.startswith("Error:" if code == 2 else "fruittrack: error:")


def test_unwritable_and_existing_outputs(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["simulate", str(blocker / "sub"), "--frames", "1", "--sessions", "1"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("fruittrack: error:") and str(blocker) in err and len(err.splitlines()) == 1
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "keep.txt").write_text("x")
    assert main(["simulate", str(existing), "--frames", "1", "--sessions", "1"]) == 1
    err = capsys.readouterr().err.strip()
    assert "--overwrite" in err and len(err.splitlines()) == 1
    assert (existing / "keep.txt").exists()
    args = ["-q", "simulate", str(existing), "--frames", "1", "--sessions", "1", "--overwrite",
            "--set", "simulation.row_length_m=0.5"]
    assert main(args) == 1  # --overwrite replaces only a folder fruittrack wrote
    assert "not written by fruittrack" in capsys.readouterr().err and (existing / "keep.txt").exists()
    (existing / "keep.txt").unlink()
    assert main(args) == 0 and main(args) == 0  # an empty folder, then its own output
    assert (existing / "session_0" / "rgb" / "000000.png").exists()


def test_interrupted_run_leaves_nothing(tmp_path):
    from fruittrack.simulation import simulate

    cfg = Config()
    cfg.simulation.row_length_m = 0.5

    def progress(done, total):
        assert total == 2 * 4
        if done == 6:  # in the second session
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate(tmp_path / "out", cfg, sessions=2, seed=0, frames=4, progress=progress)
    assert list(tmp_path.iterdir()) == []  # no OUT, no staging folder


def test_contact_sheet(tmp_path):
    from fruittrack.io import read_image
    from fruittrack.simulation import simulate

    cfg = Config()
    cfg.simulation.row_length_m = 0.5
    simulate(tmp_path / "cs", cfg, sessions=2, seed=0, frames=3)
    img = read_image(tmp_path / "cs" / "contact_sheet.png")
    assert img.shape[1] == 3 * 320 and img.shape[0] >= 2 * 3 * 240
    assert img.std() > 20
