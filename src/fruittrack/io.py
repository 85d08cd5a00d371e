"""Reading and writing the sequence layout of the authors' code (Lobefaro et al. 2025; see the README's "Input: a
sequence folder").

A sequence folder holds ``rgb/``, ``depth/``, ``params.yaml`` and optionally ``poses.txt``, ``gt_poses.txt``,
``instances_masks/``, ``gt_map.ply`` + ``gt_labels.txt``. Frames are paired by identical file stem.
Colour images are returned as RGB uint8 (H,W,3), depth as float32 metres (H,W) with 0 for no measurement.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from .errors import InputError, OutputError

log = logging.getLogger(__name__)

RGB_EXTS = (".png", ".jpg", ".jpeg")
# Rotations of pose files: KITTI files hold 6-9 significant digits (error ~1e-6); a scaled or sheared matrix is
# off by far more.
ROTATION_TOLERANCE = 1e-3
# A unit quaternion in params.yaml, within what a hand-typed 4-digit quaternion keeps.
QUATERNION_TOLERANCE = 1e-3


def import_open3d():
    """Open3D, imported on first use with its console output limited to errors: it prints warnings with ANSI
    colour codes straight to the terminal (and into logs that are not terminals); fruittrack reports problems
    itself."""
    import open3d as o3d

    if not getattr(import_open3d, "_quiet", False):
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        import_open3d._quiet = True
    return o3d


# --------------------------------------------------------------------------------------------- poses


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI pose file (12 numbers per line, row-major 3x4) -> (F,4,4)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(path, f"cannot read pose file ({e.strerror})") from None
    rows = [line.split() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, row in enumerate(rows):
        if len(row) != 12:
            raise InputError(path, f"line {i + 1}: expected 12 numbers (KITTI 3x4 pose), got {len(row)}")
        try:
            poses[i, :3, :] = np.array(row, dtype=np.float64).reshape(3, 4)
        except ValueError:
            raise InputError(path, f"line {i + 1}: expected 12 numbers (KITTI 3x4 pose)") from None
    check_rigid_poses(path, poses)
    return poses


def check_rigid_poses(path: str | Path, poses: np.ndarray, tol: float = ROTATION_TOLERANCE) -> None:
    """Every pose finite with an orthonormal rotation (|R^T R - I| <= tol, det R > 0), else InputError."""
    if not np.isfinite(poses).all():
        k = int(np.flatnonzero(~np.isfinite(poses).reshape(len(poses), -1).all(axis=1))[0])
        raise InputError(path, f"pose {k + 1}: expected finite numbers, got NaN or infinity")
    R = poses[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2)) if len(poses) else np.zeros(0)
    bad = np.flatnonzero((err > tol) | (np.linalg.det(R) <= 0) if len(poses) else err > tol)
    if len(bad):
        k = int(bad[0])
        raise InputError(path, f"pose {k + 1}: expected a rotation (orthonormal within {tol:g}, determinant +1), "
                               f"got |R^T R - I| = {err[k]:.3g}, det {np.linalg.det(R[k]):.3g}")


def format_kitti_poses(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9g}" for v in T[:3, :].reshape(-1)) + "\n" for T in poses)


# --------------------------------------------------------------------------------------------- images


def _truncated(data: bytes) -> Optional[str]:
    """Why ``data`` is not a complete PNG or JPEG file (None: it looks complete). Decoders print a warning and
    return a partly grey image for a truncated JPEG; the end markers are checked here instead."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return None if b"IEND" in data[-64:] else "truncated PNG (no IEND chunk at the end)"
    if data[:2] == b"\xff\xd8":
        return None if data.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9") else "truncated JPEG (no end-of-image marker)"
    return None


def read_image(path: Path, flags: int | None = None) -> np.ndarray:
    """A PNG or JPEG file as OpenCV reads it; a missing, truncated or undecodable file is an InputError."""
    import cv2

    flags = cv2.IMREAD_UNCHANGED if flags is None else flags
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read image ({e.strerror}); expected a PNG or JPEG file") from None
    why = _truncated(data)
    if why:
        raise InputError(path, f"{why}; expected a complete PNG or JPEG file")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if img is None:
        raise InputError(path, "unreadable image (expected a PNG or JPEG file)")
    return img


