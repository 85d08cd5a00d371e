"""Malformed inputs and misuses of every command, generated from one tiny valid sequence (4 frames, 64x48).

Each case asserts: the exit code, exactly one error line that names the cause (the file or the config key), no
traceback and no ANSI colour codes, and that the case's whole working folder (inputs, any pre-existing output) is
byte-identical afterwards with no output or staging folder left. The CLI runs in-process through ``main``
(the error boundary); SIGTERM and SIGINT run through a real subprocess.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import pytest
import yaml

from fruittrack.cli import main
from fruittrack.config import Config, Range, _field_range, resolve

W, H, N_FRAMES = 64, 48, 4
FX = 60.0
FRUITS = [(1, -0.10, -0.05, 0.70), (2, 0.05, 0.06, 0.72), (3, 0.20, -0.02, 0.68)]  # id, camera-frame x, y, z
FRUIT_RADIUS_M = 0.04
STEP_M = 0.01
GIVEN = ["--poses", "given"]


def write_tiny_sequence(root: Path, frames: int = N_FRAMES) -> Path:
    """A textured wall at ~0.9 m with three red spheres (fruits) at ~0.7 m, the camera moving 1 cm per frame
    along x; ground-truth masks, poses.txt = gt_poses.txt. Ray-cast with numpy (milliseconds)."""
    from fruittrack.io import Camera, format_kitti_poses, write_frame, write_params

    root = Path(root)
    root.mkdir(parents=True)
    K = np.array([[FX, 0, W / 2], [0, FX, H / 2], [0, 0, 1.0]])
    write_params(root / "params.yaml", Camera(W, H, K, np.eye(4), 1000.0))
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - W / 2) / FX, (v - H / 2) / FX, np.ones_like(u)], -1)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    for i in range(frames):
        tx = STEP_M * i
        poses[i, 0, 3] = tx
        X, Y = tx + 0.9 * rays[..., 0], 0.9 * rays[..., 1]
        depth = 0.9 + 0.04 * np.sin(9 * X) * np.cos(7 * Y) + 0.02 * np.sin(23 * X + 3 * Y)
        rgb = np.stack([40 + 30 * np.sin(30 * X), 120 + 40 * np.cos(25 * Y), 40 + 0 * X], -1)
        ids = np.zeros((H, W), np.uint16)
        for fid, cx, cy, cz in FRUITS:
            o = np.array([tx - cx, -cy, -cz])
            b, c, a = rays @ o, o @ o - FRUIT_RADIUS_M ** 2, (rays * rays).sum(-1)
            disc = b * b - a * c
            t = (-b - np.sqrt(np.maximum(disc, 0))) / a
            hit = (disc > 0) & (t > 0) & (t < depth)
            depth = np.where(hit, t, depth)
            ids[hit] = fid
            rgb[hit] = (200, 30, 20)
        write_frame(root, f"{i:06d}", np.clip(rgb, 0, 255).astype(np.uint8), depth.astype(np.float32), 1000.0, ids)
    (root / "poses.txt").write_text(format_kitti_poses(poses))
    (root / "gt_poses.txt").write_text(format_kitti_poses(poses))
    return root


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """``seq`` (the tiny sequence) and ``ref`` (its map, --poses given), copied into every case's folder."""
    root = tmp_path_factory.mktemp("fuzz_base")
    write_tiny_sequence(root / "seq")
    assert main(["-q", "map", str(root / "seq"), "--out", str(root / "ref"), *GIVEN]) == 0
    return root


