"""Synthetic glasshouse rows with full ground truth: ``simulate(out, cfg, sessions=2, seed=0, ...)``.

Writes ``OUT/session_0``, ``OUT/session_1``, ... in the sequence layout of the README (Input), plus
``OUT/contact_sheet.png``, ``OUT/config.yaml`` (the resolved configuration) and ``OUT/scene.json`` (the scene
variant, its settings and the fruit depth gate of the row, see :mod:`fruittrack.simulation.variants`). Each session
folder holds:

``rgb/``, ``depth/`` (uint16 mm), ``instances_masks/`` (uint16 fruit ids, 0 = background; the same id is the same
fruit in every frame and every session, back-row fruits included), ``params.yaml`` (640x480, fx = fy = 615, principal
point at the image centre, extrinsics = base_from_camera), ``gt_poses.txt`` (KITTI world_from_base, first pose =
identity; ``poses.txt`` is the same trajectory, standing in for the robot's odometry),
``gt_T_scene_from_world.txt`` (4x4: the session's world frame, i.e. its first base frame, in the common scene
frame; session k's poses in session 0's world are ``inv(S_0) @ S_k @ pose``), ``gt_fruits.csv``
(``id,x,y,z,diameter_m,color,status`` in the session's world frame; status present / new / harvested, harvested rows
at their last position of the previous session), ``gt_visibility.csv`` (``id,row,frames_visible,max_pixels``; row 0
is the row of interest, 1 the row behind), and ``gt_map.ply`` + ``gt_labels.txt`` (points on the surfaces seen inside
the dataset depth gate, voxel-subsampled, in the world frame, one instance id per point, 0 = background).

Frames and the scene are described in :mod:`fruittrack.simulation.scene`, rendering and sensor noise in
:mod:`fruittrack.simulation.render`. ``diameter_m`` is the mean of the fruit's three bounding-box extents in its
own frame; (x, y, z) is the centre of that box.
"""

from __future__ import annotations

import copy
import logging
import math
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from ..errors import ConfigError, OutputError
from ..geometry import voxel_keys

log = logging.getLogger(__name__)

__all__ = ["simulate", "REGIMES", "SCENES"]

# Mean fruit displacement between sessions (Lobefaro et al. 2025, Table V: 2.95, 4.44, 4.88 cm on row 3; 17.64 cm on
# row 4).
REGIMES = {"easy": 0.03, "hard": 0.17}
DEPTH_SCALE = 1000.0
# Named scenes of ``simulate(scene=...)`` (see simulation/variants.py; kept here so that the CLI imports no numpy).
SCENES = ("default", "random", "independent", "far_wall", "no_back_row", "other_row")


def _seed_key(seed: int) -> int:
    return int(seed) % (2**63)


def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng([_seed_key(seed), *keys])