def read_rgb(path: Path) -> np.ndarray:
    import cv2

    img = read_image(path, cv2.IMREAD_COLOR)
    return img[:, :, ::-1].copy()


def read_label_png(path: Path) -> np.ndarray:
    """Instance-id PNG (uint16 or uint8, 0 = background) -> int32 (H,W)."""
    img = read_image(path)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise InputError(path, f"expected a single-channel uint8/uint16 instance-id PNG, got {img.dtype} "
                               f"with shape {img.shape}")
    return img.astype(np.int32)


def encode_png(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OutputError(f"cannot encode a {img.dtype} image of shape {img.shape} as PNG")
    return buf.tobytes()


def write_png(path: Path, img: np.ndarray, atomic: bool = False) -> None:
    """PNG writer; uint8 (H,W,3) arrays are taken as RGB. ``atomic``: through a temporary name (for a folder that
    is written in place, not staged by :func:`atomic_output_dir`)."""
    if img.ndim == 3:
        img = img[:, :, ::-1]
    data = encode_png(np.ascontiguousarray(img))
    if atomic:
        write_bytes_atomic(Path(path), data)
    else:
        Path(path).write_bytes(data)


def write_label_png(path: Path, labels: np.ndarray) -> None:
    if labels.size and (labels.min() < 0 or labels.max() > 65535):
        raise OutputError(f"{path}: instance ids must lie in 0..65535 to fit a uint16 PNG")
    write_png(path, labels.astype(np.uint16))


# --------------------------------------------------------------------------------------------- camera


def yaml_error_text(e: Exception) -> str:
    """One line for a YAML error: what is wrong and where (PyYAML's own message spans 4-8 lines)."""
    def at(mark) -> str:
        return f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""

    problem, context = getattr(e, "problem", None), getattr(e, "context", None)
    text = (problem or context or str(e).splitlines()[0]) + at(getattr(e, "problem_mark", None))
    if problem and context:
        text += f", {context}{at(getattr(e, 'context_mark', None))}"
    return text


def read_yaml(path: Path, expected: str):
    """The YAML document of a text file; an unreadable, binary or malformed file is one InputError line."""
    import yaml

    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror}); expected {expected}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(path, f"not a text file (invalid UTF-8); expected {expected}") from None
    if "\x00" in text:
        raise InputError(path, f"not a text file (NUL bytes); expected {expected}")
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise InputError(path, f"invalid YAML ({yaml_error_text(e)}); expected {expected}") from None


@dataclass(frozen=True)
class Camera:
    width: int
    height: int
    K: np.ndarray  # (3,3)
    T_base_from_cam: np.ndarray  # (4,4)
    depth_scale: float  # raw depth value per metre


