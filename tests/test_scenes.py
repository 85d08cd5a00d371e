"""Scene variation of the simulator (``simulate --scene``): the random draw, the named variants, the default scene
unchanged, the far wall, leaf redrawing, the heading recovery and the fruit depth gate."""

from __future__ import annotations

import csv
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from fruittrack.cli import main
from fruittrack.config import Config, load_config
from fruittrack.errors import ConfigError
from fruittrack.geometry import backproject, transform
from fruittrack.io import Sequence

pytest.importorskip("open3d")


def tiny(row_length_m: float = 0.8, noise: bool = True) -> Config:
    """160x120 images with the 640x480 camera's field of view (focal scaled by 1/4)."""
    cfg = Config()
    s = cfg.simulation
    s.row_length_m, s.width, s.height, s.focal_px, s.noise = row_length_m, 160, 120, 153.75, noise
    return cfg


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def _points_scene(seq: Sequence, S: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
    depth, labels = seq.read_depth(i), seq.read_mask(i)
    v, u = np.nonzero(depth > 0)
    T = S @ seq.gt_poses[i] @ seq.camera.T_base_from_cam
    return transform(T, backproject(u.astype(float), v.astype(float), depth[v, u], seq.camera.K)), labels[v, u]


# --------------------------------------------------------------------------------------------- the random draw


def test_random_draw_is_a_pure_function_of_the_seed_within_the_ranges():
    from fruittrack.simulation.variants import draw_random_scene

    draws = [draw_random_scene(s) for s in range(300)]
    assert draws[17] == draw_random_scene(17) and draws[0] == draw_random_scene(0)
    assert len({json.dumps(d, sort_keys=True) for d in draws}) == 300  # different seeds, different scenes
    col = {k: [d[k] for d in draws] for k in draws[0]}
    for key, lo, hi in (("camera_distance_m", 0.4, 0.9), ("camera_height_m", 0.5, 1.0), ("speed_mps", 0.1, 0.4),
                        ("start_offset_m", 0.0, 0.5), ("start_offset_deg", 0.0, 20.0),
                        ("leaf_redraw_fraction", 0.0, 1.0), ("plant_spacing_m", 0.25, 0.6),
                        ("leaves_per_plant", 15, 60), ("second_row_distance_m", 1.2, 3.5)):
        v = np.array(col[key], float)
        assert lo <= v.min() and v.max() <= hi, key
        assert v.max() - v.min() > 0.8 * (hi - lo), key  # the draw covers its range
    assert set(col["fps"]) == {6.0, 10.0, 15.0, 30.0}
    assert set(col["floor"]) == {"default", "white_foil", "concrete", "soil"}
    assert 0.1 < 1 - np.mean(col["second_row"]) < 0.3 and 0.6 < np.mean(col["pipes"]) < 0.9
    # The next row stands at least 0.5 m behind the front row.
    assert all(d["second_row_distance_m"] >= d["camera_distance_m"] + 0.5 - 1e-12 for d in draws)
    assert all(d["start_heading_recovery_m"] == 1.0 for d in draws)


def test_unknown_scene_is_refused(tmp_path, capsys):
    from fruittrack.simulation import simulate

    with pytest.raises(ConfigError, match="scene"):
        simulate(tmp_path / "x", tiny(), sessions=1, frames=1, scene="nope")
    assert main(["simulate", str(tmp_path / "y"), "--frames", "1", "--scene", "nope"]) == 2
    assert "nope" in capsys.readouterr().err and not (tmp_path / "y").exists()


@pytest.mark.parametrize("item, needle", [
    ("simulation.leaf_redraw_fraction=1.5", "leaf_redraw_fraction"),
    ("simulation.far_wall_distance_m=1.0", "far_wall_distance_m"),
    ("simulation.start_heading_recovery_m=0", "start_heading_recovery_m"),
    ("simulation.floor=marble", "simulation.floor"),
])
def test_bad_scene_settings_one_line_errors(tmp_path, capsys, item, needle):
    assert main(["simulate", str(tmp_path / "o"), "--frames", "1", "--set", item]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and err.startswith("fruittrack: error:")


# --------------------------------------------------------------------------------------------- the default scene


# Computed with the simulator before scene variation existed (commit dc270e7): the default scene must not change.
PINNED = {
    (0, "gt_fruits.csv"): "1f5a0cf66c007b40", (0, "gt_poses.txt"): "27223fc44ed190fa",
    (0, "gt_visibility.csv"): "b563e74d8412aeb0", (0, "gt_labels.txt"): "5a79a599456d6ca0",
    (1, "gt_fruits.csv"): "c323319bc72dcd2f",
    (1, "gt_poses.txt"): "018a8ad31bf712bb", (1, "gt_visibility.csv"): "346e615d6efc4e96",
    (1, "gt_labels.txt"): "67b92016cd0674e1", (1, "gt_T_scene_from_world.txt"): "937643aa32c5eac3",
    (0, 2, "rgb"): "1e93dbcd6d58d1e5", (0, 2, "mask"): "d0a8db26f9f19fc1",
    (1, 0, "rgb"): "6e8fae92e52d8b5d", (1, 0, "mask"): "ed09c0b0a2d6cc70",
}
# Ray-cast depths and the surface points built from them differ in the last bits between CPUs (Embree's SIMD
# paths: the byte pins made on an Intel Xeon failed on an AMD EPYC for these four and held for the rest): pinned by
# count and sum, to a tolerance far below any change of the scene.
PINNED_SUMS = {(0, "gt_map.ply"): (2049, [263.6076, 1093.4395, 937.5396]),
               (1, "gt_map.ply"): (2682, [242.1911, 1532.5057, 1222.536]),
               (0, 2, "depth"): (13456, [16427.625]), (1, 0, "depth"): (13820, [16549.355])}


def test_default_scene_unchanged(tmp_path):
    from fruittrack.simulation import simulate

    out = tmp_path / "d"
    # in a process of its own: what a user's `fruittrack simulate` gets (inside the test session, other tests'
    # library state changed one rendered frame's colour: noted as a weakness, not pinned here)
    import subprocess
    import sys

    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); from test_scenes import tiny; "
            f"from fruittrack.simulation import simulate; "
            f"simulate({str(out)!r}, tiny(), sessions=2, seed=7, frames=3, regime='hard', contact_sheet=False)")
    subprocess.run([sys.executable, "-c", code], check=True)
    for key, want in PINNED.items():
        seq_dir = out / f"session_{key[0]}"
        if len(key) == 2:
            got = _sha((seq_dir / key[1]).read_bytes())
        else:
            seq = Sequence(seq_dir)
            a = {"rgb": seq.read_rgb, "depth": seq.read_depth, "mask": seq.read_mask}[key[2]](key[1])
            got = _sha(np.ascontiguousarray(a).tobytes())
        assert got == want, key
    for key, (n, sums) in PINNED_SUMS.items():
        seq_dir = out / f"session_{key[0]}"
        if len(key) == 2:
            import open3d as o3d

            values = np.asarray(o3d.io.read_point_cloud(str(seq_dir / key[1])).points)
        else:
            d = Sequence(seq_dir).read_depth(key[1])
            values = d[d > 0][:, None]
        assert abs(len(values) - n) <= 0.001 * n, key
        np.testing.assert_allclose(values.sum(axis=0), sums, atol=0.05, err_msg=str(key))
    info = json.loads((out / "scene.json").read_text())
    assert info["scene"] == "default" and info["settings"] == {}
    cfg = load_config(out / "config.yaml")
    assert (cfg.dataset.depth_min_m, cfg.dataset.depth_max_m) == (0.4, 1.0)  # the default scene keeps the gate
    assert info["dataset_depth_gate_m"] == [0.4, 1.0]


