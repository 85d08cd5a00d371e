"""Command line: adapts arguments, owns logging, progress bars and the closing summary; the one error boundary.

Why one long module: it is every command's argument list and nothing else (no logic beyond adapting arguments and
the one error boundary).
"""

from __future__ import annotations

import functools
import logging
import sys
from pathlib import Path

import click

from .errors import FruittrackError

log = logging.getLogger("fruittrack")


_BARS: list = []  # open progress bars: cleared before a log record or an error line is written


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that staging folders are removed as for Ctrl-C."""


def _clear_bars() -> None:
    """Make the next write start a fresh line: erase the bars on a terminal; elsewhere (a log file) end the
    bar's line, since erasing there only appends carriage returns to it."""
    shown = [bar for bar in _BARS if not bar.disable]
    if not shown:
        return
    if sys.stderr.isatty():
        for bar in shown:
            bar.clear()
    else:
        sys.stderr.write("\n")


def _close_bars() -> None:
    _clear_bars()
    tty = sys.stderr.isatty()
    while _BARS:
        bar = _BARS.pop()
        if not tty:
            bar.disable = True  # its line is ended already: close without writing to it again
        bar.close()


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is at the time of the record (it may be swapped, e.g. by test runners), on a
    line of its own above any progress bar."""

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr
        _clear_bars()
        super().emit(record)
        for bar in _BARS:
            bar.refresh()


class _Group(click.Group):
    """click turns EOFError into Abort (as for Ctrl-C); an end of file inside a command is an error instead."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except EOFError as e:
            raise RuntimeError(f"unexpected end of file ({e or 'EOFError'})") from e


def _setup_logging(verbose: int, quiet: int) -> None:
    level = logging.WARNING - 10 * verbose + 10 * quiet
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    handler.setLevel(max(logging.DEBUG, min(level, logging.CRITICAL)))  # a season step's log file may want more
    root = logging.getLogger("fruittrack")
    root.handlers[:] = [handler]
    root.setLevel(max(logging.DEBUG, min(level, logging.CRITICAL)))


def config_options(f):
    """--config FILE and --set section.key=value, shared by every command that runs a stage."""

    @click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
                  help="YAML file overriding the defaults (see configs/default.yaml).")
    @click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE",
                  help="Override one setting; wins over --config. Repeatable.")
    @functools.wraps(f)
    def wrapper(*args, config_path=None, overrides=(), **kwargs):
        from .config import load_config

        click.get_current_context().meta["config_path"] = config_path
        return f(*args, cfg=load_config(config_path, list(overrides)), **kwargs)

    return wrapper


def input_options(f):
    """--format, topics and --start/--step/--max-frames: how a recording is read (config section ``input``)."""

    @click.option("--format", "input_format", type=click.Choice(["folder", "tum", "rosbag"]), default=None,
                  help="Input format (default: guessed from the path).")
    @click.option("--rgb-topic", default=None, help="ROS bags: colour topic (default: found by type).")
    @click.option("--depth-topic", default=None, help="ROS bags: depth topic (default: found by type).")
    @click.option("--info-topic", default=None, help="ROS bags: CameraInfo topic (default: beside the colour).")
    @click.option("--start", "start_frame", type=click.IntRange(min=0), default=None, help="First frame.")
    @click.option("--step", "frame_step", type=click.IntRange(min=1), default=None, help="Every STEP-th frame.")
    @click.option("--max-frames", type=click.IntRange(min=1), default=None, help="At most this many frames.")
    @functools.wraps(f)
    def wrapper(*args, cfg, input_format=None, rgb_topic=None, depth_topic=None, info_topic=None, start_frame=None,
                frame_step=None, max_frames=None, **kwargs):
        i = cfg.input
        for key, value in (("format", input_format), ("rgb_topic", rgb_topic), ("depth_topic", depth_topic),
                           ("info_topic", info_topic), ("start_frame", start_frame), ("frame_step", frame_step)):
            if value is not None:
                setattr(i, key, value)
        if max_frames is not None:
            cfg.dataset.max_frames = max_frames
        return f(*args, cfg=cfg, **kwargs)

    return wrapper


