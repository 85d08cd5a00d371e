"""The pipelines: compose the stages into ``map`` (one session, seed 000 Sec. III-A to III-C) and ``associate``
(a later session on a reference map, Sec. III-D to III-F). Each run writes one output folder atomically.
"""

from __future__ import annotations

import json
import logging
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .config import Config, dump_yaml, resolve
from .errors import AlignmentError, ConfigError, InputError
from .geometry import depth_to_points, invert, stride_offset, transform
from .instances import observe_instances, paint_labels
from .io import Sequence, atomic_output_dir, read_label_png, write_label_png
from .mapping import VoxelLabelMap, apply_lut
from .tracking import median_hue_deg
from .outputs import FruitTable, MapProducts, read_map_output, write_map_products

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None] | None


class StageTimer:
    def __init__(self):
        self.total_s: dict[str, float] = defaultdict(float)

    def __call__(self, stage: str):
        timer = self

        class _T:
            def __enter__(self_inner):
                self_inner.t0 = time.perf_counter()

            def __exit__(self_inner, *exc):
                timer.total_s[stage] += time.perf_counter() - self_inner.t0

        return _T()

    def ms_per_frame(self, frames: int) -> dict:
        return {k: round(1000 * v / max(frames, 1), 3) for k, v in self.total_s.items()}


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


@dataclass
class SessionRun:
    poses: np.ndarray  # (F,4,4) world_from_base
    voxel_map: VoxelLabelMap
    frame_ids: list  # per frame: provisional ids present in its mask
    timer: StageTimer
    odometry_failures: int
    seconds: float
    far_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (K,3) world, beyond the fruit gate
    odometry_log: dict = field(default_factory=dict)  # per frame: ok, fitness, rmse_m (lists)
    gate_only: bool = False  # the ICP registered within the fruit gate (config.resolve)


def corrupt_depth(depth_m: np.ndarray, sigma_m: float, invalid_fraction: float, seed: int, frame: int) -> np.ndarray:
    """The depth-noise ablation of seed 000 (Table VI): Gaussian noise on valid pixels, clipped to
    [0, max depth], then a random fraction of pixels invalid. Deterministic per (seed, frame)."""
    rng = np.random.default_rng([seed, frame, 7])
    valid = depth_m > 0
    out = depth_m.astype(np.float32).copy()
    if sigma_m > 0:
        out[valid] += rng.normal(0.0, sigma_m, int(valid.sum())).astype(np.float32)
        out = np.clip(out, 0.0, float(depth_m.max()) if depth_m.size else 0.0)
    if invalid_fraction > 0:
        out[rng.random(out.shape) < invalid_fraction] = 0.0
    return out


def prefetched(load: Callable[[int], tuple], n: int, ahead: int, timer: StageTimer | None = None):
    """Yield ``load(0) .. load(n-1)`` in order; with ``ahead > 0`` a worker thread computes the next ``ahead``
    items while the caller works on the current one (image decoding, numpy and onnxruntime release the GIL)."""
    if ahead <= 0:
        for i in range(n):
            yield load(i)
        return
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fruittrack-prefetch")
    pending: deque = deque()
    try:
        for i in range(min(ahead, n)):
            pending.append(pool.submit(load, i))
        for i in range(n):
            fut = pending.popleft()
            if i + ahead < n:
                pending.append(pool.submit(load, i + ahead))
            t0 = time.perf_counter()
            item = fut.result()
            if timer is not None:
                timer.total_s["wait"] += time.perf_counter() - t0
            yield item
    finally:
        for fut in pending:
            fut.cancel()
        pool.shutdown(wait=True, cancel_futures=True)


def _make_odometry(cfg: Config, T_init: np.ndarray, gate_only: bool, camera):
    """The odometry, the maximum depth of the points it registers and its map voxel."""
    from .odometry import icp_depth_range_m, icp_voxel_sizes_m, make_odometry

    return (make_odometry(cfg, T_init, gate_only, camera), icp_depth_range_m(cfg, gate_only)[1],
            icp_voxel_sizes_m(cfg, gate_only)[0])