def validate(sim, sessions: int, frames: Optional[int], regime: Optional[str]) -> None:
    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise ConfigError(msg)

    need(isinstance(sessions, int) and sessions >= 1, f"sessions: expected an integer >= 1, got {sessions!r}")
    need(frames is None or (isinstance(frames, int) and frames >= 1),
         f"frames: expected an integer >= 1 or none, got {frames!r}")
    need(regime in (None, *REGIMES), f"regime: expected one of {', '.join(REGIMES)}, got {regime!r}")
    for name in ("row_length_m", "plant_spacing_m", "speed_mps", "fps", "focal_px", "camera_distance_m",
                 "fruit_min_diameter_m", "plant_height_m", "leaf_min_length_m", "camera_height_m"):
        need(getattr(sim, name) > 0, f"simulation.{name}: expected a positive number, got {getattr(sim, name)!r}")
    need(sim.width >= 16 and sim.height >= 16, f"simulation.width/height: expected >= 16 pixels, got "
                                                f"{sim.width}x{sim.height}")
    need(sim.fruit_min_diameter_m <= sim.fruit_max_diameter_m,
         "simulation.fruit_min_diameter_m: expected <= fruit_max_diameter_m")
    need(sim.leaf_min_length_m <= sim.leaf_max_length_m, "simulation.leaf_min_length_m: expected <= leaf_max_length_m")
    need(sim.pot_height_m >= 0 and sim.pot_height_m < sim.plant_height_m,
         "simulation.pot_height_m: expected >= 0 and below plant_height_m")
    need(sim.fruit_min_height_m <= sim.fruit_max_height_m,
         "simulation.fruit_min_height_m: expected <= fruit_max_height_m")
    need(sim.fruits_per_plant >= 0, "simulation.fruits_per_plant: expected >= 0")
    need(sim.leaves_per_plant >= 0, "simulation.leaves_per_plant: expected >= 0")
    for name in ("harvest_fraction", "new_fraction", "depth_hole_fraction", "depth_edge_hole_probability",
                 "leaf_redraw_fraction"):
        v = getattr(sim, name)
        need(0.0 <= v <= 1.0, f"simulation.{name}: expected a fraction in [0, 1], got {v!r}")
    for name in ("displacement_m", "growth_fraction", "ripening_per_session", "start_offset_m", "color_noise_std",
                 "depth_noise_base_m", "depth_noise_quadratic_per_m", "jitter_height_m", "jitter_lateral_m",
                 "gt_map_voxel_size_m", "leaf_motion_scale"):
        need(getattr(sim, name) >= 0, f"simulation.{name}: expected >= 0, got {getattr(sim, name)!r}")
    need(sim.gt_map_voxel_size_m > 0, "simulation.gt_map_voxel_size_m: expected a positive number")
    if sim.second_row:
        need(sim.second_row_distance_m > sim.camera_distance_m + 0.3,
             "simulation.second_row_distance_m: expected at least 0.3 m beyond camera_distance_m")
    need(sim.plant_height_m > sim.fruit_min_height_m, "simulation.plant_height_m: expected above fruit_min_height_m")
    if sim.far_wall_distance_m is not None:
        behind = max(sim.camera_distance_m, sim.second_row_distance_m if sim.second_row else 0.0)
        need(sim.far_wall_distance_m > behind + 0.3,
             "simulation.far_wall_distance_m: expected at least 0.3 m beyond the last row, or none")
    need(sim.start_heading_recovery_m is None or sim.start_heading_recovery_m > 0,
         "simulation.start_heading_recovery_m: expected a positive distance or none")


def default_frames(sim) -> int:
    """Frames to drive the whole row at speed_mps and fps."""
    return int(math.ceil(sim.row_length_m / (sim.speed_mps / sim.fps))) + 1


def simulate(out: Path, cfg, sessions: int = 2, seed: int = 0, frames: Optional[int] = None,
             regime: Optional[str] = None, contact_sheet: bool = True, overwrite: bool = False,
             progress: Optional[Callable[[int, int], None]] = None, scene: str = "default") -> list[Path]:
    """Render ``sessions`` sessions of one synthetic row into ``out``; returns the session folders.

    ``scene``: one of SCENES (simulation/variants.py); ``random`` draws the scene's settings from ``seed``. They
    are laid over ``cfg.simulation`` and written to ``config.yaml``; ``scene.json`` holds them with the depth gate
    that holds the row's fruits. For a scene other than ``default`` that gate also becomes the resolved
    ``dataset.depth_min_m``/``depth_max_m`` (which bounds gt_map.ply).
    The output appears atomically: an interrupted or failed run leaves no ``out`` folder (or the old one).
    """
    from ..config import dump_yaml
    from ..io import atomic_output_dir, write_text_atomic
    from .variants import apply_scene, scene_settings

    cfg = copy.deepcopy(cfg)
    if scene not in SCENES:
        raise ConfigError(f"scene: expected one of {', '.join(SCENES)}, got {scene!r}")
    cfg.simulation = apply_scene(cfg.simulation, scene, seed)
    sim = cfg.simulation
    validate(sim, sessions, frames, regime)
    if regime is not None:
        sim.displacement_m = REGIMES[regime]
    cfg.seed = int(seed)
    n_frames = int(frames) if frames is not None else default_frames(sim)
    out = Path(out)
    total = sessions * n_frames
    log.info("simulating %d session(s) x %d frames into %s (seed %d, displacement %.3f m)", sessions, n_frames, out,
             seed, sim.displacement_m)
    info = {"scene": scene, "seed": int(seed), "sessions": sessions, "frames": n_frames, "regime": regime,
            "settings": scene_settings(scene, seed)}
    with atomic_output_dir(out, overwrite) as stage:
        try:
            sheets = _simulate_into(stage, cfg, sessions, seed, n_frames, contact_sheet, progress, total, info)
            if contact_sheet:
                from .contact_sheet import make_contact_sheet
                from ..io import write_png

                write_png(stage / "contact_sheet.png", make_contact_sheet(sheets))
            write_text_atomic(stage / "config.yaml", "# resolved configuration of fruittrack simulate "
                                                     f"(seed {seed}, {sessions} sessions, {n_frames} frames)\n"
                              + dump_yaml(cfg))
            import json

            write_text_atomic(stage / "scene.json", json.dumps(info, indent=2) + "\n")
        except OSError as e:
            raise OutputError(f"{out}: cannot write the simulated sessions ({e.strerror or e})") from None
    return [out / f"session_{k}" for k in range(sessions)]


