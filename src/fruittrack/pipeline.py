"""The commands that run a session: ``map`` (one session, Lobefaro et al. 2025, Sec. III-A to III-C) and
``associate`` (a later session on a reference map, Sec. III-D to III-F). Both run the session loop of
:mod:`fruittrack.session` with a tracker, then the same finishing path (:func:`finish_session`: final ids, masks
and map relabelled, the fruit table) and write one output folder atomically.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .config import Config, dump_yaml, resolve
from .errors import AlignmentError
from .fruit_size import circular_mean_hue_deg, group_by_label, measure_fruit, sphere_volume_m3
from .geometry import transform
from .io import Sequence, atomic_output_dir, read_label_png, write_label_png
from .mapping import apply_lut
from .outputs import FruitTable, MapProducts, read_map_output, write_labelled_ply, write_map_products
from .session import (IcpPoses, Progress, SessionRun, StageTimer, frame_points, icp_input, make_pose_source,
                      observe_frame, run_session)
from .tracking import SessionResult, Tracker

log = logging.getLogger(__name__)

__all__ = ["RunResult", "run_map", "run_associate", "finish_session", "relabel_outputs", "check_run_outputs",
           "run_session", "StageTimer"]


@dataclass
class RunResult:
    out: Path
    frames: int
    fruits: int
    seconds: float
    stage_ms: dict
    odometry_failures: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def summary_line(self) -> str:
        s = (f"{self.frames} frames, {self.fruits} fruits, {self.fps:.1f} frames/s -> {self.out}")
        for k, v in self.extra.items():
            if isinstance(v, (int, float, str)):
                s += f"; {k} {v}"
        return s

    def summary(self) -> dict:
        return {"frames": self.frames, "fruits": self.fruits, "seconds": round(self.seconds, 3),
                "fps": round(self.fps, 3), "stage_ms": self.stage_ms, "odometry_failures": self.odometry_failures,
                **self.extra}


def relabel_outputs(run: SessionRun, lut: dict, seq: Sequence, masks_out: Path) -> None:
    """Apply end-of-session id changes to the voxel map and to every mask that holds a changed id."""
    lut = {int(k): int(v) for k, v in lut.items() if int(k) != int(v)}
    if not lut:
        return
    run.voxel_map.relabel(lut)
    changed = np.fromiter(lut.keys(), np.int64)
    for i, ids in enumerate(run.frame_ids):
        if np.isin(ids, changed).any():
            path = masks_out / f"{seq.stems[i]}.png"
            write_label_png(path, apply_lut(read_label_png(path).astype(np.int64), lut))


def finish_session(run: SessionRun, tracker: Tracker, seq: Sequence, masks_out: Path,
                   cfg: Config) -> tuple[SessionResult, FruitTable]:
    """The one finishing path of ``map`` and ``associate``: the tracker's final ids (with each track's measured
    diameter where the tracker asks for it: the size rule of the association), applied to the map and the masks,
    and one row per final fruit from the tracks that carry its id."""
    with run.timer("finalize"):
        if getattr(tracker, "wants_sizes", False):
            res = tracker.finish(*track_diameters(run, tracker.tracks(), seq.camera.T_base_from_cam, cfg.measurement))
        else:
            res = tracker.finish()
        relabel_outputs(run, res.lut, seq, masks_out)
    return res, FruitTable.from_fruits(res.fruits())


def track_diameters(run: SessionRun, tracks: list, T_base_from_cam: np.ndarray,
                    m) -> tuple[dict[int, float], dict[int, bool]]:
    """Track id -> diameter measured as ``fruits.csv`` measures a fruit (:func:`measure_fruits` on the track's
    own map points, which carry its id until the final assignment relabels them), and whether it is an accepted
    sphere fit (quality ok)."""
    table = FruitTable.from_fruits(tracks)
    points, colors, labels = run.voxel_map.extract()
    measured = measure_fruits(table, points, colors, group_by_label(labels, table.ids),
                              run.poses @ T_base_from_cam, m)
    ids = table.ids.tolist()
    return dict(zip(ids, measured.diameter_m.tolist())), dict(zip(ids, (measured.quality == "ok").tolist()))


def _open_sequence(path: Path, cfg: Config) -> Sequence:
    """Any supported recording (``dataloaders.open_sequence``), after the cheap checks of ``fruittrack check``."""
    from .dataloaders import open_from_config
    from .dataloaders.check import preflight

    seq = open_from_config(path, cfg)
    if cfg.input.preflight:
        preflight(seq, cfg)
    return seq


def write_outputs(stage: Path, run: SessionRun, seq: Sequence, fruits: FruitTable, cfg: Config,
                  result_extra: dict, out: Path) -> tuple[RunResult, MapProducts]:
    """The map products (:mod:`fruittrack.outputs`), ``config.yaml``, ``map.png`` and ``summary.json`` of a
    session; returns the run's summary and the products as written."""
    from .io import write_png
    from .odometry.health import odometry_health
    from .visualize import View, render_map

    points, colors, labels = run.voxel_map.extract()
    if len(fruits) == 0:
        log.warning("%s: no fruit was found in any frame; writing an empty map", seq.root)
    with run.timer("measurement"):
        members = group_by_label(labels, fruits.ids)
        fruits = measure_fruits(fruits, points, colors, members, run.poses @ seq.camera.T_base_from_cam,
                                cfg.measurement)
    products = MapProducts(points, colors, labels, run.poses, list(seq.stems), fruits,
                           {"far_points": run.far_points.astype(np.float32)})
    with run.timer("outputs"):
        write_map_products(stage, products)
        if cfg.measurement.export_fruits:
            export_fruit_clouds(stage / "fruits", fruits.ids, points, colors, members)
        (stage / "config.yaml").write_text(dump_yaml(cfg, resolve(cfg, run.gate_only)))
        view = View.from_poses(run.poses @ seq.camera.T_base_from_cam)
        write_png(stage / "map.png", render_map(points, labels, view, colors))
    health = odometry_health(run.odometry_log, cfg.odometry.min_eigen_ratio, str(seq.root))
    result = RunResult(out, len(seq), len(fruits), run.seconds, run.timer.ms_per_frame(len(seq)),
                       run.odometry_failures, {**result_extra, "odometry_health": health,
                                               "derived": resolve(cfg, run.gate_only)})
    (stage / "summary.json").write_text(json.dumps(result.summary(), indent=2) + "\n")
    return result, products


