"""TUM RGB-D benchmark folders (Sturm et al. 2012): rgb.txt, depth.txt, optional groundtruth.txt, images named
by timestamp. Colour and depth are paired by nearest timestamp, one to one, as the benchmark's ``associate.py``;
ground truth is the nearest pose within the same tolerance. Depth PNGs hold 5000 per metre.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import Camera, Sequence, read_params
from .base import FrameSelection

log = logging.getLogger(__name__)

TUM_DEPTH_SCALE = 5000.0
# The benchmark's published intrinsics of its three Kinects (fx, fy, cx, cy; 640x480; images not undistorted).
TUM_CAMERAS = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}


def is_tum_folder(path: Path) -> bool:
    return path.is_dir() and (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()


def read_tum_list(path: Path) -> tuple[np.ndarray, list]:
    """``timestamp value...`` lines (``#`` comments) -> times (N,) and the rest of each line as a list of strings."""
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror}); expected 'timestamp filename' lines") from None
    times, rest = [], []
    for n, line in enumerate(text.splitlines(), 1):
        parts = line.replace(",", " ").split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            times.append(float(parts[0]))
        except ValueError:
            raise InputError(path, f"line {n}: expected a timestamp in seconds first, got {parts[0]!r}") from None
        rest.append(parts[1:])
    return np.array(times, dtype=np.float64), rest


def associate(first: np.ndarray, second: np.ndarray, max_difference: float, offset: float = 0.0) -> list:
    """Index pairs (i, j), one to one, of ``first`` and ``second`` times within ``max_difference``: the closest
    pairs first, as ``associate.py`` of the TUM benchmark (there an all-pairs sort; here a window per time).
    Sorted by ``i``."""
    order = np.argsort(second, kind="stable")
    s = second[order]
    cand = []
    for i, a in enumerate(first):
        lo = np.searchsorted(s, a - offset - max_difference, "left")
        hi = np.searchsorted(s, a - offset + max_difference, "right")
        for k in range(lo, hi):
            d = abs(a - (s[k] + offset))
            if d < max_difference:
                cand.append((d, a, s[k], i, int(order[k])))
    cand.sort()  # as associate.py: by difference, then by the times themselves
    used_a, used_b, pairs = set(), set(), []
    for _, _, _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def associate_in_order(first: np.ndarray, second: np.ndarray, max_difference: float) -> list:
    """Index pairs (i, j): each ``first`` time, in time order, takes the nearest ``second`` time within
    ``max_difference`` not taken before (a streaming rule; the converted TUM copy in the test data was made so)."""
    order = np.argsort(second, kind="stable")
    s = second[order]
    used, pairs = set(), []
    for i in np.argsort(first, kind="stable"):
        a = first[i]
        lo = np.searchsorted(s, a - max_difference, "left")
        hi = np.searchsorted(s, a + max_difference, "right")
        best = min(((abs(s[k] - a), k) for k in range(lo, hi) if k not in used and abs(s[k] - a) < max_difference),
                   default=None)
        if best is not None:
            used.add(best[1])
            pairs.append((int(i), int(order[best[1]])))
    return sorted(pairs)


def pair_times(first: np.ndarray, second: np.ndarray, max_difference: float, rule: str) -> list:
    """One-to-one pairs of two streams' times by ``rule``: closest_first (TUM's associate.py) or in_order."""
    if rule == "closest_first":
        return associate(first, second, max_difference)
    if rule == "in_order":
        return associate_in_order(first, second, max_difference)
    raise ValueError(f"unknown pairing rule {rule!r}")


def nearest(times: np.ndarray, query: np.ndarray, max_difference: float) -> np.ndarray:
    """Index into ``times`` of the nearest time to each query, -1 where none is within ``max_difference``."""
    order = np.argsort(times, kind="stable")
    t = times[order]
    k = np.clip(np.searchsorted(t, query), 1, max(len(t) - 1, 1))
    if len(t) == 0:
        return np.full(len(query), -1)
    lo = np.clip(k - 1, 0, len(t) - 1)
    hi = np.clip(k, 0, len(t) - 1)
    pick = np.where(np.abs(t[lo] - query) <= np.abs(t[hi] - query), lo, hi)
    out = order[pick]
    return np.where(np.abs(times[out] - query) < max_difference, out, -1)