def session_states(sim, seed: int, sessions: int):
    """The row and, per session, (state, previous state or None, fruits harvested since the previous session).

    Exactly what :func:`simulate` renders for (simulation config, seed): tests rebuild the true fruit meshes with it
    (``scene.fruit_mesh``; scene frame, map with gt_T_scene_from_world.txt). With later_sessions_other_row the
    later sessions stand in another row: :func:`session_rows` gives each session's.
    """
    rows, out = _sessions(sim, seed, sessions)
    return rows[0], out


def session_rows(sim, seed: int, sessions: int) -> list:
    """Each session's row (plants, pots, stems: its static parts); the same row unless later_sessions_other_row."""
    return _sessions(sim, seed, sessions)[0]


def _sessions(sim, seed: int, sessions: int):
    from . import scene as sc

    row = sc.generate_row(sim, _rng(seed, 1))
    state = row.state
    rows, out = [row], [(state, None, [])]
    next_id = max([f.id for f in state.fruits], default=0) + 1
    for k in range(1, sessions):
        if k == 1 and sim.later_sessions_other_row:
            # Another row: other plants at another spacing (its own random stream), all its fruits new; every
            # fruit of the first session is gone.
            other = copy.deepcopy(sim)
            other.plant_spacing_m = 1.3 * sim.plant_spacing_m
            row = sc.generate_row(other, _rng(seed, 6))
            for f in row.state.fruits:
                f.id += next_id - 1
                f.born_session = 1
            new, harvested = sc.SceneState(1, row.state.fruits, row.state.leaves), list(state.fruits)
        else:
            new, harvested = sc.evolve(row, state, _rng(seed, 2, k), next_id)
        next_id = max([next_id - 1] + [f.id for f in new.fruits]) + 1
        rows.append(row)
        out.append((new, state, harvested))
        state = new
    return rows, out


def _simulate_into(stage: Path, cfg, sessions: int, seed: int, n_frames: int, contact_sheet: bool,
                   progress, total: int, info: dict) -> list:
    from . import scene as sc
    from .render import NoiseModel, Renderer
    from .variants import fruit_depth_gate

    sim = cfg.simulation
    rows, evolution = _sessions(sim, seed, sessions)
    width, height, K = sc.intrinsics(sim)
    T_base_cam = sc.base_from_camera(sim)
    noise = NoiseModel.from_config(sim)
    statics = {id(r): sc.static_parts(r) for r in rows}
    trajectories = [sc.trajectory(sim, n_frames, _rng(seed, 3, k), sc.start_offset(sim, _rng(seed, 4, k), k))
                    for k in range(sessions)]
    # The frames rendered, and a nominal pass along the whole row (so that a run of a few frames gets the gate of
    # the whole row, too).
    nominal = np.tile(np.eye(4), (int(math.ceil((rows[0].x_range[1] - rows[0].x_range[0]) / 0.05)) + 1, 1, 1))
    nominal[:, 0, 3] = rows[0].x_range[0] + 0.05 * np.arange(len(nominal))
    fruits = [s[0].fruits for s in evolution]
    gate = fruit_depth_gate(sim, fruits + fruits, [P @ T_base_cam for P in trajectories]
                            + [nominal @ T_base_cam] * len(fruits), width, height, K)
    info["depth_gate"] = gate
    if info["scene"] != "default" and gate["suggested_depth_max_m"] is not None:
        cfg.dataset.depth_min_m = gate["suggested_depth_min_m"]
        cfg.dataset.depth_max_m = gate["suggested_depth_max_m"]
        log.info("dataset depth gate of this scene: %.2f-%.2f m", cfg.dataset.depth_min_m, cfg.dataset.depth_max_m)
    info["dataset_depth_gate_m"] = [cfg.dataset.depth_min_m, cfg.dataset.depth_max_m]
    sheets = []
    done = 0
    for k, (state, prev_state, harvested) in enumerate(evolution):
        poses_scene = trajectories[k]
        T_scene_world = poses_scene[0].copy()
        renderer = Renderer(statics[id(rows[k])] + sc.dynamic_parts(state), width, height, K)
        log.debug("session %d: %d fruits, %d parts, %d triangles", k, len(state.fruits), renderer.n_parts,
                  renderer.n_triangles)
        folder = stage / f"session_{k}"
        writer = _SessionWriter(folder, cfg, K, width, height, T_base_cam, T_scene_world)
        sample_at = set(np.linspace(0, n_frames - 1, min(4, n_frames)).round().astype(int).tolist())
        try:
            for i in range(n_frames):
                T_scene_cam = poses_scene[i] @ T_base_cam
                r = renderer.render(T_scene_cam)
                writer.frame(i, r, noise, _rng(seed, 5, k, i), renderer, T_scene_cam, contact_sheet and i in sample_at)
                done += 1
                if progress is not None:
                    progress(done, total)
        except BaseException:
            writer.abort()
            raise
        writer.finish(poses_scene, state, prev_state, harvested, k)
        if sim.mot_files:
            from .mot_gt import write_mot_files

            write_mot_files(folder, cfg)  # MOTChallenge gt/det (track-video)
        sheets.append(writer.samples)
    return sheets