def measure_fruits(fruits: FruitTable, points: np.ndarray, colors: np.ndarray, members: list,
                   T_world_from_cam: np.ndarray, m) -> FruitTable:
    """The fruit table with its measurement (:mod:`fruittrack.fruit_size`, settings ``m`` = ``cfg.measurement``):
    each fruit's sphere fit to its own map points ``points[members[k]]`` seen from the camera positions of the
    frames that saw it (``T_world_from_cam (F,4,4)``), the silhouette diameter where the fit is not trusted, the
    sphere's volume, the number of views and the circular mean hue of its points."""
    diam, quality, hue, views = [], [], [], []
    for k, idx in enumerate(members):
        frames = fruits.view_frames[k] if fruits.view_frames is not None else np.zeros(0, np.int64)
        size = measure_fruit(points[idx], T_world_from_cam[frames, :3, 3], float(fruits.diameter_m[k]), m)
        diam.append(size.diameter_m)
        quality.append(size.quality)
        hue.append(circular_mean_hue_deg(colors[idx]))
        views.append(len(frames))
    diam = np.array(diam, np.float64)
    return replace(fruits, diameter_m=diam, volume_m3=sphere_volume_m3(diam), n_views=np.array(views, np.int64),
                   quality=np.array(quality, dtype=str), hue_mean_deg=np.array(hue, np.float64))