def frame_points(depth_m: np.ndarray, cam, cfg: Config, frame: int, depth_max_m: float, stride: int | None = None):
    """``points_base (N,3)``, ``v``, ``u`` of one frame's pixels every ``stride`` (default ``dataset.image_stride``)
    with depth in (depth_min_m, depth_max_m), and the mask ``(N,)`` of those inside the fruit gate
    (``dataset.depth_max_m``), which alone enter the map."""
    d = cfg.dataset
    stride = d.image_stride if stride is None else stride
    if stride < 1:
        raise ConfigError(f"dataset.image_stride and odometry.image_stride must be at least 1, got {stride}")
    offset = stride_offset(frame, stride) if d.stride_jitter else (0, 0)
    pts, vs, us = depth_to_points(depth_m, cam.K, cam.T_base_from_cam, stride, d.depth_min_m, depth_max_m, offset)
    return pts, vs, us, depth_m[vs, us] < d.depth_max_m


def icp_stride(cfg: Config) -> int:
    """Pixel stride of the ICP's points: ``odometry.image_stride``, never denser than the map's."""
    return max(cfg.dataset.image_stride, cfg.odometry.image_stride)


def run_session(seq: Sequence, masks_out: Path, cfg: Config, tracker, T_world_from_base0: np.ndarray,
                static_points_world: np.ndarray | None = None, progress: Progress = None,
                reference=None, gate_only: bool = False) -> SessionRun:
    """Per frame: segment, estimate the pose, compute fruit centroids, give ids, integrate into the voxel map.

    Poses come from ICP against the local map (Sec. III-A) or from poses.txt (``odometry.mode: given``). The ICP
    pose, not the pre-ICP guess of the authors' code, places the centroids: it is the better estimate. The points
    the ICP registers beyond the fruit gate are kept apart (``far_points``, one per ICP voxel): a later session
    registers against them too. ``gate_only``: register within the fruit gate (a reference without far points).
    ``reference``: a :class:`~fruittrack.registration.ReferenceTracker` that turns each odometry pose into the
    reference's world frame (a later session); ``static_points_world`` also enter every frame's ICP.
    """
    from .segmentation import make_segmenter

    d = cfg.dataset
    cam = seq.camera
    segmenter = make_segmenter(cfg.segmentation, seq)
    given = cfg.odometry.mode == "given"
    if given:
        if seq.poses is None:
            raise InputError(seq.root / "poses.txt", "missing; odometry.mode 'given' needs one pose per frame")
        T_align = T_world_from_base0 @ invert(seq.poses[0])
        odometry, icp_max_m, icp_voxel_m, stride_icp = None, d.depth_max_m, cfg.mapping.voxel_size_m, d.image_stride
    else:
        stride_icp = icp_stride(cfg)
        from .odometry import make_feature_motion

        odometry, icp_max_m, icp_voxel_m = _make_odometry(cfg, T_world_from_base0, gate_only, cam)
        features = make_feature_motion(cfg, cam)  # None unless odometry.initial_guess is "features"
        if static_points_world is not None and len(static_points_world):
            odometry.add_static_points(static_points_world)
    vmap = VoxelLabelMap(cfg.mapping.voxel_size_m)
    far_map = VoxelLabelMap(icp_voxel_m) if icp_max_m > d.depth_max_m else None
    timer = StageTimer()
    poses, frame_ids, failures = [], [], 0
    odo_log: dict = defaultdict(list)
    masks_out.mkdir(parents=True, exist_ok=True)
    n = len(seq)
    t_start = time.perf_counter()

    def load(i: int):
        with timer("read"):
            frame = seq.frame(i)
            if d.noise_sigma_m > 0 or d.noise_invalid_fraction > 0:
                frame.depth_m = corrupt_depth(frame.depth_m, d.noise_sigma_m, d.noise_invalid_fraction, cfg.seed, i)
        with timer("segmentation"):
            return frame, segmenter(frame)

    for i, (frame, det) in enumerate(prefetched(load, n, d.prefetch_frames, timer)):
        with timer("points"):
            pts_base, vs, us, gate = frame_points(frame.depth_m, cam, cfg, i, icp_max_m, stride_icp)
        with timer("odometry"):
            if given:
                T = T_align @ seq.poses[i]
            else:
                guess = None
                if features is not None:
                    delta = features.estimate(frame.rgb, frame.depth_m)
                    guess = None if delta is None or not odometry.poses else odometry.last_pose @ delta
                res = odometry.register_frame(pts_base, T_guess=guess, depth_m=frame.depth_m[vs, us])
                T = res.T_world_from_base
                failures += 0 if res.ok else 1
                for key, value in (("ok", res.ok), ("fitness", round(res.fitness, 4)),
                                   ("rmse_m", round(res.rmse_m, 5))):
                    odo_log[key].append(value)
        if reference is not None:
            with timer("registration"):
                T = reference.pose(i, T, pts_base[res.source_idx] if not given else pts_base[::8])
        poses.append(T)
        if far_map is not None and not gate.all():
            with timer("mapping"):
                far = transform(T, pts_base[~gate])
                far_map.integrate(far, np.zeros((len(far), 3), np.uint8), np.zeros(len(far), np.int64))
        if stride_icp == d.image_stride:
            pts_base, vs, us = pts_base[gate], vs[gate], us[gate]
        else:  # a denser map than the ICP's points
            with timer("points"):
                pts_base, vs, us, _ = frame_points(frame.depth_m, cam, cfg, i, d.depth_max_m)
        with timer("tracking"):
            obs, keep = observe_instances(det, frame.depth_m, cam.K, T, cam.T_base_from_cam, i, d.depth_min_m,
                                          d.depth_max_m, cfg.tracking.centroid, frame.rgb)
            ids = tracker.step(obs)
            labels_img = paint_labels(obs.masks, ids, det.scores[keep], frame.depth_m.shape, obs.windows)
        with timer("mapping"):
            vmap.integrate(transform(T, pts_base), frame.rgb[vs, us], labels_img[vs, us])
        with timer("write"):
            write_label_png(masks_out / f"{frame.stem}.png", labels_img)
        frame_ids.append(np.unique(ids))
        if progress:
            progress(i + 1, n)
    far_points = far_map.extract()[0] if far_map is not None else np.zeros((0, 3))
    return SessionRun(np.array(poses).reshape(-1, 4, 4), vmap, frame_ids, timer, failures,
                      time.perf_counter() - t_start, far_points, dict(odo_log), gate_only)