# --------------------------------------------------------------------------------------------- named variants


@pytest.mark.parametrize("scene", ["random", "independent", "far_wall", "no_back_row", "other_row"])
def test_named_scenes_render_and_round_trip(tmp_path, capsys, scene):
    from fruittrack.simulation.variants import scene_settings

    out = tmp_path / scene
    assert main(["-q", "simulate", str(out), "--scene", scene, "--seed", "3", "--frames", "3", "--no-contact-sheet",
                 "--set", "simulation.row_length_m=0.8", "--set", "simulation.width=160",
                 "--set", "simulation.height=120", "--set", "simulation.focal_px=153.75"]) == 0
    info = json.loads((out / "scene.json").read_text())
    want = scene_settings(scene, 3)
    assert info["scene"] == scene and info["seed"] == 3 and info["frames"] == 3 and info["settings"] == want
    cfg = load_config(out / "config.yaml")  # the resolved configuration carries the scene
    for k, v in want.items():
        assert getattr(cfg.simulation, k) == pytest.approx(v), k
    gate = info["depth_gate"]
    assert (cfg.dataset.depth_min_m, cfg.dataset.depth_max_m) == (gate["suggested_depth_min_m"],
                                                                  gate["suggested_depth_max_m"])
    assert info["dataset_depth_gate_m"] == [cfg.dataset.depth_min_m, cfg.dataset.depth_max_m]
    for k in range(2):
        seq = Sequence(out / f"session_{k}")
        assert len(seq) == 3 and seq.read_depth(2).max() > 0
    if scene == "independent":
        assert cfg.simulation.floor == "white_foil" and cfg.simulation.leaf_redraw_fraction == 1.0
        assert cfg.simulation.second_row_distance_m == 2.25
    if scene == "other_row":
        f0 = list(csv.DictReader(open(out / "session_0" / "gt_fruits.csv")))
        f1 = list(csv.DictReader(open(out / "session_1" / "gt_fruits.csv")))
        ids0 = {int(r["id"]) for r in f0}
        new = [int(r["id"]) for r in f1 if r["status"] == "new"]
        assert {int(r["id"]) for r in f1 if r["status"] == "harvested"} == ids0  # no fruit in common
        assert new and min(new) > max(ids0) and all(r["status"] != "present" for r in f1)