def read_params(path: Path, depth_scale_override: float | None = None) -> Camera:
    import yaml

    from .geometry import make_T, quat_xyzw_to_R

    if not path.is_file():
        raise InputError(path, "missing; expected params.yaml with width, height, intrinsics, extrinsics")
    data = read_yaml(path, "a YAML mapping with width, height, intrinsics, extrinsics")
    if not isinstance(data, dict):
        raise InputError(path, "expected a YAML mapping with width, height, intrinsics, extrinsics")
    what = "expected width, height, intrinsics (3x3), extrinsics ([t], [qx qy qz qw]), depth_scale"
    try:
        width, height = _image_size(data, "width"), _image_size(data, "height")
        K = np.asarray(data["intrinsics"], dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"intrinsics: expected a 3x3 matrix, got shape {K.shape}")
        ext = data.get("extrinsics", [[0, 0, 0], [0, 0, 0, 1]])
        t = np.asarray(ext[0], dtype=np.float64).reshape(3)
        q = np.asarray(ext[1], dtype=np.float64).reshape(4)
        raw_scale = data.get("depth_scale")
        file_scale = 1000.0 if raw_scale is None else _number(raw_scale, "depth_scale")
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise InputError(path, f"{what}: {e}") from None
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not np.isfinite(K).all():
        raise InputError(path, "intrinsics: expected finite numbers, got NaN or infinity")
    if not (fx > 0 and fy > 0):
        raise InputError(path, f"intrinsics: expected positive focal lengths fx, fy, got {fx:g}, {fy:g}")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputError(path, f"intrinsics: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if not (0 <= cx < width and 0 <= cy < height):
        raise InputError(path, f"intrinsics: expected the principal point inside the {width}x{height} image, "
                               f"got ({cx:g}, {cy:g})")
    if not (np.isfinite(t).all() and np.isfinite(q).all()):
        raise InputError(path, "extrinsics: expected finite numbers, got NaN or infinity")
    if abs(np.linalg.norm(q) - 1.0) > QUATERNION_TOLERANCE:
        raise InputError(path, f"extrinsics: expected a unit quaternion [qx, qy, qz, qw], got norm "
                               f"{np.linalg.norm(q):.6g}")
    if not (np.isfinite(file_scale) and file_scale > 0):
        raise InputError(path, f"depth_scale: expected a positive number (raw depth units per metre), "
                               f"got {file_scale!r}")
    scale = float(depth_scale_override) if depth_scale_override is not None else file_scale
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(path, f"depth_scale: expected a positive number, got {scale!r} (dataset.depth_scale)")
    return Camera(width, height, K, make_T(quat_xyzw_to_R(q), t), scale)


def _number(v, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{key}: expected a number, got {v!r}")
    return float(v)


def _image_size(data: dict, key: str) -> int:
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not float(v).is_integer() or v < 1:
        raise ValueError(f"{key}: expected a positive integer number of pixels, got {v!r}")
    return int(v)


def write_params(path: Path, camera: Camera, comment: str | None = None) -> None:
    import yaml

    from .geometry import R_to_quat_xyzw

    T = camera.T_base_from_cam
    data = {
        "width": int(camera.width),
        "height": int(camera.height),
        "intrinsics": [[float(v) for v in row] for row in camera.K],
        "extrinsics": [[float(v) for v in T[:3, 3]], [float(v) for v in R_to_quat_xyzw(T[:3, :3])]],
        "depth_scale": float(camera.depth_scale),
    }
    text = (f"# {comment}\n" if comment else "") + yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    path.write_text(text)


# --------------------------------------------------------------------------------------------- sequence


@dataclass
class Frame:
    index: int
    stem: str
    rgb: np.ndarray  # (H,W,3) uint8, RGB
    depth_m: np.ndarray  # (H,W) float32, 0 = no measurement


class Sequence:
    """A recorded session in the authors' layout, read lazily frame by frame."""

    def __init__(self, root: str | Path, depth_scale: float | None = None, max_frames: int = -1):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(self.root, "not a folder; expected a sequence folder with rgb/, depth/, params.yaml")
        self.camera = read_params(self.root / "params.yaml", depth_scale)
        rgb_dir, depth_dir = self.root / "rgb", self.root / "depth"
        for d in (rgb_dir, depth_dir):
            if not d.is_dir():
                raise InputError(d, "missing; expected a folder of images")
        rgb = {p.stem: p for p in sorted(rgb_dir.iterdir()) if p.suffix.lower() in RGB_EXTS}
        depth = {p.stem: p for p in sorted(depth_dir.iterdir()) if p.suffix.lower() == ".png"}
        if not rgb:
            raise InputError(rgb_dir, "no colour images (expected <stem>.png or .jpg)")
        missing = sorted(set(rgb) - set(depth))
        if missing:
            raise InputError(depth_dir / f"{missing[0]}.png",
                             f"missing: {len(missing)} colour frame(s) have no depth image with the same stem")
        extra = sorted(set(depth) - set(rgb))
        if extra:
            raise InputError(rgb_dir / f"{extra[0]}.png",
                             f"missing: {len(extra)} depth frame(s) have no colour image with the same stem")
        self.stems = sorted(rgb)
        if max_frames is not None and max_frames > 0:
            self.stems = self.stems[:max_frames]
        self._rgb, self._depth = rgb, depth
        self.masks_dir = self.root / "instances_masks"

    @functools.cached_property
    def poses(self) -> np.ndarray | None:
        """``poses.txt`` (F,4,4) world_from_base, or None; read and checked on first use (``--poses given``)."""
        return self._optional_poses("poses.txt")

    @functools.cached_property
    def gt_poses(self) -> np.ndarray | None:
        """``gt_poses.txt`` (F,4,4), or None; read and checked on first use."""
        return self._optional_poses("gt_poses.txt")

    def _optional_poses(self, name: str) -> np.ndarray | None:
        p = self.root / name
        if not p.is_file():
            return None
        poses = read_kitti_poses(p)
        if len(poses) < len(self.stems):
            raise InputError(p, f"expected one pose per frame ({len(self.stems)}), got {len(poses)}")
        return poses[: len(self.stems)]

    def __len__(self) -> int:
        return len(self.stems)

    @property
    def has_masks(self) -> bool:
        return self.masks_dir.is_dir()

    def rgb_path(self, i: int) -> Path:
        return self._rgb[self.stems[i]]

    def depth_path(self, i: int) -> Path:
        return self._depth[self.stems[i]]

    def read_rgb(self, i: int) -> np.ndarray:
        path = self.rgb_path(i)
        img = read_rgb(path)
        self._check_size(path, img)
        return img

    def read_depth(self, i: int) -> np.ndarray:
        path = self.depth_path(i)
        raw = read_image(path)
        if raw.ndim != 2 or raw.dtype != np.uint16:
            raise InputError(path, f"expected a single-channel uint16 depth PNG, got {raw.dtype} with shape {raw.shape}")
        self._check_size(path, raw)
        return (raw.astype(np.float32) / np.float32(self.camera.depth_scale))

    def read_mask(self, i: int, folder: Path | None = None) -> np.ndarray:
        """Instance ids (H,W) int32 of frame i from ``folder`` (default instances_masks/)."""
        folder = self.masks_dir if folder is None else Path(folder)
        path = folder / f"{self.stems[i]}.png"
        if not path.is_file():
            raise InputError(path, "missing; expected an instance-id PNG for every frame")
        mask = read_label_png(path)
        self._check_size(path, mask)
        return mask

    def frame(self, i: int) -> Frame:
        return Frame(i, self.stems[i], self.read_rgb(i), self.read_depth(i))

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)

    def _check_size(self, path: Path, img: np.ndarray) -> None:
        h, w = img.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise InputError(path, f"expected {self.camera.width}x{self.camera.height} (params.yaml), got {w}x{h}")


def write_frame(root: Path, stem: str, rgb: np.ndarray, depth_m: np.ndarray, depth_scale: float,
                instance_ids: np.ndarray | None = None) -> None:
    """Write one frame of a sequence (folders must exist or are created)."""
    for sub in ("rgb", "depth") + (("instances_masks",) if instance_ids is not None else ()):
        (root / sub).mkdir(parents=True, exist_ok=True)
    write_png(root / "rgb" / f"{stem}.png", rgb)
    raw = np.clip(np.round(depth_m.astype(np.float64) * depth_scale), 0, 65535).astype(np.uint16)
    write_png(root / "depth" / f"{stem}.png", raw)
    if instance_ids is not None:
        write_label_png(root / "instances_masks" / f"{stem}.png", instance_ids)


# --------------------------------------------------------------------------------------------- outputs


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_output_dir(out: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a staging folder beside ``out``; rename it to ``out`` only when the block succeeds.

    An interrupted or failed run leaves no half-written output folder behind. An existing ``out`` is replaced
    only with ``overwrite`` and only when fruittrack wrote it (:func:`fruittrack.safety.check_replaceable`); the
    new folder carries the marker that allows that, and the mode of a normal folder (0777 less the umask, where
    ``tempfile.mkdtemp`` gives 0700).
    """
    from .safety import MARKER, MARKER_TEXT, check_replaceable

    out = Path(out)
    check_replaceable(out, overwrite)
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
    except OSError as e:
        raise OutputError(f"{out}: cannot create the output folder ({e.strerror})") from None
    try:
        os.chmod(stage, 0o777 & ~_umask())
        (stage / MARKER).write_text(MARKER_TEXT)
        yield stage
        if out.exists():
            backup = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=parent))
            os.replace(out, backup / "old")
            os.replace(stage, out)
            shutil.rmtree(backup, ignore_errors=True)
        else:
            os.replace(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to a temporary name beside ``path``, then rename: readers never see half a file."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_text_atomic(path: Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def read_csv_rows(path: str | Path, expected: str) -> list[dict]:
    """The rows of a CSV file with a header line, as dicts; an unreadable file is an :class:`InputError` naming
    ``expected``."""
    import csv

    try:
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror}); expected {expected}") from None