def _relabel_outputs(run: SessionRun, lut: dict, seq: Sequence, masks_out: Path) -> None:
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


def _fruit_table(groups: dict) -> FruitTable:
    """One row per final fruit id from the tracks that carry it."""
    ids = sorted(groups)
    if not ids:
        return FruitTable.empty()
    rows, hues = [], []
    for fid in ids:
        tracks = groups[fid]
        hues.append(median_hue_deg([c for t in tracks for c in t.colors]))
        obs = np.concatenate([np.asarray(t.observations) for t in tracks])
        diam = np.concatenate([np.asarray(t.diameters) for t in tracks])
        full = np.concatenate([np.asarray(t.complete_view) for t in tracks])
        ok = np.isfinite(diam) & (full if (full & np.isfinite(diam)).any() else True)
        rows.append((fid, np.median(obs, axis=0), len(obs), min(t.first_frame for t in tracks),
                     max(t.last_frame for t in tracks), float(np.median(diam[ok])) if ok.any() else float("nan")))
    return FruitTable(np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows]),
                      np.array([r[2] for r in rows], np.int64), np.array([r[3] for r in rows], np.int64),
                      np.array([r[4] for r in rows], np.int64), np.array([r[5] for r in rows]),
                      np.array(hues, dtype=np.float64))


def _open_sequence(path: Path, cfg: Config) -> Sequence:
    """Any supported recording (``dataloaders.open_sequence``), after the cheap checks of ``fruittrack check``."""
    from .dataloaders import open_from_config
    from .dataloaders.check import preflight

    seq = open_from_config(path, cfg)
    if cfg.input.preflight:
        preflight(seq, cfg)
    return seq