def tree_hash(root: Path) -> dict:
    """Every entry under ``root`` (hidden staging folders included): path -> content hash ('dir' for folders)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for d in dirnames:
            p = Path(dirpath) / d
            out[str(p.relative_to(root))] = "link" if p.is_symlink() else "dir"
        for f in filenames:
            p = Path(dirpath) / f
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "other"
    return out


def error_lines(stderr: str) -> list[str]:
    """The lines of stderr as a terminal would show them (a carriage return starts the line over)."""
    return [line.split("\r")[-1] for line in stderr.splitlines() if line.split("\r")[-1].strip()]


# ------------------------------------------------------------------------------------------------ the cases


@dataclass
class Case:
    name: str
    argv: list  # formatted with {w} (the case folder), {seq}, {ref}, {out}
    cause: list  # substrings of the error line (formatted like argv)
    setup: Optional[Callable[[Path], None]] = None
    rc: int = 1


def edit_yaml(path: Path, **changes) -> None:
    data = yaml.safe_load(path.read_text())
    for k, v in changes.items():
        if v is ...:
            data.pop(k, None)
        else:
            data[k] = v
    path.write_text(yaml.safe_dump(data))


def params(**changes):
    return lambda w: edit_yaml(w / "seq" / "params.yaml", **changes)


def write(rel: str, data: bytes | str):
    def f(w: Path) -> None:
        p = w / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data if isinstance(data, bytes) else data.encode())
    return f


def truncate(rel: str, keep: float = 0.5):
    def f(w: Path) -> None:
        p = w / rel
        b = p.read_bytes()
        p.write_bytes(b[: int(len(b) * keep)])
    return f


def remove(rel: str):
    def f(w: Path) -> None:
        p = w / rel
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    return f


def poses_edit(rel: str, fn):
    def f(w: Path) -> None:
        p = w / rel
        rows = [line.split() for line in p.read_text().splitlines()]
        p.write_text("".join(" ".join(r) + "\n" for r in fn(rows)))
    return f


def scale_rotation(rows):
    r = [float(v) for v in rows[1]]
    for k in (0, 1, 2, 4, 5, 6, 8, 9, 10):
        r[k] *= 1.5
    rows[1] = [repr(v) for v in r]
    return rows


def reflect(rows):
    r = [float(v) for v in rows[2]]
    r[0] = -r[0]
    rows[2] = [repr(v) for v in r]
    return rows


def set_value(rows, line: int, k: int, value: str):
    rows[line][k] = value
    return rows


def to_jpeg_truncated(w: Path) -> None:
    import cv2

    png = w / "seq" / "rgb" / "000001.png"
    ok, buf = cv2.imencode(".jpg", cv2.imread(str(png)))
    png.unlink()
    (w / "seq" / "rgb" / "000001.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])


def image(rel: str, img: np.ndarray):
    def f(w: Path) -> None:
        from fruittrack.io import encode_png

        (w / rel).write_bytes(encode_png(img))
    return f


def npz_edit(fn):
    def f(w: Path) -> None:
        p = w / "ref" / "map.npz"
        with np.load(p) as z:
            data = {k: z[k] for k in z.files}
        fn(data)
        np.savez_compressed(p, **data)
    return f


def csv_edit(fn):
    def f(w: Path) -> None:
        p = w / "ref" / "fruits.csv"
        lines = p.read_text().splitlines(keepends=True)
        p.write_text("".join(fn(lines)))
    return f


def both(*fs):
    def f(w: Path) -> None:
        for g in fs:
            g(w)
    return f


def mkdir_with_file(rel: str, name: str = "notes.txt"):
    return write(f"{rel}/{name}", "the user's own file\n")


def copy_ref(rel: str):
    return lambda w: shutil.copytree(w / "ref", w / rel)


def symlink(rel: str, target: str):
    return lambda w: (w / rel).symlink_to(w / target, target_is_directory=True)


BIN = bytes(range(256)) * 4
MAP = ["map", "{seq}", "--out", "{out}"]
MAPG = MAP + GIVEN
ASSOC = ["associate", "{ref}", "{seq}", "--out", "{out}"]
EVAL = ["eval", "{seq}", "--pred", "{ref}"]
SIM = ["simulate", "{out}", "--sessions", "1", "--frames", "2", "--no-contact-sheet",
       "--set", "simulation.width=32", "--set", "simulation.height=24"]
P = "seq/params.yaml"

INPUT_CASES = [
    # params.yaml
    Case("params_width_fraction", MAPG, [P, "width"], params(width=64.5)),
    Case("params_height_text", MAPG, [P, "height"], params(height="tall")),
    Case("params_width_negative", MAPG, [P, "width"], params(width=-64)),
    Case("params_fx_inf", MAPG, [P, "intrinsics"], params(intrinsics=[[float("inf"), 0, 32], [0, 60, 24], [0, 0, 1]])),
    Case("params_fx_nan", MAPG, [P, "intrinsics"], params(intrinsics=[[float("nan"), 0, 32], [0, 60, 24], [0, 0, 1]])),
    Case("params_fx_zero", MAPG, [P, "focal"], params(intrinsics=[[0.0, 0, 32], [0, 60, 24], [0, 0, 1]])),
    Case("params_fy_negative", MAPG, [P, "focal"], params(intrinsics=[[60.0, 0, 32], [0, -60, 24], [0, 0, 1]])),
    Case("params_K_singular", MAPG, [P, "intrinsics"], params(intrinsics=[[60.0, 0, 32], [0, 60, 24], [0, 0, 0]])),
    Case("params_K_2x2", MAPG, [P, "intrinsics"], params(intrinsics=[[60.0, 0], [0, 60]])),
    Case("params_K_text", MAPG, [P, "intrinsics"], params(intrinsics="sixty")),
    Case("params_no_intrinsics", MAPG, [P, "intrinsics"], params(intrinsics=...)),
    Case("params_cx_outside", MAPG, [P, "principal point"], params(intrinsics=[[60.0, 0, 320], [0, 60, 24], [0, 0, 1]])),
    Case("params_cy_negative", MAPG, [P, "principal point"], params(intrinsics=[[60.0, 0, 32], [0, 60, -4], [0, 0, 1]])),
    Case("params_quaternion_not_unit", MAPG, [P, "quaternion"], params(extrinsics=[[0, 0, 0], [0, 0, 0, 2]])),
    Case("params_quaternion_zero", MAPG, [P, "quaternion"], params(extrinsics=[[0, 0, 0], [0, 0, 0, 0]])),
    Case("params_translation_nan", MAPG, [P, "extrinsics"], params(extrinsics=[[float("nan"), 0, 0], [0, 0, 0, 1]])),
    Case("params_depth_scale_zero", MAPG, [P, "depth_scale"], params(depth_scale=0)),
    Case("params_depth_scale_negative", MAPG, [P, "depth_scale"], params(depth_scale=-1000)),
    Case("params_depth_scale_text", MAPG, [P, "depth_scale"], params(depth_scale="mm")),
    Case("params_size_differs_from_images", MAPG, ["000000.png", "65x48", "params.yaml"], params(width=65)),
    Case("params_binary", MAPG, [P, "not a text file"], write(P, BIN)),
    Case("params_yaml_error", MAPG, [P, "line 2"], write(P, "width: 64\nheight: [48\n")),
    Case("params_empty", MAPG, [P], write(P, "")),
    Case("params_list", MAPG, [P], write(P, "- 64\n- 48\n")),
    Case("params_missing", MAPG, [P, "missing"], remove(P)),
    # poses.txt under --poses given
    Case("poses_nan", MAPG, ["seq/poses.txt", "pose 2", "finite"],
         poses_edit("seq/poses.txt", lambda r: set_value(r, 1, 3, "nan"))),
    Case("poses_inf", MAPG, ["seq/poses.txt", "finite"], poses_edit("seq/poses.txt", lambda r: set_value(r, 0, 7, "inf"))),
    Case("poses_non_rigid", MAPG, ["seq/poses.txt", "pose 2", "rotation"], poses_edit("seq/poses.txt", scale_rotation)),
    Case("poses_reflection", MAPG, ["seq/poses.txt", "pose 3", "rotation"], poses_edit("seq/poses.txt", reflect)),
    Case("poses_11_numbers", MAPG, ["seq/poses.txt", "12 numbers"], poses_edit("seq/poses.txt", lambda r: [x[:11] for x in r])),
    Case("poses_too_few", MAPG, ["seq/poses.txt", "one pose per frame"], poses_edit("seq/poses.txt", lambda r: r[:3])),
    Case("poses_text", MAPG, ["seq/poses.txt", "12 numbers"], write("seq/poses.txt", "a b c d e f g h i j k l\n")),
    Case("poses_missing", MAPG, ["seq", "poses"], remove("seq/poses.txt")),
    # images
    Case("rgb_truncated_jpeg", MAPG, ["seq/rgb/000001.jpg", "truncated JPEG"], to_jpeg_truncated),
    Case("rgb_truncated_png", MAPG, ["seq/rgb/000002.png", "truncated PNG"], truncate("seq/rgb/000002.png")),
    Case("depth_truncated_png", MAPG, ["seq/depth/000001.png", "truncated PNG"], truncate("seq/depth/000001.png", 0.8)),
    Case("mask_truncated_png", MAPG, ["seq/instances_masks/000003.png"], truncate("seq/instances_masks/000003.png")),
    Case("rgb_empty_file", MAPG, ["seq/rgb/000000.png"], write("seq/rgb/000000.png", b"")),
    Case("rgb_text_file", MAPG, ["seq/rgb/000001.png", "unreadable"], write("seq/rgb/000001.png", "not an image")),
    Case("depth_8bit", MAPG, ["seq/depth/000000.png", "uint16"], image("seq/depth/000000.png", np.full((H, W), 9, np.uint8))),
    Case("depth_colour", MAPG, ["seq/depth/000002.png", "uint16"],
         image("seq/depth/000002.png", np.full((H, W, 3), 9, np.uint8))),
    Case("rgb_wrong_size", MAPG, ["seq/rgb/000003.png", "64x48"], image("seq/rgb/000003.png", np.zeros((24, 32, 3), np.uint8))),
    Case("mask_wrong_size", MAPG, ["seq/instances_masks/000001.png", "64x48"],
         image("seq/instances_masks/000001.png", np.zeros((24, 32), np.uint16))),
    Case("mask_missing", MAPG, ["seq/instances_masks/000002.png", "missing"], remove("seq/instances_masks/000002.png")),
    Case("emulator_without_masks", MAPG + ["--segmenter", "emulator"], ["seq/instances_masks", "missing"],
         remove("seq/instances_masks")),
    Case("depth_frame_missing", MAPG, ["seq/depth/000003.png", "missing"], remove("seq/depth/000003.png")),
    Case("depth_frame_extra", MAPG, ["seq/rgb/000009.png", "missing"],
         image("seq/depth/000009.png", np.zeros((H, W), np.uint16))),
    Case("rgb_folder_missing", MAPG, ["seq/rgb", "missing"], remove("seq/rgb")),
    Case("rgb_folder_empty", MAPG, ["seq/rgb", "no colour images"], lambda w: [p.unlink() for p in (w / "seq/rgb").iterdir()]),
    Case("seq_missing", ["map", "{w}/nope", "--out", "{out}"], ["nope", "missing"]),
    Case("seq_is_a_file", ["map", "{w}/file", "--out", "{out}"], ["file", "unknown input"], write("file", "x")),
    Case("depth_scale_zero_flag", MAPG + ["--set", "dataset.depth_scale=0"], ["dataset.depth_scale", "(0, inf)"]),
    # config files
    Case("config_binary", MAPG + ["--config", "{w}/c.yaml"], ["c.yaml", "not a text file"], write("c.yaml", BIN)),
    Case("config_yaml_error", MAPG + ["--config", "{w}/c.yaml"], ["c.yaml", "line 3"],
         write("c.yaml", "tracking:\n  gate_m: 0.1\n  update: [cma\n")),
    Case("config_list", MAPG + ["--config", "{w}/c.yaml"], ["c.yaml", "mapping"], write("c.yaml", "- 1\n- 2\n")),
    Case("config_unknown_key", MAPG + ["--config", "{w}/c.yaml"], ["c.yaml", "unknown setting", "gate"],
         write("c.yaml", "tracking:\n  gate: 0.1\n")),
    Case("config_bad_value", MAPG + ["--config", "{w}/c.yaml"], ["c.yaml", "tracking.gate_m", "(0, inf)"],
         write("c.yaml", "tracking:\n  gate_m: -0.1\n")),
    Case("config_nan_value", MAPG + ["--config", "{w}/c.yaml"], ["c.yaml", "tracking.gate_m", "finite"],
         write("c.yaml", "tracking:\n  gate_m: .nan\n")),
    Case("config_missing", MAPG + ["--config", "{w}/none.yaml"], ["none.yaml", "cannot read"]),
    # where map writes
    Case("map_out_is_seq", ["map", "{seq}", "--out", "{seq}"], ["input sequence SEQ"]),
    Case("map_out_is_seq_overwrite", ["map", "{seq}", "--out", "{seq}", "--overwrite"], ["input sequence SEQ"]),
    Case("map_out_is_parent_overwrite", ["map", "{seq}", "--out", "{w}", "--overwrite"], ["contains", "SEQ"]),
    Case("map_out_in_rgb_overwrite", ["map", "{seq}", "--out", "{seq}/rgb", "--overwrite"], ["lies inside", "SEQ"]),
    Case("map_out_new_inside_seq", ["map", "{seq}", "--out", "{seq}/run"], ["lies inside", "SEQ"]),
    Case("map_out_symlink_to_seq", ["map", "{seq}", "--out", "{w}/link", "--overwrite"], ["link", "SEQ"],
         symlink("link", "seq")),
    Case("map_out_foreign_overwrite", MAPG + ["--overwrite"], ["out", "not written by fruittrack"], mkdir_with_file("out")),
    Case("map_out_exists", MAPG, ["out", "exists", "--overwrite"], copy_ref("out")),
    Case("map_out_is_file", MAPG, ["out", "is a file"], write("out", "x"), rc=2),  # click's usage error
    Case("map_out_contains_config", MAPG + ["--config", "{w}/out/c.yaml", "--overwrite"], ["--config file"],
         both(copy_ref("out"), write("out/c.yaml", "seed: 1\n"))),
    Case("map_out_contains_model", MAP + ["--segmenter", "onnx", "--model", "{w}/out/m.onnx", "--overwrite"],
         ["--model file"], both(copy_ref("out"), write("out/m.onnx", b"onnx"))),
    Case("map_out_contains_masks_dir", MAPG + ["--set", "segmentation.masks_dir={w}/out/masks", "--overwrite"],
         ["segmentation.masks_dir"], copy_ref("out")),
    Case("map_bad_gate", MAPG + ["--set", "tracking.gate_m=0"], ["tracking.gate_m", "(0, inf)"]),
    Case("map_bad_voxel", MAPG + ["--set", "mapping.voxel_size_m=-1"], ["mapping.voxel_size_m", "(0, inf)"]),
    Case("map_negative_noise", MAPG + ["--set", "dataset.noise_sigma_m=-0.01"], ["dataset.noise_sigma_m", "[0, inf)"]),
    Case("map_gate_inverted", MAPG + ["--set", "dataset.depth_min_m=1.5"], ["dataset.depth_min_m", "depth_max_m"]),
    # associate: the reference
    Case("ref_fruits_empty_file", ASSOC, ["ref/fruits.csv", "empty"], write("ref/fruits.csv", "")),
    Case("ref_fruits_header_only", ASSOC, ["ref/fruits.csv", "3 fruit"], csv_edit(lambda l: l[:1])),
    Case("ref_fruits_row_missing", ASSOC, ["ref/fruits.csv", "3 fruit"], csv_edit(lambda l: l[:-1])),
    Case("ref_fruits_id_changed", ASSOC, ["ref/fruits.csv", "fruit_ids"],
         csv_edit(lambda l: l[:1] + ["7" + l[1][1:]] + l[2:])),
    Case("ref_fruits_centroid_changed", ASSOC, ["ref/fruits.csv", "centroids"],
         csv_edit(lambda l: l[:1] + [",".join(v if k != 1 else str(float(v) + 0.5) for k, v in enumerate(l[1].split(",")))]
                  + l[2:])),
    Case("ref_fruits_bad_header", ASSOC, ["ref/fruits.csv", "header"], csv_edit(lambda l: ["a,b,c\n"] + l[1:])),
    Case("ref_fruits_binary", ASSOC, ["ref/fruits.csv"], write("ref/fruits.csv", BIN)),
    Case("ref_fruits_missing", ASSOC, ["ref/fruits.csv"], remove("ref/fruits.csv")),
    Case("ref_npz_empty", ASSOC, ["ref/map.npz", "truncated"], write("ref/map.npz", b"")),
    Case("ref_npz_truncated", ASSOC, ["ref/map.npz", "truncated"], truncate("ref/map.npz", 0.6)),
    Case("ref_npz_text", ASSOC, ["ref/map.npz"], write("ref/map.npz", "points")),
    Case("ref_npz_no_poses", ASSOC, ["ref/map.npz", "'poses' missing"], npz_edit(lambda d: d.pop("poses"))),
    Case("ref_npz_points_nan", ASSOC, ["ref/map.npz", "'points'", "finite"],
         npz_edit(lambda d: d["points"].__setitem__((0, 0), np.nan))),
    Case("ref_npz_poses_inf", ASSOC, ["ref/map.npz", "'poses'", "finite"],
         npz_edit(lambda d: d["poses"].__setitem__((1, 0, 3), np.inf))),
    Case("ref_npz_labels_short", ASSOC, ["ref/map.npz", "'labels'", "one entry per points"],
         npz_edit(lambda d: d.__setitem__("labels", d["labels"][:-1]))),
    Case("ref_npz_centroids_shape", ASSOC, ["ref/map.npz", "'fruit_centroids'", "shape"],
         npz_edit(lambda d: d.__setitem__("fruit_centroids", d["fruit_centroids"][:, :2]))),
    Case("ref_npz_stems_short", ASSOC, ["ref/map.npz", "'stems'"], npz_edit(lambda d: d.__setitem__("stems", d["stems"][:2]))),
    Case("ref_npz_duplicate_ids", ASSOC, ["ref/map.npz", "distinct"],
         npz_edit(lambda d: d["fruit_ids"].__setitem__(1, d["fruit_ids"][0]))),
    Case("ref_is_a_sequence", ["associate", "{seq}", "{seq}", "--out", "{out}"], ["seq/map.npz", "missing"]),
    Case("ref_missing", ["associate", "{w}/nope", "{seq}", "--out", "{out}"], ["nope/map.npz", "missing"]),
    Case("cur_missing", ["associate", "{ref}", "{w}/nope", "--out", "{out}"], ["nope", "missing"]),
    # associate: where it writes
    Case("assoc_out_is_ref_overwrite", ["associate", "{ref}", "{seq}", "--out", "{ref}", "--overwrite"], ["reference REF"]),
    Case("assoc_out_inside_ref", ["associate", "{ref}", "{seq}", "--out", "{ref}/next"], ["lies inside", "REF"]),
    Case("assoc_out_is_cur_overwrite", ["associate", "{ref}", "{seq}", "--out", "{seq}", "--overwrite"],
         ["current session CUR"]),
    Case("assoc_out_contains_cur", ["associate", "{ref}", "{seq}", "--out", "{w}", "--overwrite"], ["contains"]),
    Case("assoc_bad_ref_gate", ASSOC + ["--set", "association.ref_gate_m=-1"], ["association.ref_gate_m", "(0, inf)"]),
    Case("assoc_foreign_out_overwrite", ASSOC + ["--overwrite"], ["not written by fruittrack"], mkdir_with_file("out")),
    # eval
    Case("eval_pred_is_gt", ["eval", "{seq}", "--pred", "{seq}"], ["ground truth GT"]),
    Case("eval_pred_inside_gt", ["eval", "{seq}", "--pred", "{seq}/rgb"], ["ground truth GT"]),
    Case("eval_pred_is_a_sequence", ["eval", "{seq}", "--pred", "{w}/seq2"], ["seq2", "sequence folder"],
         lambda w: shutil.copytree(w / "seq", w / "seq2")),
    Case("eval_gt_poses_nan", EVAL, ["seq/gt_poses.txt", "finite"],
         poses_edit("seq/gt_poses.txt", lambda r: set_value(r, 2, 11, "nan"))),
    Case("eval_gt_poses_non_rigid", EVAL, ["seq/gt_poses.txt", "rotation"], poses_edit("seq/gt_poses.txt", scale_rotation)),
    Case("eval_gt_mask_truncated", EVAL, ["seq/instances_masks/000000.png"], truncate("seq/instances_masks/000000.png")),
    Case("eval_out_is_gt", EVAL + ["--out", "{seq}", "--overwrite"], ["ground truth GT"]),
    Case("eval_out_inside_gt", EVAL + ["--out", "{seq}/eval"], ["lies inside", "GT"]),
    Case("eval_out_is_pred", EVAL + ["--out", "{ref}", "--overwrite"], ["prediction --pred"]),
    Case("eval_out_in_pred_masks", EVAL + ["--out", "{ref}/masks", "--overwrite"], ["prediction --pred"]),
    Case("eval_out_contains_config", EVAL + ["--config", "{w}/o/c.yaml", "--out", "{w}/o", "--overwrite"],
         ["--config file"], write("o/c.yaml", "seed: 1\n")),
    Case("eval_ref_gt_alone", EVAL + ["--ref-gt", "{seq}"], ["--ref-pred"]),
    Case("eval_pred_missing", ["eval", "{seq}", "--pred", "{w}/nope"], ["nope", "not a folder"]),
    Case("eval_bad_threshold", EVAL + ["--set", "evaluation.mot_threshold=0"], ["evaluation.mot_threshold", "(0, 1]"]),
    Case("eval_foreign_out_overwrite", EVAL + ["--out", "{out}", "--overwrite"], ["not written by fruittrack"],
         mkdir_with_file("out")),
    Case("eval_pred_npz_nan", EVAL, ["ref/map.npz", "finite"], npz_edit(lambda d: d["poses"].__setitem__((0, 0, 0), np.nan))),
    # simulate
    Case("sim_foreign_out_overwrite", SIM + ["--overwrite"], ["not written by fruittrack"], mkdir_with_file("out")),
    Case("sim_out_is_file", SIM, ["out", "is a file"], write("out", "x"), rc=2),
    Case("sim_tiny_width", SIM + ["--set", "simulation.width=8"], ["simulation.width", "[16, inf)"]),
    Case("sim_zero_fps", SIM + ["--set", "simulation.fps=0"], ["simulation.fps", "(0, inf)"]),
    Case("sim_diameters_inverted", SIM + ["--set", "simulation.fruit_min_diameter_m=0.5"],
         ["simulation.fruit_min_diameter_m", "fruit_max_diameter_m"]),
    Case("sim_hole_fraction", SIM + ["--set", "simulation.depth_hole_fraction=1.5"],
         ["simulation.depth_hole_fraction", "[0, 1]"]),
    Case("sim_out_contains_config", SIM + ["--config", "{w}/out/c.yaml", "--overwrite"], ["--config file"],
         write("out/c.yaml", "seed: 1\n")),
    # fruittrack config
    Case("config_cmd_binary", ["config", "--config", "{w}/c.yaml"], ["c.yaml", "not a text file"], write("c.yaml", BIN)),
    Case("config_cmd_yaml_error", ["config", "--config", "{w}/c.yaml"], ["c.yaml", "line 1"], write("c.yaml", "a: [1, 2")),
    Case("config_cmd_voxel", ["config", "--set", "mapping.voxel_size_m=-1"], ["mapping.voxel_size_m", "(0, inf)"]),
    Case("config_cmd_type", ["config", "--set", "tracking.gate_m=wide"], ["tracking.gate_m", "(0, inf)"]),
    Case("config_cmd_unranged_inf", ["config", "--set", "alignment.stable_max_m=.inf"], ["alignment.stable_max_m", "finite"]),
]


def _bad_values(rng: Range, base) -> list:
    """Values just outside a Range (the open end itself, else one unit beyond), NaN and infinity for floats."""
    vals = []
    if rng.lo is not None:
        vals.append(rng.lo if rng.lo_open else rng.lo - 1)
    if rng.hi is not None:
        vals.append(rng.hi if rng.hi_open else rng.hi + 1)
    if base is float:
        vals += [float("nan"), float("inf")] if rng.hi is None else [float("nan")]
    return vals


def schema_cases() -> list[Case]:
    """One case per bad value of every numeric setting with a declared range, through ``fruittrack config``."""
    cases = []

    def walk(cls, prefix):
        hints = typing.get_type_hints(cls, include_extras=True)
        for f in dataclasses.fields(cls):
            key = f"{prefix}.{f.name}" if prefix else f.name
            tp = hints[f.name]
            base, rng = _field_range(tp)
            if dataclasses.is_dataclass(base):
                walk(base, key)
            elif rng is not None and base in (int, float):
                for v in _bad_values(rng, base):
                    text = ".nan" if v != v else (".inf" if v == float("inf") else repr(v))
                    cases.append(Case(f"schema_{key}={text}", ["config", "--set", f"{key}={text}"],
                                      [key, str(rng)] if v == v and v != float("inf") else [key, "finite"]))

    walk(Config, "")
    return cases


SCHEMA_CASES = schema_cases()


def run_case(case: Case, base: Path, work: Path, capfd) -> None:
    shutil.copytree(base / "seq", work / "seq")
    shutil.copytree(base / "ref", work / "ref")
    if case.setup is not None:
        case.setup(work)
    fmt = dict(w=work, seq=work / "seq", ref=work / "ref", out=work / "out")
    argv = ["-q"] + [str(a).format(**fmt) for a in case.argv]
    before = tree_hash(work)
    capfd.readouterr()
    rc = main(argv)
    cap = capfd.readouterr()
    lines = error_lines(cap.err)
    assert rc == case.rc, (argv, cap.err)
    if rc == 2:  # a usage error, reported by click: "Usage: ..." and one "Error: ..." line
        lines = [line for line in lines if line.startswith("Error: ")]
    assert len(lines) == 1, f"expected exactly one error line, got: {cap.err!r}"
    assert lines[0].startswith("fruittrack: error: " if rc == 1 else "Error: "), lines
    assert "Traceback" not in cap.err and "\x1b[" not in cap.err + cap.out
    for part in case.cause:
        assert str(part).format(**fmt).replace(str(work) + "/", "") in lines[0].replace(str(work) + "/", ""), \
            (part, lines[0])
    assert tree_hash(work) == before, "an input changed, or an output or staging folder was left"


@pytest.mark.parametrize("case", INPUT_CASES, ids=lambda c: c.name)
def test_bad_input_is_refused(case, base, tmp_path, capfd):
    run_case(case, base, tmp_path, capfd)


@pytest.mark.parametrize("case", SCHEMA_CASES, ids=lambda c: c.name)
def test_bad_setting_is_refused_by_config(case, capfd):
    capfd.readouterr()
    rc = main(case.argv)
    cap = capfd.readouterr()
    lines = error_lines(cap.err)
    assert rc == 1 and len(lines) == 1 and cap.out == "", cap
    assert all(part in lines[0] for part in case.cause), (case.cause, lines[0])


@pytest.mark.parametrize("command", ["map", "associate", "eval", "simulate"])
def test_every_command_refuses_bad_settings_before_work(command, base, tmp_path, capfd):
    """A sample of the schema's bad values through each command: refused, nothing written."""
    argv = {"map": MAPG, "associate": ASSOC, "eval": EVAL, "simulate": SIM}[command]
    for case in SCHEMA_CASES[::15]:
        run_case(Case(case.name, argv + case.argv[1:], case.cause), base, tmp_path / case.name.replace("/", "_"),
                 capfd)