def tum_camera(root: Path, name: str | None, depth_scale: float | None) -> Camera:
    """params.yaml in the folder, else the benchmark's camera ``name`` (fr1/fr2/fr3, guessed from the folder name
    when None)."""
    from ..geometry import make_T

    if name is None and (root / "params.yaml").is_file():
        cam = read_params(root / "params.yaml", depth_scale)
        return cam if depth_scale or "depth_scale" in (root / "params.yaml").read_text() else \
            Camera(cam.width, cam.height, cam.K, cam.T_base_from_cam, TUM_DEPTH_SCALE)
    if name is None:
        m = re.search(r"(?:freiburg|fr)([123])", root.resolve().name.lower())
        if m is None:
            raise InputError(root, "cannot tell which TUM camera recorded this folder: pass "
                                   "--set input.tum_camera=fr1|fr2|fr3 or put a params.yaml (intrinsics) beside rgb.txt")
        name = f"fr{m.group(1)}"
    fx, fy, cx, cy = TUM_CAMERAS[name]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    log.info("%s: TUM camera %s (fx %.1f fy %.1f cx %.1f cy %.1f)", root, name, fx, fy, cx, cy)
    return Camera(640, 480, K, make_T(), float(depth_scale or TUM_DEPTH_SCALE))


def _quat_pose(row: list, path: Path) -> np.ndarray:
    from ..geometry import make_T, quat_xyzw_to_R

    try:
        v = np.array(row[:7], dtype=np.float64)
    except ValueError:
        raise InputError(path, "expected 'timestamp tx ty tz qx qy qz qw' lines") from None
    if len(v) != 7:
        raise InputError(path, "expected 'timestamp tx ty tz qx qy qz qw' lines")
    return make_T(quat_xyzw_to_R(v[3:7]), v[:3])


class TumSequence(Sequence):
    """A TUM RGB-D folder read lazily; the decoding and size checks are those of ``io.Sequence``."""

    format = "tum"

    def __init__(self, root: str | Path, depth_scale: float | None = None, selection: FrameSelection = FrameSelection(),
                 tolerance_s: float = 0.02, camera_name: str | None = None, pairing: str = "in_order"):
        from ..geometry import invert

        self.root = Path(root)
        if not is_tum_folder(self.root):
            raise InputError(self.root, "not a TUM RGB-D folder; expected rgb.txt and depth.txt")
        self.camera = tum_camera(self.root, camera_name, depth_scale)
        t_rgb, f_rgb = read_tum_list(self.root / "rgb.txt")
        t_depth, f_depth = read_tum_list(self.root / "depth.txt")
        pairs = pair_times(t_rgb, t_depth, tolerance_s, pairing)
        if not pairs:
            raise InputError(self.root / "depth.txt", f"no depth image within {tolerance_s} s of any colour image "
                                                      "(rgb.txt); raise input.sync_tolerance_s if the clocks differ")
        log.info("%s: %d colour, %d depth images, %d pairs within %.3f s", self.root, len(t_rgb), len(t_depth),
                 len(pairs), tolerance_s)
        pairs = [pairs[k] for k in selection.indices(len(pairs))]
        self.timestamps = np.array([t_rgb[i] for i, _ in pairs])
        self.stems, self._rgb, self._depth = [], {}, {}
        for i, j in pairs:
            if not f_rgb[i] or not f_depth[j]:
                raise InputError(self.root / "rgb.txt", "expected 'timestamp filename' lines")
            rgb, depth = self.root / f_rgb[i][0], self.root / f_depth[j][0]
            stem = rgb.stem
            self.stems.append(stem)
            self._rgb[stem], self._depth[stem] = rgb, depth
        if len(set(self.stems)) != len(self.stems):
            raise InputError(self.root / "rgb.txt", "colour file names must be unique")
        self.masks_dir = self.root / "instances_masks"
        self.poses = None
        self.gt_poses = None
        gt = self.root / "groundtruth.txt"
        if gt.is_file():
            t_gt, rows = read_tum_list(gt)
            k = nearest(t_gt, self.timestamps, tolerance_s)
            if (k < 0).any():
                log.warning("%s: %d of %d frames have no ground-truth pose within %.3f s; no gt_poses", gt,
                            int((k < 0).sum()), len(k), tolerance_s)
            else:
                T_cam_from_base = invert(self.camera.T_base_from_cam)
                self.gt_poses = np.array([_quat_pose(rows[j], gt) @ T_cam_from_base for j in k]).reshape(-1, 4, 4)