def _finish_outputs(stage: Path, run: SessionRun, seq: Sequence, fruits: FruitTable, cfg: Config,
                    result_extra: dict, out: Path, picture: bool = True) -> RunResult:
    points, colors, labels = run.voxel_map.extract()
    if len(fruits) == 0:
        log.warning("%s: no fruit was found in any frame; writing an empty map", seq.root)
    with run.timer("outputs"):
        write_map_products(stage, MapProducts(points, colors, labels, run.poses, list(seq.stems), fruits,
                                              {"far_points": run.far_points.astype(np.float32)}))
        (stage / "config.yaml").write_text(dump_yaml(cfg, resolve(cfg, run.gate_only)))
        if picture:
            from .io import write_png
            from .visualize import View, render_map

            view = View.from_poses(run.poses @ seq.camera.T_base_from_cam)
            write_png(stage / "map.png", render_map(points, labels, view, colors))
    result = RunResult(out, len(seq), len(fruits), run.seconds, run.timer.ms_per_frame(len(seq)),
                       run.odometry_failures, {**result_extra, "derived": resolve(cfg, run.gate_only)})
    (stage / "summary.json").write_text(json.dumps(result.summary(), indent=2) + "\n")
    return result


def run_map(seq_dir: Path, out: Path, cfg: Config, overwrite: bool = False, progress: Progress = None) -> RunResult:
    """``fruittrack map``: one session to an instance-labelled map (Sec. III-A to III-C)."""
    from .tracking import merge_fragments, make_tracker

    check_run_outputs(out, cfg, overwrite, ("the input sequence SEQ", seq_dir))
    seq = _open_sequence(Path(seq_dir), cfg)
    tracker = make_tracker(cfg.tracking)
    with atomic_output_dir(out, overwrite) as stage:
        run = run_session(seq, stage / "masks", cfg, tracker, np.eye(4), progress=progress)
        tracks = list(tracker.book.tracks.values())
        with run.timer("finalize"):
            lut = merge_fragments(tracks, cfg.tracking.gate_m) if cfg.tracking.merge_fragments else {}
            _relabel_outputs(run, lut, seq, stage / "masks")
        groups: dict = defaultdict(list)
        for t in tracks:
            groups[lut.get(t.id, t.id)].append(t)
        extra = {"tracks_joined": len(lut)}
        result = _finish_outputs(stage, run, seq, _fruit_table(groups), cfg, extra, Path(out))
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
    from .odometry import icp_voxel_sizes_m

    v = icp_voxel_sizes_m(cfg, gate_only)[0]
    return 4.0 * v, 2.0 * v, v


