"""``run_track_video``: colour frames + per-frame boxes -> fruit tracks, camera poses and 3D fruit landmarks
(the CoTracker fruit-tracking paper), written atomically into one output folder."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from ..config import Config, dump_yaml
from ..errors import ConfigError, InputError
from ..io import atomic_output_dir

log = logging.getLogger(__name__)

KIND = "track-video"


def _check(m) -> None:
    if m.window_frames < 2:
        raise ConfigError(f"monocular.window_frames: expected >= 2, got {m.window_frames}")
    if not 1 <= m.min_visible_in_window <= m.window_frames:
        raise ConfigError("monocular.min_visible_in_window: expected 1..window_frames")
    if m.min_frames_per_fruit < 1:
        raise ConfigError("monocular.min_frames_per_fruit: expected >= 1")
    if m.scale_from != "none" and m.scale_from != "depth_first_frame" and not (m.scale_value_m or 0) > 0:
        raise ConfigError(f"monocular.scale_from {m.scale_from}: needs monocular.scale_value_m > 0")


class _Boxes:
    """Per-frame boxes from a MOTChallenge det.txt, an ONNX detect/segment model, or none."""

    def __init__(self, cfg: Config, seq: Path, det_path: Optional[Path]):
        m = cfg.monocular
        self.kind = m.boxes
        self.rows = None
        self.segmenter = None
        if self.kind == "det_file":
            from .mot_io import read_mot

            path = Path(det_path or m.det_path or (seq / "det" / "det.txt" if seq.is_dir() else ""))
            if not path.is_file():
                raise InputError(path, "missing; expected a MOTChallenge det.txt (--det FILE), or use --boxes onnx "
                                       "or --boxes none")
            self.rows = read_mot(path)
            self.path = path
            self.min_score = m.det_min_score
        elif self.kind == "onnx":
            from ..segmentation.onnx_yolo import YoloOnnxSegmenter

            o = cfg.segmentation.onnx
            self.segmenter = YoloOnnxSegmenter(o.model_path, o)

    def __call__(self, index: int, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.kind == "det_file":
            k = self.rows.in_frame(index + 1)
            k = k[self.rows.conf[k] >= self.min_score]
            return self.rows.boxes_xyxy[k], self.rows.conf[k]
        if self.kind == "onnx":
            d = self.segmenter(rgb)
            return d.boxes_xyxy.astype(np.float64), d.scores.astype(np.float64)
        return np.zeros((0, 4)), np.zeros(0)


def make_point_tracker(m):
    """Factory: the point tracker of the ``monocular`` config section (Lucas-Kanade; see point_tracker.py for the
    interface a learned ONNX tracker implements)."""
    from .point_tracker import LucasKanadeTracker

    return LucasKanadeTracker(m.lk_window_px, m.lk_levels, m.fb_threshold_px, m.lk_max_iterations, m.lk_epsilon_px,
                              m.lk_min_eigenvalue)


def loop_params(cfg: Config):
    from .loop import LoopParams

    m = cfg.monocular
    return LoopParams(m.window_frames, m.min_visible_in_window, m.min_frames_per_fruit, m.generic_points,
                      m.corner_quality, m.corner_min_distance_px, m.essential_threshold_px, m.pnp_threshold_px,
                      m.min_pnp_inliers, m.init_min_points, m.init_min_parallax_px, m.min_triangulation_angle_deg,
                      m.triangulation_max_error_px, m.ba_interval_windows, m.ba_local_windows, m.ba_loss,
                      m.ba_loss_scale_px, m.ba_max_evaluations, m.ba_final_max_evaluations, m.reidentify,
                      m.merge_fragments, m.fruit_sigma_box_fraction, m.fruits_carry_poses,
                      m.box_continuity_min_iou, m.reidentify_returning, m.returning_max_growth, int(cfg.seed))


def run_track_video(seq: Path, out: Path, cfg: Config, overwrite: bool = False,
                    progress: Optional[Callable[[int, int], None]] = None, det_path: Optional[Path] = None,
                    params: Optional[Path] = None):
    """``fruittrack track-video``: see the package docstring. Returns the pipeline's RunResult."""
    from ..pipeline import RunResult, StageTimer
    from .mot_io import ColourFrames

    m = cfg.monocular
    _check(m)
    seq, out = Path(seq), Path(out)
    frames = ColourFrames(seq, params, cfg.dataset.max_frames)
    if out.resolve() == seq.resolve():
        raise InputError(out, "is the input; choose a separate output folder")
    boxes_src = _Boxes(cfg, seq, det_path)
    timer = StageTimer()
    cam = frames.camera
    n = len(frames)
    t0 = time.perf_counter()
    pick = n // 2  # the frame of tracks.png
    if m.method == "sfm":
        result, sfm_state, track_rows, fruit_count, picture_rgb = _track_sfm(frames, boxes_src, cfg, timer, pick,
                                                                             progress)
    else:
        result = sfm_state = None
        track_rows, fruit_count, picture_rgb = _track_2d(frames, boxes_src, cfg, timer, pick, progress)
    track_rows.sort(key=lambda r: (r[0], r[1]))

    scale = 1.0
    if result is not None and m.scale_from != "none":
        from .scale import scale_factor

        scale = scale_factor(m.scale_from, m.scale_value_m, result, sfm_state, frames, cam)
        result.rescale(scale)
    seconds = time.perf_counter() - t0

    with atomic_output_dir(out, overwrite) as stage:
        with timer("outputs"):
            _write_outputs(stage, cfg, frames, result, track_rows, picture_rgb, pick)
        extra = {"kind": KIND, "method": m.method, "boxes": m.boxes, "scale_from": m.scale_from,
                 "scale": scale, "pose_frame": "world_from_camera (world = first posed camera)"}
        if result is not None:
            extra.update({"frames_without_pose": result.frames_without_pose, "fruits_dropped": result.fruits_dropped,
                          "generic_points": int(len(result.generic_points)), **result.stats,
                          "init_pair": list(sfm_state.init_pair), "ba_runs": sfm_state.ba_runs})
        res = RunResult(out, n, fruit_count, seconds, timer.ms_per_frame(n), 0, extra)
        (stage / "summary.json").write_text(json.dumps(res.summary(), indent=2) + "\n")
    return res


