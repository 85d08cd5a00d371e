"""Reading and writing the sequence layout of the seed 000 reference code (see DATA.md in the README).

A sequence folder holds ``rgb/``, ``depth/``, ``params.yaml`` and optionally ``poses.txt``, ``gt_poses.txt``,
``instances_masks/``, ``gt_map.ply`` + ``gt_labels.txt``. Frames are paired by identical file stem.
Colour images are returned as RGB uint8 (H,W,3), depth as float32 metres (H,W) with 0 for no measurement.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from .errors import InputError, OutputError

log = logging.getLogger(__name__)

RGB_EXTS = (".png", ".jpg", ".jpeg")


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
    return poses


def format_kitti_poses(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9g}" for v in T[:3, :].reshape(-1)) + "\n" for T in poses)


# --------------------------------------------------------------------------------------------- images


def read_image(path: Path, flags: int | None = None) -> np.ndarray:
    import cv2

    flags = cv2.IMREAD_UNCHANGED if flags is None else flags
    img = cv2.imread(str(path), flags)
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


def write_png(path: Path, img: np.ndarray) -> None:
    """PNG writer; uint8 (H,W,3) arrays are taken as RGB."""
    if img.ndim == 3:
        img = img[:, :, ::-1]
    Path(path).write_bytes(encode_png(np.ascontiguousarray(img)))


def write_label_png(path: Path, labels: np.ndarray) -> None:
    if labels.size and (labels.min() < 0 or labels.max() > 65535):
        raise OutputError(f"{path}: instance ids must lie in 0..65535 to fit a uint16 PNG")
    write_png(path, labels.astype(np.uint16))


# --------------------------------------------------------------------------------------------- camera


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
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise InputError(path, f"expected YAML with width, height, intrinsics, extrinsics ({e})") from None
    if not isinstance(data, dict):
        raise InputError(path, "expected a YAML mapping with width, height, intrinsics, extrinsics")
    try:
        width, height = int(data["width"]), int(data["height"])
        K = np.asarray(data["intrinsics"], dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError("intrinsics must be a 3x3 matrix")
        ext = data.get("extrinsics", [[0, 0, 0], [0, 0, 0, 1]])
        t = np.asarray(ext[0], dtype=np.float64).reshape(3)
        q = np.asarray(ext[1], dtype=np.float64).reshape(4)
        if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
            raise ValueError("extrinsics quaternion must be non-zero")
        scale = depth_scale_override or float(data.get("depth_scale") or 1000.0)
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise InputError(path, f"expected width, height, intrinsics (3x3), extrinsics ([t], [qx qy qz qw]): {e}") from None
    if width <= 0 or height <= 0 or K[0, 0] <= 0 or K[1, 1] <= 0 or scale <= 0:
        raise InputError(path, "width, height, focal lengths and depth_scale must be positive")
    return Camera(width, height, K, make_T(quat_xyzw_to_R(q), t), scale)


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
    """A recorded session in the reference layout, read lazily frame by frame."""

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
        self.poses = self._optional_poses("poses.txt")
        self.gt_poses = self._optional_poses("gt_poses.txt")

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


@contextlib.contextmanager
def atomic_output_dir(out: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a staging folder beside ``out``; rename it to ``out`` only when the block succeeds.

    An interrupted or failed run leaves no half-written output folder behind.
    """
    out = Path(out)
    if out.exists() and not overwrite:
        if not out.is_dir() or any(out.iterdir()):
            raise OutputError(f"{out}: exists; choose another output folder or pass --overwrite")
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
    except OSError as e:
        raise OutputError(f"{out}: cannot create the output folder ({e.strerror})") from None
    try:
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


def write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