def progress(desc: str, quiet: bool = False):
    """A tqdm-backed per-frame callback ``(done, total)`` for the library's pipelines."""
    from tqdm import tqdm

    state: dict = {}

    def update(done: int, total: int) -> None:
        bar = state.get("bar")
        if bar is None:
            bar = state["bar"] = tqdm(total=total, desc=desc, unit="frame", disable=quiet, leave=False,
                                      file=sys.stderr)
            _BARS.append(bar)
        bar.update(done - bar.n)  # update() honours tqdm's refresh interval; refresh() would redraw every frame
        if done >= total:
            bar.close()
            if bar in _BARS:
                _BARS.remove(bar)

    return update


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More logging (repeatable).")
@click.option("-q", "--quiet", count=True, help="Less logging and no progress bars.")
@click.option("--debug", is_flag=True, help="Show tracebacks of errors.")
@click.version_option(package_name="fruittrack")
@click.pass_context
def cli(ctx: click.Context, verbose: int, quiet: int, debug: bool) -> None:
    """fruittrack: consistent 3D fruit instance maps from RGB-D sessions of crop rows, across sessions."""
    _setup_logging(verbose + (1 if debug else 0), quiet)
    ctx.meta["quiet"] = quiet > 0


def _quiet() -> bool:
    return bool(click.get_current_context().meta.get("quiet"))


def _check_output(out: Path, overwrite: bool, *inputs: tuple) -> None:
    """Before any work: OUT touches none of the command's inputs (the --config file included) and --overwrite may
    replace it (fruittrack.safety)."""
    from .safety import check_output_location, check_replaceable

    config_path = click.get_current_context().meta.get("config_path")
    check_output_location(out, [*inputs, ("the --config file", config_path)])
    check_replaceable(out, overwrite)


@cli.command("config")
@config_options
def config_cmd(cfg) -> None:
    """Print the resolved configuration (defaults < --config < --set) as YAML."""
    from .config import dump_yaml

    click.echo(dump_yaml(cfg), nl=False)


@cli.command("simulate")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--sessions", type=click.IntRange(1, 20), default=2, show_default=True, help="Sessions of the row.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--frames", type=click.IntRange(min=1), default=None,
              help="Frames per session (default: the whole row at simulation.speed_mps).")
@click.option("--regime", type=click.Choice(["easy", "hard"]), default=None,
              help="Displacement preset between sessions: easy ~3 cm, hard ~17 cm (Lobefaro et al. 2025, Table V).")
@click.option("--scene", type=click.Choice(["default", "random", "independent", "far_wall", "no_back_row",
                                            "other_row"]), default="default", show_default=True,
              help="Scene variant; random draws leaves, rows, floor, pipes, spacing, camera, speed, fps and start "
                   "offset from --seed (OUT/scene.json lists them and the fruit depth gate).")