def test_suite_size():
    assert len(INPUT_CASES) + len(SCHEMA_CASES) >= 100


# ------------------------------------------------------------------------------------------- what is accepted


def test_runs_never_modify_their_inputs_and_overwrite_replaces_own_output(base, tmp_path, capfd):
    shutil.copytree(base / "seq", tmp_path / "seq")
    shutil.copytree(base / "ref", tmp_path / "ref")
    seq, ref, out = tmp_path / "seq", tmp_path / "ref", tmp_path / "out"
    before = {"seq": tree_hash(seq), "ref": tree_hash(ref)}
    assert main(["-q", "map", str(seq), "--out", str(out)]) == 0  # ICP
    assert main(["-q", "map", str(seq), "--out", str(out), "--overwrite", *GIVEN]) == 0  # replaces its own output
    assert main(["-q", "associate", str(ref), str(seq), "--out", str(tmp_path / "assoc")]) == 0
    assert main(["-q", "eval", str(seq), "--pred", str(tmp_path / "assoc"), "--ref-gt", str(seq),
                 "--ref-pred", str(ref), "--out", str(tmp_path / "ev")]) == 0
    assert main(["-q", "eval", str(seq), "--pred", str(out)]) == 0  # PRED/eval, the default
    assert main(["-q", "eval", str(seq), "--pred", str(out)]) == 0  # ... replaced on every run
    assert {"seq": tree_hash(seq), "ref": tree_hash(ref)} == before
    assert (out / "eval" / "metrics.json").is_file()
    assert not [p for p in tmp_path.rglob(".*tmp-*")]
    mask = os.umask(0o022)
    os.umask(mask)
    for folder in (out, tmp_path / "assoc", tmp_path / "ev", out / "eval"):
        assert folder.stat().st_mode & 0o777 == 0o777 & ~mask  # not mkdtemp's 0700