def export_fruit_clouds(folder: Path, ids: np.ndarray, points: np.ndarray, colors: np.ndarray, members: list) -> None:
    """``fruits/<id>.ply``: each fruit's own map points with their colours, world frame (``--export-fruits``), in
    the labelled-PLY format of ``map.ply`` with the fruit's id on every point."""
    folder.mkdir(parents=True, exist_ok=True)
    for fid, idx in zip(ids.tolist(), members):
        write_labelled_ply(folder / f"{fid}.ply", points[idx], colors[idx], np.full(len(idx), fid, np.int64))


def run_map(seq_dir: Path, out: Path, cfg: Config, overwrite: bool = False, progress: Progress = None) -> RunResult:
    """``fruittrack map``: one session to an instance-labelled map (Sec. III-A to III-C)."""
    from .tracking import make_tracker

    check_run_outputs(out, cfg, overwrite, ("the input sequence SEQ", seq_dir))
    seq = _open_sequence(Path(seq_dir), cfg)
    tracker = make_tracker(cfg.tracking)
    with atomic_output_dir(out, overwrite) as stage:
        run = run_session(seq, stage / "masks", cfg, tracker, make_pose_source(cfg, seq, np.eye(4)),
                          progress=progress)
        res, fruits = finish_session(run, tracker, seq, stage / "masks", cfg)
        result, _ = write_outputs(stage, run, seq, fruits, cfg, {"tracks_joined": len(res.lut)}, Path(out))
    return result


def check_run_outputs(out: Path, cfg: Config, overwrite: bool, *inputs: tuple) -> None:
    """Before any work: a valid configuration, and an output folder that touches no input (the folders given,
    the segmentation's masks folder and model) and that ``overwrite`` may replace (see :mod:`fruittrack.safety`)."""
    from .config import validate
    from .safety import check_output_location, check_replaceable

    validate(cfg)
    s = cfg.segmentation
    check_output_location(out, [*inputs, ("the masks folder (segmentation.masks_dir)", s.masks_dir),
                                ("the model (segmentation.onnx.model_path)", s.onnx.model_path)])
    check_replaceable(out, overwrite)


# ------------------------------------------------------------------------------------------------ associate


def static_anchors(ref, cfg: Config) -> tuple[np.ndarray, dict]:
    """The reference's points that should not change between sessions (Sec. III-D): its stable band without its
    fruits (they grow and move), and what its ICP registered beyond the fruit gate (floor, pipes, the next row).
    Returns ``points_world (N,3)``, their counts, and the near part alone (the row itself, within the fruit
    gate)."""
    from .alignment import stable_mask

    a = cfg.alignment
    near = ref.points[stable_mask(ref.points, a.up_axis, a.stable_min_m, a.stable_max_m) & (ref.labels == 0)]
    far = ref.far_points[stable_mask(ref.far_points, a.up_axis, a.stable_min_m, a.stable_max_m)]
    return np.concatenate([near, far]), {"near": len(near), "far": len(far)}, near


def registration_settings(cfg: Config):
    """The registration's settings from ``cfg.alignment`` (a factory: the library takes plain values)."""
    from .registration import Settings

    a = cfg.alignment
    return Settings(check_interval_m=a.check_interval_m, submap_length_m=a.submap_length_m,
                    max_correction_m=a.max_check_correction_m, max_correction_deg=a.max_check_correction_deg,
                    max_unregistered_m=a.max_unregistered_m, min_fitness=a.min_submap_fitness,
                    min_relative_fitness=a.min_relative_fitness, min_coverage=a.min_coverage,
                    search_radius_m=a.search_radius_m, search_yaw_deg=a.search_yaw_deg,
                    search_step_m=a.search_step_m, search_yaw_step_deg=a.search_yaw_step_deg,
                    max_ambiguity=a.max_ambiguity, up_axis=a.up_axis, global_registration=a.global_registration,
                    global_voxel_size_m=a.global_voxel_size_m, ransac_max_iterations=a.ransac_max_iterations,
                    ransac_confidence=a.ransac_confidence, seed=cfg.seed)