def bootstrap_submaps(seq: Sequence, cfg: Config, gate_only: bool):
    """The first stretch of a session mapped by odometry alone, yielded each time it has grown by
    ``alignment.bootstrap_m`` of travel (up to ``bootstrap_max_m``, at most ``bootstrap_max_frames`` frames, and once
    more at the end of the session): ``(points_odom (N,3), near (N,), frames used, fruit_centroids_odom (K,3))``.

    ``points_odom`` are the ICP's source points of each frame at its pose, in the session's own world frame;
    ``near`` marks those inside the fruit gate (the row itself); ``fruit_centroids_odom`` is every fruit observation
    of those frames (Sec. III-B), the evidence that tells a plant spacing apart where the static structure
    repeats."""
    from .odometry import make_feature_motion
    from .segmentation import make_segmenter

    segmenter = make_segmenter(cfg.segmentation, seq)
    d = cfg.dataset
    a = cfg.alignment
    odo, icp_max_m, _ = _make_odometry(cfg, np.eye(4), gate_only, seq.camera)
    features = make_feature_motion(cfg, seq.camera)
    clouds, near, fruit_obs, travel, last = [], [], [], 0.0, None
    n = min(len(seq), max(1, a.bootstrap_max_frames))
    next_m, yielded = a.bootstrap_m, 0

    def submap(used: int):
        nonlocal yielded
        yielded = used
        fruits = np.concatenate(fruit_obs) if fruit_obs else np.zeros((0, 3))
        return np.concatenate(clouds), np.concatenate(near), used, fruits

    for i in range(n):
        depth = seq.read_depth(i)
        pts, vs, us, gate = frame_points(depth, seq.camera, cfg, i, icp_max_m, icp_stride(cfg))
        guess = None
        if features is not None:
            delta = features.estimate(seq.read_rgb(i), depth)
            guess = None if delta is None or not odo.poses else odo.last_pose @ delta
        res = odo.register_frame(pts, T_guess=guess, depth_m=depth[vs, us])
        T = res.T_world_from_base
        clouds.append(transform(T, pts[res.source_idx]))
        near.append(gate[res.source_idx])
        frame = seq.frame(i)
        obs, _ = observe_instances(segmenter(frame), depth, seq.camera.K, T, seq.camera.T_base_from_cam, i,
                                   d.depth_min_m, d.depth_max_m, cfg.tracking.centroid, frame.rgb)
        fruit_obs.append(obs.centroids_world.reshape(-1, 3))
        travel += 0.0 if last is None else float(np.linalg.norm(T[:3, 3] - last))
        last = T[:3, 3]
        if travel >= next_m:
            yield submap(i + 1)
            if next_m + 1e-9 >= a.bootstrap_max_m:
                return
            next_m = min(next_m + a.bootstrap_m, a.bootstrap_max_m)
    if not clouds:
        yield np.zeros((0, 3)), np.zeros(0, bool), n, np.zeros((0, 3))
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
    for submap, near, n_boot, fruits_odom in bootstrap_submaps(seq, cfg, gate_only):
        try:
            found, info = bootstrap(submap, near, anchors, T_guess, settings, (0, n_boot - 1), str(seq.root),
                                    fruits_odom, ref.fruits.centroids)
        except AmbiguousAlignmentError as e:
            log.info("%s; growing the bootstrap submap", e)
            refusal = e
            continue
        if refusal is not None:
            info["grown_after_ambiguity"] = True
        return found, info
    raise refusal


def make_associator(cfg: Config, ref):
    """Factory: the 3D rule of seed 000 (Sec. III-E) or, with ``tracking.method`` centers2d / iou, the paper's
    2D baselines against the nearest reference frame (Table IV)."""
    from .association import Inter2DAssociator, InterSessionAssociator, read_reference_frames

    t = cfg.tracking
    if t.method == "centers3d":
        a = cfg.association
        return InterSessionAssociator(ref.fruits.ids, ref.fruits.centroids, a.ref_gate_m, t.gate_m, t.update,
                                      a.final_assignment, t.merge_fragments, a.adaptive_gate, a.adaptive_min_pairs,
                                      ref.fruits.hue_deg if a.ripening_order else None, a.max_hue_regress_deg,
                                      a.max_distance_ratio)
    frames = read_reference_frames(ref.root, ref.poses, ref.stems)
    return Inter2DAssociator(t.method, frames, ref.fruits.ids, t.gate_px, t.min_iou, t.update)