def test_empty_map_is_written_and_read_back(base, tmp_path, capfd):
    """Nothing inside the fruit gate: a valid empty map (Open3D cannot write a PLY without points)."""
    from fruittrack.outputs import read_labelled_ply, read_map_output

    out = tmp_path / "empty"
    gate = ["--set", "dataset.depth_min_m=0.1", "--set", "dataset.depth_max_m=0.2"]
    # the preflight of `map` (fruittrack check) refuses a gate without points before any work ...
    assert main(["-q", "map", str(base / "seq"), "--out", str(out), *GIVEN, *gate]) == 1 and not out.exists()
    capfd.readouterr()
    # ... and without it the map is written, empty and valid
    assert main(["-q", "map", str(base / "seq"), "--out", str(out), *GIVEN, *gate, "--set", "input.preflight=false"]) == 0
    pts, cols, labels = read_labelled_ply(out / "map.ply")
    m = read_map_output(out)
    assert len(pts) == len(m.points) == len(labels) == 0 and len(m.fruits) == 0 and len(m.poses) == N_FRAMES
    assert "\x1b[" not in capfd.readouterr().err


def test_derived_values_are_recorded(base, tmp_path):
    from fruittrack.config import load_config
    from fruittrack.odometry import icp_depth_range_m, icp_voxel_sizes_m

    out = tmp_path / "m"
    assert main(["-q", "map", str(base / "seq"), "--out", str(out), "--set", "odometry.depth_max_m=1.5"]) == 0
    cfg = load_config(out / "config.yaml")  # the derived: block is ignored on load
    assert cfg.odometry.depth_max_m == 1.5
    derived = yaml.safe_load((out / "config.yaml").read_text())["derived"]
    import json

    assert json.loads((out / "summary.json").read_text())["derived"] == derived == resolve(cfg)
    assert derived["icp_depth_range_m"] == list(icp_depth_range_m(cfg)) == [0.4, 1.5]
    assert derived["icp_voxel_size_m"] == icp_voxel_sizes_m(cfg)[0] == pytest.approx(0.015)
    assert derived["icp_image_stride"] == 8