def anchor_voxel_sizes_m(cfg: Config, gate_only: bool) -> tuple[float, float, float]:
    """Coarse to fine: 4, 2 and 1 ICP map voxels (the finest is what the odometry resolves)."""
    v = icp_input(cfg, gate_only).voxel_size_m
    return 4.0 * v, 2.0 * v, v


# The free-space test's depth images: every 2nd pixel puts an anchor's pixel within one of its own, at a quarter of
# the memory of the full image.
FREE_SPACE_DEPTH_STRIDE = 2


def bootstrap_submaps(seq: Sequence, cfg: Config, gate_only: bool):
    """The first stretch of a session mapped by odometry alone, yielded each time it has grown by
    ``alignment.bootstrap_m`` of travel (up to ``bootstrap_max_m``, at most ``bootstrap_max_frames`` frames, and once
    more at the end of the session): ``(points_odom (N,3), near (N,), frames used, fruit_centroids_odom (K,3),
    views)``.

    ``points_odom`` are the ICP's source points of each frame at its pose, in the session's own world frame;
    ``near`` marks those inside the fruit gate (the row itself); ``fruit_centroids_odom`` is every fruit observation
    of those frames (Sec. III-B), the evidence that tells a plant spacing apart where the static structure
    repeats; ``views`` (:class:`~fruittrack.registration.DepthViews`, or None with ``alignment.free_space_check``
    off) one depth image every ``free_space_view_step_m``, the free space that can tell them apart where the fruits
    cannot."""
    from .registration import DepthViews
    from .segmentation import make_segmenter

    segmenter = make_segmenter(cfg.segmentation, seq)
    a = cfg.alignment
    poses = IcpPoses(cfg, seq.camera, np.eye(4), gate_only, keep_far=False)
    clouds, near, fruit_obs, travel, last = [], [], [], 0.0, None
    view_poses, view_depths, next_view_m = [], [], 0.0
    n = min(len(seq), max(1, a.bootstrap_max_frames))
    next_m, yielded = a.bootstrap_m, 0

    def submap(used: int):
        nonlocal yielded
        yielded = used
        fruits = np.concatenate(fruit_obs) if fruit_obs else np.zeros((0, 3))
        views = None if not a.free_space_check else DepthViews(
            np.array(view_poses), np.array(view_depths), FREE_SPACE_DEPTH_STRIDE, seq.camera.K, poses.input.depth_min_m,
            poses.depth_max_m, cfg.odometry.depth_noise_base_m, cfg.odometry.depth_noise_quadratic_per_m)
        return np.concatenate(clouds), np.concatenate(near), used, fruits, views

    for i in range(n):
        frame = seq.frame(i)
        points = frame_points(frame.depth_m, seq.camera, cfg, i, poses.depth_max_m, poses.image_stride)
        T, registered = poses.pose(i, frame, points)
        clouds.append(transform(T, points.points_base[registered]))
        near.append(points.in_gate[registered])
        obs, _ = observe_frame(segmenter(frame), frame, T, i, seq.camera, cfg)
        fruit_obs.append(obs.centroids_world.reshape(-1, 3))
        travel += 0.0 if last is None else float(np.linalg.norm(T[:3, 3] - last))
        last = T[:3, 3]
        if a.free_space_check and travel >= next_view_m:
            view_poses.append(T @ seq.camera.T_base_from_cam)
            d = frame.depth_m[::FREE_SPACE_DEPTH_STRIDE, ::FREE_SPACE_DEPTH_STRIDE]
            view_depths.append(np.where(np.isfinite(d), d, 0.0).astype(np.float32))
            next_view_m = travel + a.free_space_view_step_m
        if travel >= next_m:
            yield submap(i + 1)
            if next_m + 1e-9 >= a.bootstrap_max_m:
                return
            next_m = min(next_m + a.bootstrap_m, a.bootstrap_max_m)
    if not clouds:
        yield np.zeros((0, 3)), np.zeros(0, bool), n, np.zeros((0, 3)), None
    elif yielded < n:  # the session (or bootstrap_max_frames) ended first
        yield submap(n)