def run_associate(ref_dir: Path, cur_dir: Path, out: Path, cfg: Config, overwrite: bool = False,
                  progress: Progress = None) -> RunResult:
    """``fruittrack associate``: a later session registered to the reference map (registration.py), with the
    reference's fruit ids (Sec. III-D to III-F)."""
    from .io import write_png
    from .registration import AnchorMap, ReferenceTracker
    from .visualize import View, render_association

    check_run_outputs(out, cfg, overwrite, ("the reference REF", ref_dir), ("the current session CUR", cur_dir))
    ref = read_map_output(ref_dir)
    seq = _open_sequence(Path(cur_dir), cfg)
    a = cfg.alignment
    anchors_world, counts, near_world = static_anchors(ref, cfg)
    gate_only = len(ref.far_points) == 0  # the reference holds nothing beyond the gate: register within it
    settings = registration_settings(cfg)
    anchors = AnchorMap(anchors_world, anchor_voxel_sizes_m(cfg, gate_only), near_world)
    T_guess = ref.poses[0] if len(ref.poses) else np.eye(4)  # the paper's assumption: the same start
    found, boot_info = register_bootstrap(seq, cfg, gate_only, anchors, T_guess, ref)
    T_ref_from_cur = found.fit.T_target_from_source
    reference = ReferenceTracker(anchors, T_ref_from_cur, settings, found.fit.fitness, str(seq.root))
    align_info = {"method": found.method, "static_points": counts}
    assoc = make_associator(cfg, ref)
    with atomic_output_dir(out, overwrite) as stage:
        if a.anchors_in_odometry:  # the paper's coupling, from the bootstrap's alignment
            run = run_session(seq, stage / "masks", cfg, assoc, T_ref_from_cur, static_points_world=anchors_world,
                              progress=progress, gate_only=gate_only)
        else:
            run = run_session(seq, stage / "masks", cfg, assoc, np.eye(4), progress=progress, reference=reference,
                              gate_only=gate_only)
        with run.timer("finalize"):
            res = assoc.finish()
            _relabel_outputs(run, res.lut, seq, stage / "masks")
        fruits = _fruit_table(res.fruit_tracks)
        _check_matched_share(res, len(ref.fruits), len(fruits), cfg, seq.root, boot_info["frames"][1])
        (stage / "T_ref_from_cur.txt").write_text(
            "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in T_ref_from_cur))
        (stage / "associations.csv").write_text(_associations_csv(ref.fruits, fruits, res))
        n_matched = sum(1 for s in res.status.values() if s == "matched")
        health = {"bootstrap": boot_info, **reference.health(), "odometry": run.odometry_log}
        extra = {"matched": n_matched, "new": len(res.status) - n_matched, "missing": int(len(res.missing_ref_ids)),
                 "inter_session_gate_m": round(float(getattr(assoc, "gate_used_m", cfg.association.ref_gate_m)), 4),
                 "ambiguous_left_new": int(getattr(assoc, "n_ambiguous", 0)),
                 "alignment": align_info, "registration": health, "reference": str(Path(ref_dir))}
        result = _finish_outputs(stage, run, seq, fruits, cfg, extra, Path(out))
        points, colors, labels = _read_back(stage)
        ref_pos = dict(zip(ref.fruits.ids.tolist(), ref.fruits.centroids))
        matches = [(int(fid), ref_pos[int(fid)], c) for fid, c in zip(fruits.ids, fruits.centroids)
                   if res.status.get(int(fid)) == "matched" and int(fid) in ref_pos]
        view = View.from_poses(np.concatenate([ref.poses, run.poses]) @ seq.camera.T_base_from_cam)
        write_png(stage / "association.png", render_association(ref.points, ref.labels, points, labels, view,
                                                                matches, ref.colors, colors))
    return result


def _check_matched_share(res, n_ref: int, n_cur: int, cfg: Config, where: Path, boot_end: int) -> None:
    """Refuse a session whose fruits hardly meet the reference's (``association.min_matched_fraction``). Only for
    the 3D rule: the paper's 2D baselines match few fruits by design (Table IV), whatever the registration."""
    a = cfg.association
    if cfg.tracking.method != "centers3d":
        return
    n = min(n_ref, n_cur)
    matched = sum(1 for s in res.status.values() if s == "matched")
    if n >= a.min_fruits_to_judge and matched < a.min_matched_fraction * n:
        raise AlignmentError(
            f"{where}: registered to the reference from frames 0-{boot_end}, but only {matched} of {n_cur} fruits "
            f"found a reference fruit ({n_ref} in the reference; need {100 * a.min_matched_fraction:.0f}% of "
            f"{n}): another row that looks alike, or a wrong registration; set association.min_matched_fraction=0 "
            f"to accept it")


def _read_back(stage: Path):
    out = read_map_output(stage)
    return out.points, out.colors, out.labels


def _associations_csv(ref_fruits: FruitTable, cur_fruits: FruitTable, res) -> str:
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