@click.option("--contact-sheet/--no-contact-sheet", default=True, show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@config_options
def simulate_cmd(out: Path, sessions: int, seed: int, frames, regime, scene: str, contact_sheet: bool,
                 overwrite: bool, cfg) -> None:
    """Render a synthetic glasshouse row (SESSIONS sessions) with full ground truth into OUT/session_k."""
    from .simulation import simulate

    _check_output(out, overwrite)
    paths = simulate(out, cfg, sessions=sessions, seed=seed, frames=frames, regime=regime,
                     contact_sheet=contact_sheet, overwrite=overwrite, progress=progress("simulate", _quiet()),
                     scene=scene)
    for p in paths:
        click.echo(f"wrote {p}")


# map and associate: one PLY per fruit (measurement.export_fruits; the flag only ever turns it on)
export_fruits_option = click.option(
    "--export-fruits", is_flag=True, help="Also write fruits/<id>.ply: each fruit's own map points and colours, "
    "world frame (for shape completion tools).")


@cli.command("map")
@click.argument("seq", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Output folder.")
@click.option("--segmenter", type=click.Choice(["masks", "emulator", "color", "onnx"]), default=None,
              help="Shortcut for --set segmentation.method=...")
@click.option("--model", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="ONNX model for --segmenter onnx.")
@click.option("--poses", type=click.Choice(["icp", "given"]), default=None,
              help="icp: estimate poses; given: use the sequence's poses.txt.")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@export_fruits_option
@config_options
@input_options
def map_cmd(seq: Path, out: Path, segmenter, model, poses, overwrite: bool, export_fruits: bool, cfg) -> None:
    """Map one session SEQ into an instance-labelled 3D map in OUT."""
    from .pipeline import run_map

    _apply_shortcuts(cfg, segmenter, model, poses)
    cfg.measurement.export_fruits |= export_fruits
    _check_output(out, overwrite, ("the input sequence SEQ", seq), ("the --model file", model))
    result = run_map(seq, out, cfg, overwrite=overwrite, progress=progress("map", _quiet()))
    click.echo(result.summary_line())


@cli.command("quantize")
@click.argument("model", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--calib", "calib", type=click.Path(path_type=Path), required=True,
              help="A sequence of the user's own frames: calibration (static) and the fruit sizes.")
@click.option("--out", type=click.Path(dir_okay=True, path_type=Path), required=True, help="The INT8 .onnx file.")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@config_options
@input_options
def quantize_cmd(model: Path, calib: Path, out: Path, overwrite: bool, cfg) -> None:
    """Write an INT8 copy of the YOLO-seg ONNX MODEL (settings: section quantize; see docs/onnx.md)."""
    from .segmentation.onnx_yolo.quantize import quantize_sequence

    if out.is_dir():
        raise click.UsageError(f"{out} is a folder; expected the path of the .onnx file to write")
    if out.exists() and not overwrite:
        raise click.UsageError(f"{out} exists; pass --overwrite to replace it")
    check = click.get_current_context().meta.get("config_path")
    for what, p in (("MODEL", model), ("the --config file", check)):
        if p is not None and Path(p).resolve() == out.resolve():
            raise click.UsageError(f"--out {out} is {what}; write the quantised model to a new file")
    rep = quantize_sequence(model, calib, out, cfg)
    fruit = f"{rep.smallest_fruit_px:.0f} px" if rep.smallest_fruit_px else "none found"
    kind = "FP32" if rep.method == "none" else f"{rep.method} INT8"
    click.echo(f"wrote {rep.out} ({kind}, input {rep.input_hw[1]}x{rep.input_hw[0]}, "
               f"{rep.calibration_frames} calibration frames, smallest fruit {fruit})")


@cli.command("associate")
@click.argument("ref", type=click.Path(path_type=Path))
@click.argument("cur", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Output folder.")
@click.option("--segmenter", type=click.Choice(["masks", "emulator", "color", "onnx"]), default=None)
@click.option("--model", type=click.Path(dir_okay=False, path_type=Path), default=None)
@click.option("--global-registration/--no-global-registration", default=None,
              help="Also try FPFH + RANSAC global registration when no start hypothesis fits (default: on).")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@export_fruits_option
@config_options
@input_options
def associate_cmd(ref: Path, cur: Path, out: Path, segmenter, model, global_registration, overwrite: bool,
                  export_fruits: bool, cfg) -> None:
    """Align session CUR to the map REF (an output of map or associate) and keep the fruits' ids."""
    from .pipeline import run_associate

    _apply_shortcuts(cfg, segmenter, model, None)
    cfg.measurement.export_fruits |= export_fruits
    if global_registration is not None:
        cfg.alignment.global_registration = global_registration
    _check_output(out, overwrite, ("the reference REF", ref), ("the current session CUR", cur),
                  ("the --model file", model))
    if cfg.alignment.global_registration:
        from .io import import_open3d

        import_open3d()  # Open3D's own console output (ANSI colours) limited to errors before alignment uses it
    result = run_associate(ref, cur, out, cfg, overwrite=overwrite, progress=progress("associate", _quiet()))
    click.echo(result.summary_line())


@cli.command("season")
@click.argument("manifest", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Season folder; a second run resumes it (steps whose inputs are unchanged are skipped).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Dask worker processes of the local cluster (default: one per CPU, at most one per row; 1 runs "
                   "in this process).")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Run on the existing Dask cluster at ADDRESS (e.g. tcp://host:8786) instead of a local one.")
@config_options
def season_cmd(manifest: Path, out: Path, workers, scheduler, cfg) -> None:
    """Map the first session of every row of MANIFEST (YAML or CSV: row, date, path[, session]) and associate its
    later sessions along the chain; write the season table, growth curves and report.html into OUT."""
    from .safety import check_output_location
    from .season import SeasonError, read_manifest, run_season

    m = read_manifest(manifest)
    check_output_location(out, [("the --config file", click.get_current_context().meta.get("config_path"))])
    result = run_season(m, out, cfg, workers=workers, scheduler=scheduler,
                        progress=_season_progress(m, _quiet()))
    click.echo(result.summary_line())
    if result.failed_rows:
        raise SeasonError(result.failure_line())


def _season_progress(manifest, quiet: bool):
    """One bar over every step of the manifest: rows finished and frames/s of the steps that ran."""
    import time

    from tqdm import tqdm

    started, frames, rows_left = time.perf_counter(), [0], {r: len(s) for r, s in manifest.rows.items()}
    bar = tqdm(total=manifest.n_steps, desc="season", unit="step", disable=quiet, leave=False, file=sys.stderr)
    _BARS.append(bar)

    def update(record, done: int, total: int) -> None:
        frames[0] += record.frames if record.status == "ran" else 0
        rows_left[record.row] -= 1
        rows_done = sum(v == 0 for v in rows_left.values())
        fps = frames[0] / max(time.perf_counter() - started, 1e-9)
        bar.set_postfix_str(f"rows {rows_done}/{len(rows_left)}, {fps:.1f} frames/s", refresh=False)
        bar.update(done - bar.n)
        if record.status == "failed":
            log.warning("row %s, %s (%s) failed: %s", record.row, record.session, record.step, record.error)
        if done >= total:
            bar.close()
            if bar in _BARS:
                _BARS.remove(bar)

    return update


@cli.command("check")
@click.argument("seq", type=click.Path(path_type=Path))
@click.option("--frames", type=click.IntRange(min=1), default=None, help="Frames to read (default check.frames).")
@config_options
@input_options
def check_cmd(seq: Path, frames, cfg) -> None:
    """Read a few frames of SEQ and report what the data looks like and what is wrong (exit 1 on an error)."""
    from .dataloaders.check import check_path

    from .errors import InputError

    report = check_path(seq, cfg, frames)
    click.echo(report.to_text())
    if not report.ok:
        raise InputError(seq, f"cannot be mapped: {report.errors[0].message}")


@cli.command("export")
@click.argument("seq", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Output folder.")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@config_options
@input_options
def export_cmd(seq: Path, out: Path, overwrite: bool, cfg) -> None:
    """Write SEQ (any supported format) in the fruittrack folder layout to OUT."""
    from .dataloaders import open_from_config
    from .dataloaders.export import export_sequence

    s = open_from_config(seq, cfg)
    export_sequence(s, out, overwrite=overwrite, progress=progress("export", _quiet()))
    click.echo(f"{len(s)} frames -> {out}")


def one_blas_thread():
    """One BLAS thread for track-video unless the user chose (OPENBLAS_NUM_THREADS, OMP_NUM_THREADS or
    MKL_NUM_THREADS set): its bundle adjustment does many small vector operations, and OpenBLAS's threads spend more
    time waking and synchronising than computing (benchmarks/results/track_video.md). The environment variable
    cannot do it here, as numpy is loaded before the command runs; threadpoolctl limits the loaded libraries, so
    scipy's own OpenBLAS is loaded first."""
    import contextlib
    import os

    if any(v in os.environ for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")):
        return contextlib.nullcontext()
    import scipy.optimize  # noqa: F401  (loads scipy's BLAS, so that the limit covers it)
    import scipy.sparse.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


@cli.command("track-video")
@click.argument("seq", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Output folder.")
@click.option("--det", "det_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="MOTChallenge det.txt with the per-frame boxes (default: SEQ/det/det.txt).")
@click.option("--model", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="ONNX YOLO detect/segment model instead of a det.txt.")
@click.option("--boxes", type=click.Choice(["det_file", "onnx", "none"]), default=None,
              help="Shortcut for --set monocular.boxes=... (none: camera poses and generic points only).")
@click.option("--method", type=click.Choice(["sfm", "iou", "centers2d"]), default=None,
              help="sfm (point tracks + SfM), or a 2D baseline on the same boxes.")
@click.option("--params", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="params.yaml (intrinsics) for a video file SEQ.")
@click.option("--scale-from", "scale_from", default=None, metavar="camera_height_m=H|distance=D|depth-first-frame",
              help="Metric scale: the camera height above the ground, the camera path length, or the first "
                   "frame's depth image (default: arbitrary scale).")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@config_options
def track_video_cmd(seq: Path, out: Path, det_path, model, boxes, method, params, scale_from, overwrite: bool,
                    cfg) -> None:
    """Fruit tracks, camera poses and 3D fruit landmarks from colour frames SEQ (folder with rgb/ and params.yaml,
    or a video file) and per-frame boxes (the CoTracker fruit-tracking paper)."""
    from .errors import ConfigError
    from .monocular.pipeline import run_track_video

    m = cfg.monocular
    if model is not None:
        cfg.segmentation.onnx.model_path = str(model)
        m.boxes = "onnx"
    if det_path is not None:
        m.boxes = "det_file"
    if boxes is not None:
        m.boxes = boxes
    if method is not None:
        m.method = method
    if scale_from is not None:
        key, _, val = scale_from.partition("=")
        key = {"camera_height_m": "camera_height_m", "camera_height": "camera_height_m", "distance": "distance_m",
               "distance_m": "distance_m", "depth-first-frame": "depth_first_frame",
               "depth_first_frame": "depth_first_frame"}.get(key.strip())
        if key is None:
            raise ConfigError(f"--scale-from {scale_from!r}: expected camera_height_m=H, distance=D or "
                              "depth-first-frame")
        m.scale_from = key
        if key != "depth_first_frame":
            try:
                m.scale_value_m = float(val)
            except ValueError:
                raise ConfigError(f"--scale-from {scale_from!r}: expected a number of metres after '='") from None
    with one_blas_thread():
        result = run_track_video(seq, out, cfg, overwrite=overwrite, progress=progress("track-video", _quiet()),
                                 det_path=det_path, params=params)
    click.echo(result.summary_line())


@cli.command("eval")
@click.argument("gt", type=click.Path(path_type=Path))
@click.option("--pred", type=click.Path(path_type=Path), required=True,
              help="Output folder of map/associate for the session GT.")
@click.option("--ref-gt", type=click.Path(path_type=Path), default=None,
              help="Ground-truth sequence of the reference session (two-session metrics).")
@click.option("--ref-pred", type=click.Path(path_type=Path), default=None,
              help="Output folder of the reference session (two-session metrics).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write metrics.json, metrics.md and MOTChallenge files here (default: PRED/eval).")
@click.option("--overwrite", is_flag=True, help="Replace the eval folder if it exists.")
@config_options
def eval_cmd(gt: Path, pred: Path, ref_gt, ref_pred, out, overwrite: bool, cfg) -> None:
    """Evaluate a run against ground truth with the metrics of Lobefaro et al. 2025 and of MOT benchmarks."""
    from .evaluation import run_eval
    from .safety import check_output_location

    config_path = click.get_current_context().meta.get("config_path")
    check_output_location(out if out is not None else pred / "eval", [("the --config file", config_path)])
    report = run_eval(gt, pred, cfg, ref_gt=ref_gt, ref_pred=ref_pred, out=out, overwrite=overwrite)
    click.echo(report.to_table())


@cli.command("simulate-field")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--drive", type=click.Choice(["out_and_back", "both_sides", "passes3"]), required=True,
              help="out_and_back: along the row and back; both_sides: around the row's end to its other side; "
                   "passes3: multipass.passes overlapping passes.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--drift-m", type=click.FloatRange(min=0), default=None,
              help="Shortcut for --set multipass.drift_m=...: drift injected at each turn (metres).")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@config_options
def simulate_field_cmd(out: Path, drive: str, seed: int, drift_m, overwrite: bool, cfg) -> None:
    """Render one multi-pass drive of a synthetic row into the sequence folder OUT, with counting ground truth and
    a LiDAR-like map (see simulation/multipass.py)."""
    from .simulation.multipass import simulate_field

    if drift_m is not None:
        cfg.multipass.drift_m = drift_m
    path = simulate_field(out, cfg, drive, seed=seed, overwrite=overwrite,
                          progress=progress("simulate-field", _quiet()))
    click.echo(f"wrote {path}")


@cli.command("count")
@click.argument("seq", type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Output folder.")
@click.option("--input", "input_kind", type=click.Choice(["rgbd", "lidar"]), default="rgbd", show_default=True,
              help="rgbd: the RGB-D sequence SEQ; lidar: a point-cloud map + poses + calibration + boxes.")
@click.option("--segmenter", type=click.Choice(["masks", "emulator", "color", "onnx"]), default=None,
              help="Shortcut for --set segmentation.method=... (lidar: used when there is no box file).")
@click.option("--model", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="ONNX model (YOLO detect or seg) for --segmenter onnx.")
@click.option("--poses", type=click.Choice(["icp", "given"]), default=None, help="rgbd: icp or SEQ/poses.txt.")
@click.option("--lidar-map", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="lidar: PLY/PCD map in the world frame (default SEQ/lidar/map.ply).")
@click.option("--lidar-poses", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="lidar: world_from_lidar poses (default SEQ/lidar/poses_tum.txt).")
@click.option("--pose-format", type=click.Choice(["tum", "kitti"]), default=None, help="lidar: default tum.")
@click.option("--pose-times", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="lidar, kitti poses: one timestamp per pose (default SEQ/lidar/times.txt).")
@click.option("--calib", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="lidar: T_cam_from_lidar, 4x4 or 3x4 (default SEQ/lidar/T_cam_from_lidar.txt).")
@click.option("--camera", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="lidar: params.yaml with width, height, intrinsics (default SEQ/params.yaml).")
@click.option("--image-times", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="lidar: 'timestamp name' per image (default SEQ/image_times.txt).")
@click.option("--boxes", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="lidar: MOTChallenge .txt or COCO .json boxes (default SEQ/boxes.txt; without one, the "
                   "segmenter runs on SEQ/rgb).")
@click.option("--per-pass", is_flag=True, help="Shortcut for --set counting.scope=per_pass (the baseline).")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@config_options
def count_cmd(seq: Path, out: Path, input_kind: str, segmenter, model, poses, lidar_map, lidar_poses, pose_format,
              pose_times, calib, camera, image_times, boxes, per_pass: bool, overwrite: bool, cfg) -> None:
    """Count the fruits of a (multi-pass) drive and map their density (Lee et al.)."""
    from .counting.run import LidarInputs, run_count

    _apply_shortcuts(cfg, segmenter, model, poses)
    if per_pass:
        cfg.counting.scope = "per_pass"
    lidar = None
    if input_kind == "lidar":
        lidar = LidarInputs.from_folder(seq, map_path=lidar_map, poses_path=lidar_poses, pose_format=pose_format,
                                        pose_times_path=pose_times, calib_path=calib, camera_path=camera,
                                        image_times_path=image_times, boxes_path=boxes)
        if boxes is None and (segmenter is not None or model is not None):
            lidar.boxes_path = None  # an explicit segmenter wins over SEQ/boxes.txt
    s = run_count(seq, out, cfg, overwrite=overwrite, progress=progress("count", _quiet()), lidar=lidar)
    click.echo(f"{s['count']} fruits ({s['instances']} instances, {s['confirmed_before_merge']} confirmed, "
               f"{s['merged']} merged), {s['frames']} frames -> {out}")


@cli.command("eval-count")
@click.argument("gt", type=click.Path(path_type=Path))
@click.option("--pred", type=click.Path(path_type=Path), required=True,
              help="Output folder of count (or of map: its fruits.csv, confirmed at counting.min_observations).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write metrics.json, metrics.md, cells.csv here (default: PRED/eval_count).")
@click.option("--overwrite", is_flag=True, help="Replace the eval folder if it exists.")
@config_options
def eval_count_cmd(gt: Path, pred: Path, out, overwrite: bool, cfg) -> None:
    """Counting metrics of Lee et al. (count error, misses, false positives, double counts by cause, density
    MAE per cell) of a count/map output against a simulate-field ground truth."""
    from .evaluation.counting import run_eval_count

    res = run_eval_count(gt, pred, cfg, out=out, overwrite=overwrite)
    click.echo(res.to_markdown())


@cli.command("demo")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path), default=Path("out/demo"))
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--frames", type=click.IntRange(min=10), default=None, help="Frames per session (default: whole row).")
@click.option("--overwrite/--no-overwrite", default=True, show_default=True)
@config_options
def demo_cmd(out: Path, seed: int, frames, overwrite: bool, cfg) -> None:
    """The whole tool on built-in data: simulate two sessions, map, associate, evaluate, draw pictures."""
    from .demo import run_demo
    from .safety import check_output_location

    check_output_location(out, [("the --config file", click.get_current_context().meta.get("config_path"))])
    for line in run_demo(out, cfg, seed=seed, frames=frames, overwrite=overwrite,
                         progress_factory=lambda name: progress(name, _quiet())):
        click.echo(line)


@cli.command("organs")
@click.argument("epochs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Output folder.")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@config_options
def organs_cmd(epochs, out: Path, overwrite: bool, cfg) -> None:
    """Segment plant organs (leaves) in EPOCHS (oldest first) and link them between epochs.

    An epoch is a point cloud (.ply, .xyz), an output folder of map/associate, or a folder with scans/ and
    poses.txt (survey positions, as simulate-plants writes them).
    """
    from .organs import run_organs

    result = run_organs(list(epochs), out, cfg, overwrite=overwrite, progress=progress("organs", _quiet()))
    click.echo(result.summary_line())


@cli.command("simulate-plants")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path))
@click.option("--epochs", type=click.IntRange(1, 50), default=3, show_default=True, help="Epochs of the plant.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
@config_options
def simulate_plants_cmd(out: Path, epochs: int, seed: int, overwrite: bool, cfg) -> None:
    """Simulated laser scans of a potted plant over EPOCHS epochs, with per-point leaf ids, into OUT/epoch_k."""
    from .simulation.plants import simulate_plants

    for p in simulate_plants(out, cfg, epochs=epochs, seed=seed, overwrite=overwrite):
        click.echo(f"wrote {p}")


def _apply_shortcuts(cfg, segmenter, model, poses) -> None:
    if segmenter is not None:
        cfg.segmentation.method = segmenter
    if model is not None:
        cfg.segmentation.onnx.model_path = str(model)
        if segmenter is None:
            cfg.segmentation.method = "onnx"
    if poses is not None:
        cfg.odometry.mode = poses


def main(argv: list[str] | None = None) -> int:
    """Entry point: the one error boundary (exit 1 for fruittrack errors, 2 for usage errors)."""
    import signal
    import threading

    debug = "--debug" in (argv if argv is not None else sys.argv[1:])
    previous = None
    if threading.current_thread() is threading.main_thread():
        def on_sigterm(signum, frame):
            raise Terminated()

        previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        return _run(argv, debug)
    finally:
        _close_bars()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _run(argv: list[str] | None, debug: bool) -> int:
    try:
        cli.main(args=argv, prog_name="fruittrack", standalone_mode=False)
    except click.exceptions.Abort:
        _close_bars()
        click.echo("fruittrack: aborted", err=True)
        return 130
    except Terminated:
        _close_bars()
        click.echo("fruittrack: terminated", err=True)
        return 143
    except click.exceptions.Exit as e:
        return e.exit_code
    except click.ClickException as e:
        e.show()
        return e.exit_code
    except FruittrackError as e:
        if debug:
            raise
        _close_bars()
        click.echo(f"fruittrack: error: {e}", err=True)
        return 1
    except KeyboardInterrupt:
        _close_bars()
        click.echo("fruittrack: interrupted", err=True)
        return 130
    except Exception as e:  # noqa: BLE001 - the one error boundary: no traceback without --debug
        if debug:
            raise
        _close_bars()
        click.echo(f"fruittrack: internal error: {type(e).__name__}: {e} (run with --debug for a traceback)",
                   err=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