def test_other_row_has_other_static_parts():
    from fruittrack.simulation import session_rows

    sim = tiny().simulation
    sim.later_sessions_other_row = True
    rows = session_rows(sim, 0, 3)
    assert rows[1] is rows[2] and rows[0] is not rows[1]
    b0 = np.array([p.base[0] for p in rows[0].plants if p.row == 0])
    b1 = np.array([p.base[0] for p in rows[1].plants if p.row == 0])
    gaps = np.abs(b1[:, None] - b0[None, :]).min(axis=1)  # no plant of the other row where one stood
    assert np.median(gaps) > 0.03 and abs(np.median(np.diff(b1)) - 1.3 * np.median(np.diff(b0))) < 0.05
    sim.later_sessions_other_row = False
    rows = session_rows(sim, 0, 3)
    assert rows[0] is rows[1] is rows[2]


# --------------------------------------------------------------------------------------------- settings


def test_far_wall_appears_in_depth_at_its_distance(tmp_path):
    from fruittrack.simulation import simulate

    counts = {}
    for name, wall in (("wall", 3.5), ("open", None)):
        cfg = tiny(noise=False)
        cfg.simulation.second_row = False
        cfg.simulation.far_wall_distance_m = wall
        paths = simulate(tmp_path / name, cfg, sessions=1, seed=0, frames=2, contact_sheet=False)
        seq = Sequence(paths[0])
        p, _ = _points_scene(seq, np.loadtxt(paths[0] / "gt_T_scene_from_world.txt"), 1)
        above_floor = p[:, 2] > 0.05
        counts[name] = int((above_floor & (np.abs(p[:, 1] - 3.5) < 0.01)).sum())
        assert not (above_floor & (p[:, 1] > 3.52)).any()  # nothing behind the wall (or the empty row's floor)
    assert counts["wall"] > 200 and counts["open"] == 0


def test_leaf_redraw_fraction():
    from fruittrack.simulation import scene as sc
    from fruittrack.simulation import session_states

    def attach(state):
        return {(leaf.plant, round(float(leaf.attach[2]), 9)) for leaf in state.leaves}

    sim = tiny().simulation
    out = {}
    for frac in (0.0, 0.5, 1.0):
        sim.leaf_redraw_fraction = frac
        _, states = session_states(sim, 0, 2)
        a0, a1 = attach(states[0][0]), attach(states[1][0])
        out[frac] = (len(a0 & a1) / len(a0), len(states[0][0].leaves), len(states[1][0].leaves))
    assert out[0.0][0] == 1.0 and out[0.0][1] == out[0.0][2]  # no leaf redrawn, none added
    assert out[1.0][0] == 0.0  # every leaf drawn anew ...
    assert 0.8 < out[1.0][2] / out[1.0][1] < 1.2  # ... about as many of them
    assert 0.4 < out[0.5][0] < 0.6
    # A still canopy: no redraw and no leaf motion keeps every leaf exactly.
    sim.leaf_redraw_fraction, sim.leaf_motion_scale = 0.0, 0.0
    _, states = session_states(sim, 0, 2)
    for a, b in zip(states[0][0].leaves, states[1][0].leaves):
        np.testing.assert_array_equal(sc._leaf_mesh(a)[0], sc._leaf_mesh(b)[0])