def _track_sfm(frames, boxes_src, cfg: Config, timer, pick: int, progress):
    """The method's loop (:class:`~fruittrack.monocular.loop.WindowedSfM`) over windows of
    ``monocular.window_frames`` frames, consecutive windows sharing one frame: ``(result, the loop's state, track
    rows (frame, id, box, score), fruit count, the RGB of frame pick)``."""
    import cv2

    from .loop import WindowedSfM

    m, cam, n = cfg.monocular, frames.camera, len(frames)
    sfm_state = WindowedSfM(cam.K, cam.width, cam.height, make_point_tracker(m), loop_params(cfg))
    sfm_state.timer = timer
    picture_rgb = None
    buf: list = []
    for i, stem, rgb in _timed_frames(frames, timer):
        with timer("detection"):
            b, s = boxes_src(i, rgb)
        with timer("read"):
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        if i == pick:
            picture_rgb = rgb
        buf.append((i, gray, b, s))
        if len(buf) == m.window_frames or i == n - 1:
            if len(buf) >= 2 or not sfm_state.windows:
                sfm_state.process_window([x[0] for x in buf], [x[1] for x in buf], [x[2] for x in buf],
                                         [x[3] for x in buf])
            buf = [buf[-1]]
        if progress is not None:
            progress(i + 1, n)
    result = sfm_state.finish()
    track_rows = [(f, lm.id, b, lm.scores.get(f, 1.0)) for lm in result.fruits for f, b in lm.boxes.items()]
    return result, sfm_state, track_rows, len(result.fruits), picture_rgb


def _track_2d(frames, boxes_src, cfg: Config, timer, pick: int, progress):
    """A 2D baseline tracker (``monocular.method`` iou or centers2d) on the same boxes, with the same
    ``min_frames_per_fruit`` filter: ``(track rows (frame, id, box, score), fruit count, the RGB of frame pick)``."""
    from ..instances import FrameObservations
    from ..tracking import PreviousFrameTracker

    m, n = cfg.monocular, len(frames)
    tracker = PreviousFrameTracker(m.method, cfg.tracking.gate_px, cfg.tracking.min_iou, cfg.tracking.update)
    picture_rgb = None
    per_id: dict = {}
    for i, stem, rgb in _timed_frames(frames, timer):
        with timer("detection"):
            b, s = boxes_src(i, rgb)
        if i == pick:
            picture_rgb = rgb
        with timer("association"):
            k = len(b)
            obs = FrameObservations(i, np.zeros((k, 3)), np.asarray(b, np.float64).reshape(-1, 4),
                                    np.zeros((k, 0, 0), bool), np.full(k, np.nan), np.zeros(k, bool))
            ids = tracker.step(obs)
            for j, tid in enumerate(ids):
                per_id.setdefault(int(tid), []).append((i, int(tid), b[j], float(s[j])))
        if progress is not None:
            progress(i + 1, n)
    kept = {tid: rows for tid, rows in per_id.items() if len(rows) >= m.min_frames_per_fruit}
    return [r for rows in kept.values() for r in rows], len(kept), picture_rgb


def _timed_frames(frames, timer):
    it = iter(frames)
    while True:
        with timer("read"):
            try:
                item = next(it)
            except StopIteration:
                return
        yield item


def _write_outputs(stage: Path, cfg: Config, frames, result, track_rows: list, picture_rgb, pick: int) -> None:
    from ..io import format_kitti_poses, write_png
    from . import outputs as o

    (stage / "tracks.txt").write_text(o.tracks_text(track_rows))
    (stage / "config.yaml").write_text(dump_yaml(cfg))
    if picture_rgb is not None:
        write_png(stage / "tracks.png", o.draw_tracks(picture_rgb, pick, track_rows))
    if result is None:
        return
    poses = result.T_world_from_cam
    (stage / "poses.txt").write_text(format_kitti_poses(poses))
    fps = cfg.monocular.fps or getattr(frames, "video_fps", None) or 15.0
    (stage / "poses_tum.txt").write_text(o.tum_text(poses, np.arange(len(poses)) / fps))
    pts, cols, ids = o.landmark_cloud(result.fruits, result.generic_points)
    o.write_landmarks_ply(stage / "landmarks.ply", pts, cols, ids)
    (stage / "fruits.csv").write_text(o.fruits_csv(result.fruits, frames.stems))
    (stage / "stems.txt").write_text("".join(f"{frames.stems[f]}\n" for f in result.frames))
    write_png(stage / "landmarks_top.png", o.draw_top_view(pts, ids, poses[:, :3, 3]))