def register_bootstrap(seq: Sequence, cfg: Config, gate_only: bool, anchors, T_guess: np.ndarray, ref):
    """The bootstrap registration (registration.bootstrap) of a growing first submap: where the row repeats and
    the first ``alignment.bootstrap_m`` fits in more than one place, the submap grows (more plants, more fruits)
    until one fit is unique or ``bootstrap_max_m`` is reached, then the last refusal stands."""
    from .errors import AmbiguousAlignmentError
    from .registration import bootstrap

    settings = registration_settings(cfg)
    refusal = None
    for submap, near, n_boot, fruits_odom, views in bootstrap_submaps(seq, cfg, gate_only):
        try:
            found, info = bootstrap(submap, near, anchors, T_guess, settings, (0, n_boot - 1), str(seq.root),
                                    fruits_odom, ref.fruits.centroids, views)
        except AmbiguousAlignmentError as e:
            log.info("%s; growing the bootstrap submap", e)
            refusal = e
            continue
        if refusal is not None:
            info["grown_after_ambiguity"] = True
        return found, info
    raise refusal


def run_associate(ref_dir: Path, cur_dir: Path, out: Path, cfg: Config, overwrite: bool = False,
                  progress: Progress = None) -> RunResult:
    """``fruittrack associate``: a later session registered to the reference map (registration.py, Sec. III-D),
    with the reference's fruit ids (Sec. III-E, :mod:`fruittrack.association`), mapped in the reference's frame
    (Sec. III-F: ``associations.csv`` and the two maps side by side, ``association.png``)."""
    from .association import make_associator
    from .registration import AnchorMap, ReferenceTracker

    check_run_outputs(out, cfg, overwrite, ("the reference REF", ref_dir), ("the current session CUR", cur_dir))
    ref = read_map_output(ref_dir)
    seq = _open_sequence(Path(cur_dir), cfg)
    anchors_world, counts, near_world = static_anchors(ref, cfg)
    gate_only = len(ref.far_points) == 0  # the reference holds nothing beyond the gate: register within it
    anchors = AnchorMap(anchors_world, anchor_voxel_sizes_m(cfg, gate_only), near_world)
    T_guess = ref.poses[0] if len(ref.poses) else np.eye(4)  # the paper's assumption: the same start
    found, boot_info = register_bootstrap(seq, cfg, gate_only, anchors, T_guess, ref)
    T_ref_from_cur = found.fit.T_target_from_source
    reference = ReferenceTracker(anchors, T_ref_from_cur, registration_settings(cfg), found.fit.fitness,
                                 str(seq.root))
    assoc = make_associator(cfg, ref)
    with atomic_output_dir(out, overwrite) as stage:
        if cfg.alignment.anchors_in_odometry:  # the paper's coupling, from the bootstrap's alignment
            poses, checked_by = make_pose_source(cfg, seq, T_ref_from_cur, gate_only, anchors_world), None
        else:
            poses, checked_by = make_pose_source(cfg, seq, np.eye(4), gate_only), reference
        run = run_session(seq, stage / "masks", cfg, assoc, poses, reference=checked_by, progress=progress)
        res, fruits = finish_session(run, assoc, seq, stage / "masks", cfg)
        _check_matched_share(res, len(ref.fruits), len(fruits), cfg, seq.root, boot_info["frames"][1])
        (stage / "T_ref_from_cur.txt").write_text(
            "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in T_ref_from_cur))
        (stage / "associations.csv").write_text(_associations_csv(ref.fruits, fruits, res))
        health = {"bootstrap": boot_info, **reference.health()}  # the odometry's: write_outputs
        extra = {"matched": res.n_matched, "new": len(res.status) - res.n_matched,
                 "missing": int(len(res.missing_ref_ids)),
                 "inter_session_gate_m": round(float(cfg.association.ref_gate_m if res.gate_used_m is None
                                                     else res.gate_used_m), 4),
                 "ambiguous_left_new": int(res.n_ambiguous), "shrunk_left_new": int(res.n_shrunk),
                 "alignment": {"method": found.method, "static_points": counts}, "registration": health,
                 "reference": str(Path(ref_dir))}
        result, products = write_outputs(stage, run, seq, fruits, cfg, extra, Path(out))
        _association_picture(stage / "association.png", ref, products, res, seq.camera.T_base_from_cam)
    return result


def _association_picture(path: Path, ref, products: MapProducts, res: SessionResult,
                         T_base_from_cam: np.ndarray) -> None:
    """The reference map above the current one, lines between matched fruits (:func:`visualize.render_association`),
    drawn from the products as ``map.npz`` holds them (float32 points)."""
    from .io import write_png
    from .visualize import View, render_association

    points = products.points.astype(np.float32).astype(np.float64)
    fruits = products.fruits
    ref_pos = dict(zip(ref.fruits.ids.tolist(), ref.fruits.centroids))
    matches = [(int(fid), ref_pos[int(fid)], c) for fid, c in zip(fruits.ids, fruits.centroids)
               if res.status.get(int(fid)) == "matched" and int(fid) in ref_pos]
    view = View.from_poses(np.concatenate([ref.poses, products.poses]) @ T_base_from_cam)
    write_png(path, render_association(ref.points, ref.labels, points, products.labels, view, matches, ref.colors,
                                       products.colors))


def _check_matched_share(res: SessionResult, n_ref: int, n_cur: int, cfg: Config, where: Path, boot_end: int) -> None:
    """Refuse a session whose fruits hardly meet the reference's (``association.min_matched_fraction``). Only for
    the 3D rule: the paper's 2D baselines match few fruits by design (Table IV), whatever the registration."""
    a = cfg.association
    if cfg.tracking.method != "centers3d":
        return
    n = min(n_ref, n_cur)
    matched = res.n_matched
    if n >= a.min_fruits_to_judge and matched < a.min_matched_fraction * n:
        raise AlignmentError(
            f"{where}: registered to the reference from frames 0-{boot_end}, but only {matched} of {n_cur} fruits "
            f"found a reference fruit ({n_ref} in the reference; need {100 * a.min_matched_fraction:.0f}% of "
            f"{n}): another row that looks alike, or a wrong registration; set association.min_matched_fraction=0 "
            f"to accept it")


def _associations_csv(ref_fruits: FruitTable, cur_fruits: FruitTable, res: SessionResult) -> str:
    import csv
    import io as _io

    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["id", "status", "ref_x", "ref_y", "ref_z", "cur_x", "cur_y", "cur_z", "displacement_m"])
    ref_pos = dict(zip(ref_fruits.ids.tolist(), ref_fruits.centroids))
    fmt = lambda v: f"{v:.6f}"  # noqa: E731
    for fid, c in zip(cur_fruits.ids.tolist(), cur_fruits.centroids):
        if res.status.get(fid) == "matched" and fid in ref_pos:
            r = ref_pos[fid]
            w.writerow([fid, "matched", *map(fmt, r), *map(fmt, c), fmt(float(np.linalg.norm(c - r)))])
        else:
            w.writerow([fid, "new", "", "", "", *map(fmt, c), ""])
    for fid in res.missing_ref_ids.tolist():
        r = ref_pos[fid]
        w.writerow([fid, "missing", *map(fmt, r), "", "", "", ""])
    return buf.getvalue()