def test_error_line_starts_on_a_fresh_line_after_the_progress_bar(base, tmp_path, capfd):
    shutil.copytree(base / "seq", tmp_path / "seq")
    truncate("seq/rgb/000003.png")(tmp_path)  # fails after three frames with the bar on screen
    capfd.readouterr()
    assert main(["map", str(tmp_path / "seq"), "--out", str(tmp_path / "o"), *GIVEN,
                 "--set", "dataset.prefetch_frames=0"]) == 1
    err = capfd.readouterr().err
    last = err.splitlines()[-1]
    assert last.startswith("fruittrack: error: ") and "000003.png" in last, err  # its own line, not after the bar
    assert not (tmp_path / "o").exists() and not list(tmp_path.glob(".o.tmp-*"))


def test_eof_is_not_taken_for_ctrl_c(base, tmp_path, capfd, monkeypatch):
    """An EOFError inside a command (click would report 'aborted', exit 130) is an error, exit 1."""
    import fruittrack.pipeline as pipeline

    def eof(*a, **k):
        raise EOFError("read past the end")

    monkeypatch.setattr(pipeline, "read_map_output", eof)
    capfd.readouterr()
    assert main(["-q", "associate", str(base / "ref"), str(base / "seq"), "--out", str(tmp_path / "o")]) == 1
    lines = error_lines(capfd.readouterr().err)
    assert len(lines) == 1 and "end of file" in lines[0] and "aborted" not in lines[0]