class _SessionWriter:
    """Frames and ground truth of one session."""

    def __init__(self, folder: Path, cfg, K, width, height, T_base_cam, T_scene_world):
        from ..io import Camera, write_params

        self.folder = folder
        self.cfg = cfg
        folder.mkdir(parents=True)
        self.camera = Camera(width, height, K, T_base_cam, DEPTH_SCALE)
        write_params(folder / "params.yaml", self.camera,
                     "fruittrack simulate: RealSense D435i-like colour camera; extrinsics = base_from_camera "
                     "(base: x along the row, z up)")
        self.T_scene_world = T_scene_world
        self.T_world_scene = np.linalg.inv(T_scene_world)
        self.vox = _VoxelAccumulator(cfg.simulation.gt_map_voxel_size_m)
        self.visible_frames: dict[int, int] = {}
        self.max_pixels: dict[int, int] = {}
        self.gate = (cfg.dataset.depth_min_m, cfg.dataset.depth_max_m)
        from concurrent.futures import ThreadPoolExecutor

        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fruittrack-sim-writer")
        self.pending: list = []
        self.samples: list = []

    def _wait(self, keep: int) -> None:
        while len(self.pending) > keep:
            self.pending.pop(0).result()

    def abort(self) -> None:
        """Stop the writer thread without raising its errors (the caller is already failing)."""
        for f in self.pending:
            f.cancel()
        self.pool.shutdown(wait=True)
        self.pending = []

    def close(self) -> None:
        """Wait for the frames in flight (raising their errors) and stop the writer thread."""
        try:
            self._wait(0)
        finally:
            for f in self.pending:
                f.cancel()
            self.pending = []
            self.pool.shutdown(wait=True)

    def frame(self, i: int, r, noise, rng: np.random.Generator, renderer, T_scene_cam: np.ndarray,
              keep_sample: bool) -> None:
        """Queue frame i: sensor noise, PNGs and ground-truth bookkeeping run in the (single) writer thread while
        the next frame renders; at most two frames are in flight. Sequential, so the output is deterministic."""
        self._wait(1)
        self.pending.append(self.pool.submit(self._frame, i, r, noise, rng, renderer, T_scene_cam, keep_sample))

    def _frame(self, i: int, r, noise, rng, renderer, T_scene_cam: np.ndarray, keep_sample: bool) -> None:
        from ..io import write_frame

        rgb, depth = noise.apply(r, rng)
        write_frame(self.folder, f"{i:06d}", rgb, depth, DEPTH_SCALE, r.instance_ids)
        if keep_sample:
            self.samples.append((rgb, depth, r.instance_ids))
        counts = np.bincount(r.instance_ids.ravel())
        for fid in np.flatnonzero(counts[1:]) + 1:
            fid = int(fid)
            self.visible_frames[fid] = self.visible_frames.get(fid, 0) + 1
            self.max_pixels[fid] = max(self.max_pixels.get(fid, 0), int(counts[fid]))
        # Ground-truth map: exact surface points inside the depth gate, every 2nd pixel of every 2nd frame (the
        # robot moves 1.3 cm per frame, so every surface is still seen many times).
        if i % 2:
            return
        d = r.depth_m[::2, ::2]
        sel = (d >= self.gate[0]) & (d <= self.gate[1])
        if sel.any():
            T = self.T_world_scene @ T_scene_cam
            pts = renderer.points_cam(r.depth_m, 2)[sel].astype(np.float64)
            pts = pts @ T[:3, :3].T + T[:3, 3]
            colors = np.clip(np.rint(r.rgb[::2, ::2][sel] * 255), 0, 255).astype(np.uint8)
            self.vox.add(pts, r.instance_ids[::2, ::2][sel], colors)

    def finish(self, poses_scene: np.ndarray, state, prev_state, harvested: list, k: int) -> None:
        from ..io import format_kitti_poses

        self.close()
        poses_world = np.einsum("ij,fjk->fik", self.T_world_scene, poses_scene)
        poses_world[0] = np.eye(4)
        text = format_kitti_poses(poses_world)
        (self.folder / "gt_poses.txt").write_text(text)
        (self.folder / "poses.txt").write_text(text)
        (self.folder / "gt_T_scene_from_world.txt").write_text(
            "".join(" ".join(f"{v:.12g}" for v in row) + "\n" for row in self.T_scene_world))
        prev_ids = {f.id for f in prev_state.fruits} if prev_state is not None else set()
        lines = ["id,x,y,z,diameter_m,color,status"]
        for f in sorted(state.fruits, key=lambda f: f.id):
            c = self.T_world_scene[:3, :3] @ f.center + self.T_world_scene[:3, 3]
            status = "new" if (k > 0 and f.id not in prev_ids) else "present"
            lines.append(f"{f.id},{c[0]:.6f},{c[1]:.6f},{c[2]:.6f},{f.diameter_m:.6f},{f.color_name},{status}")
        for f in sorted(harvested, key=lambda f: f.id):
            c = self.T_world_scene[:3, :3] @ f.center + self.T_world_scene[:3, 3]
            lines.append(f"{f.id},{c[0]:.6f},{c[1]:.6f},{c[2]:.6f},{f.diameter_m:.6f},{f.color_name},harvested")
        (self.folder / "gt_fruits.csv").write_text("\n".join(lines) + "\n")
        rows = {f.id: f.row for f in state.fruits}
        vis = ["id,row,frames_visible,max_pixels"]
        for fid in sorted(rows):
            vis.append(f"{fid},{rows[fid]},{self.visible_frames.get(fid, 0)},{self.max_pixels.get(fid, 0)}")
        (self.folder / "gt_visibility.csv").write_text("\n".join(vis) + "\n")
        pts, labels, colors = self.vox.result()
        write_ply(self.folder / "gt_map.ply", pts, colors)
        (self.folder / "gt_labels.txt").write_text("".join(f"{int(v)}\n" for v in labels))