def test_floor_appearances_and_pipes():
    from fruittrack.simulation import scene as sc

    sim = tiny().simulation
    row = sc.generate_row(sim, np.random.default_rng(0))
    shade = {}
    for floor in ("default", "white_foil", "concrete", "soil"):
        sim.floor = floor
        alb = np.array([p.albedo for p in sc.static_parts(row) if p.kind == "floor"])
        shade[floor] = (alb.mean(), alb[:, 0].std() / alb[:, 0].mean())
    assert shade["white_foil"][0] > 0.85 and shade["white_foil"][1] < 0.02  # bright, almost no texture
    assert shade["soil"][0] < 0.3 and shade["soil"][1] > shade["default"][1]
    sim.floor = "default"
    assert sum(p.kind == "pipe" for p in sc.static_parts(row)) == 3  # rail pair + growing pipe
    sim.pipes = False
    assert sum(p.kind == "pipe" for p in sc.static_parts(row)) == 0


def test_heading_recovery_straightens_the_path():
    from fruittrack.geometry import make_T
    from fruittrack.simulation import scene as sc

    sim = Config().simulation
    yaw0 = math.radians(20)
    T0 = make_T(sc._rot_z(yaw0), np.array([0.3, 0.1, 0.0]))
    n = 100  # 1.33 m at 0.2 m/s, 15 frames/s
    keep = sc.trajectory(sim, n, np.random.default_rng(1), T0)
    sim.start_heading_recovery_m = 0.5
    rec = sc.trajectory(sim, n, np.random.default_rng(1), T0)
    heading = lambda P: np.degrees(np.arctan2(P[:, 1, 0], P[:, 0, 0]))  # noqa: E731
    # The same start pose (up to the jitter, which the recovering path does not turn with the heading).
    np.testing.assert_allclose(rec[0, :3, :3], keep[0, :3, :3], atol=1e-12)
    assert np.linalg.norm(rec[0, :3, 3] - keep[0, :3, 3]) < 0.002
    assert abs(heading(keep)[-1] - 20) < 1.5  # today: the askew heading all along (and the path with it)
    assert keep[-1, 1, 3] - keep[0, 1, 3] > 0.3
    late = rec[:, 0, 3] > 0.3 + 0.5
    assert late.sum() > 50 and np.abs(heading(rec)[late]).max() < 1.5  # straightened up after 0.5 m
    assert np.ptp(rec[:, 1, 3]) < 0.02  # on a path parallel to the row


def test_depth_gate_holds_the_front_row_and_not_the_back_row(tmp_path):
    """A camera 0.9 m from the row: fruits beyond the default 1.0 m gate; the suggested gate holds them all."""
    from fruittrack.simulation import simulate

    cfg = tiny(row_length_m=1.2, noise=False)
    cfg.simulation.camera_distance_m = 0.9
    cfg.simulation.second_row_distance_m = 1.7
    paths = simulate(tmp_path / "g", cfg, sessions=2, seed=1, frames=12, regime="hard", contact_sheet=False,
                     scene="independent")
    gate = json.loads((tmp_path / "g" / "scene.json").read_text())["depth_gate"]
    lo, hi = gate["suggested_depth_min_m"], gate["suggested_depth_max_m"]
    assert gate["rows_separable"] and hi > 1.0
    front_max, back_min, n = 0.0, 9.0, 0
    for path in paths:
        rows = {int(r["id"]): int(r["row"]) for r in csv.DictReader(open(path / "gt_visibility.csv"))}
        seq = Sequence(path)
        for i in range(len(seq)):
            depth, labels = seq.read_depth(i), seq.read_mask(i)
            for fid in np.unique(labels[labels > 0]):
                d = depth[labels == fid]
                if rows[int(fid)] == 0:
                    front_max = max(front_max, float(d.max()))
                    assert d.min() >= lo
                    n += 1
                else:
                    back_min = min(back_min, float(d.min()))
    assert n > 20 and 1.0 < front_max <= hi < back_min


def test_cli_offers_every_scene():
    import click

    from fruittrack.cli import simulate_cmd
    from fruittrack.simulation import SCENES
    from fruittrack.simulation.variants import _NAMED

    opt = next(p for p in simulate_cmd.params if p.name == "scene")
    assert isinstance(opt.type, click.Choice) and tuple(opt.type.choices) == SCENES
    assert set(SCENES) == set(_NAMED) | {"random"}