def test_emulator_is_built_from_its_config_section(base):
    """No second default: the factory's emulator has the config's false-positive rate and miss correlation."""
    from fruittrack.config import SegmentationConfig
    from fruittrack.io import Sequence
    from fruittrack.segmentation import make_segmenter

    cfg = SegmentationConfig(method="emulator")
    emu = make_segmenter(cfg, Sequence(base / "seq"))
    assert emu.fp_rate == cfg.emulator.false_positives_per_frame == 0.8
    assert emu.corr_frames == cfg.emulator.miss_correlation_frames == 2.5


# --------------------------------------------------------------------------------------------- signals


@pytest.fixture(scope="module")
def long_seq(tmp_path_factory) -> Path:
    """The tiny sequence, 2000 frames: a map run that lasts long enough to be interrupted (it maps 500-700 frames/s,
    and its first mask reaches the staging folder through the writer thread some frames late)."""
    return write_tiny_sequence(tmp_path_factory.mktemp("fuzz_long") / "seq", frames=2000)


@pytest.mark.slow
@pytest.mark.parametrize("sig, rc", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_removes_the_staging_folder(sig, rc, long_seq, tmp_path):
    """A real process, interrupted while it writes masks into its staging folder: nothing is left behind."""
    out = tmp_path / "out"
    before = tree_hash(long_seq)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    # a default disposition in the child whatever this process inherited or was given by an earlier test (a
    # process started with SIGINT ignored keeps ignoring it, as background jobs of a shell do)
    proc = subprocess.Popen([sys.executable, "-m", "fruittrack.cli", "-q", "map", str(long_seq), "--out", str(out),
                             *GIVEN], stderr=subprocess.PIPE, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while not list(tmp_path.glob(".out.tmp-*/masks/*.png")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    assert proc.poll() is None, proc.stderr.read()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == rc, err
    assert not out.exists() and not list(tmp_path.iterdir()), list(tmp_path.iterdir())
    assert b"Traceback" not in err and len(error_lines(err.decode())) == 1, err
    assert tree_hash(long_seq) == before


def test_a_float_without_declared_range_is_still_checked_finite():
    """Fields added later without a Range (e.g. a new odometry setting) get the finiteness check for free."""
    from fruittrack.config import ConfigError, check_ranges

    @dataclass
    class Section:
        threshold_m: float = 0.1
        band_m: Optional[float] = None
        steps: int = 3

    check_ranges(Section(band_m=-2.0), "odometry")  # no range declared: any finite value
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ConfigError, match=r"odometry\.threshold_m: expected a finite number"):
            check_ranges(Section(threshold_m=bad), "odometry")
    with pytest.raises(ConfigError, match=r"odometry\.band_m"):
        check_ranges(Section(band_m=float("-inf")), "odometry")