class _VoxelAccumulator:
    """First point per voxel, fruit points winning over background ones; deterministic order (by voxel key)."""

    def __init__(self, voxel: float):
        self.voxel = float(voxel)
        self.keys = np.zeros(0, np.int64)
        self.pts = np.zeros((0, 3), np.float64)
        self.labels = np.zeros(0, np.int64)
        self.colors = np.zeros((0, 3), np.uint8)
        self.pending: list = []
        self.n_pending = 0

    def add(self, pts: np.ndarray, labels: np.ndarray, colors: np.ndarray) -> None:
        self.pending.append((pts, labels.astype(np.int64), colors))
        self.n_pending += len(pts)
        if self.n_pending > 2_000_000:
            self._merge()

    def _merge(self) -> None:
        if not self.pending:
            return
        pts = np.concatenate([self.pts] + [p for p, _, _ in self.pending])
        labels = np.concatenate([self.labels] + [lab for _, lab, _ in self.pending])
        colors = np.concatenate([self.colors] + [c for _, _, c in self.pending])
        self.pending, self.n_pending = [], 0
        keys = voxel_keys(pts, self.voxel)  # floor(p / voxel), as the labelled map
        order = np.lexsort((np.arange(len(keys)), labels == 0, keys))
        keys_sorted = keys[order]
        first = np.ones(len(order), bool)
        first[1:] = keys_sorted[1:] != keys_sorted[:-1]
        sel = order[first]
        self.keys, self.pts, self.labels, self.colors = keys[sel], pts[sel], labels[sel], colors[sel]

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self._merge()
        return self.pts, self.labels, self.colors


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY with float32 x y z and uchar red green blue (readable by Open3D)."""
    n = len(points)
    header = ("ply\nformat binary_little_endian 1.0\ncomment fruittrack simulate ground-truth map\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["r"], rec["g"], rec["b"] = colors[:, 0], colors[:, 1], colors[:, 2]
    Path(path).write_bytes(header.encode("ascii") + rec.tobytes())
