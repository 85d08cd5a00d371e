"""Outputs of ``track-video``: MOTChallenge tracks, camera poses (KITTI and TUM), the landmarks PLY with ids, the
fruit table, a picture of the tracks over a frame and one of the landmarks from above."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry import R_to_quat_xyzw
from ..visualize import instance_colors
from .mot_io import format_mot


def tracks_text(track_rows: list) -> str:
    """``track_rows``: (frame index 0-based, id, box xyxy, score) -> MOTChallenge tracker rows (1-based frames)."""
    if not track_rows:
        return ""
    f = np.array([r[0] + 1 for r in track_rows])
    ids = np.array([r[1] for r in track_rows])
    boxes = np.array([r[2] for r in track_rows], np.float64).reshape(-1, 4)
    conf = np.array([r[3] for r in track_rows], np.float64)
    return format_mot(f, ids, boxes, conf)


def tum_text(T_world_from_cam: np.ndarray, timestamps: np.ndarray) -> str:
    """TUM trajectory format: ``timestamp tx ty tz qx qy qz qw`` per line."""
    lines = []
    for t, T in zip(timestamps, T_world_from_cam):
        q = R_to_quat_xyzw(T[:3, :3])
        lines.append(f"{t:.6f} " + " ".join(f"{v:.9g}" for v in (*T[:3, 3], *q)) + "\n")
    return "".join(lines)


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory -> (timestamps (F,), T_world_from_cam (F,4,4))."""
    from ..errors import InputError
    from ..geometry import make_T, quat_xyzw_to_R

    rows = [l.split() for l in Path(path).read_text().splitlines() if l.strip() and not l.startswith("#")]
    try:
        a = np.array(rows, np.float64).reshape(-1, 8)
    except ValueError:
        raise InputError(path, "expected 8 numbers per line (timestamp tx ty tz qx qy qz qw)") from None
    return a[:, 0], np.array([make_T(quat_xyzw_to_R(r[4:8]), r[1:4]) for r in a]).reshape(-1, 4, 4)


def fruits_csv(fruits: list, stems: list) -> str:
    lines = ["id,x,y,z,n_observations,first_frame,last_frame"]
    for lm in sorted(fruits, key=lambda l: l.id):
        x = lm.X if lm.X is not None else np.full(3, np.nan)
        fs = sorted(lm.boxes)
        lines.append(f"{lm.id},{x[0]:.6f},{x[1]:.6f},{x[2]:.6f},{len(fs)},{stems[fs[0]]},{stems[fs[-1]]}")
    return "\n".join(lines) + "\n"


def write_landmarks_ply(path: Path, points: np.ndarray, colors: np.ndarray, ids: np.ndarray) -> None:
    """Binary little-endian PLY: ``float x y z``, ``uchar red green blue``, ``int instance_id`` (the fruit id, 0 for
    generic points): the layout of map.ply, readable by Open3D's tensor API and plyfile."""
    from ..errors import OutputError

    if ids.size and (ids.max() > np.iinfo(np.int32).max or ids.min() < np.iinfo(np.int32).min):
        raise OutputError(f"{path}: ids do not fit int32")
    n = len(points)
    header = ("ply\nformat binary_little_endian 1.0\ncomment fruittrack track-video landmarks\n"
              f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty int instance_id\nend_header\n")
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1"),
                             ("id", "<i4")])
    if n:
        rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
        rec["r"], rec["g"], rec["b"] = colors[:, 0], colors[:, 1], colors[:, 2]
        rec["id"] = ids
    Path(path).write_bytes(header.encode("ascii") + rec.tobytes())


def landmark_cloud(fruits: list, generic: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, colours and ids (fruit id, 0 for generic points) of the landmarks PLY."""
    fx = [lm for lm in fruits if lm.X is not None]
    pts = np.vstack([np.array([lm.X for lm in fx]).reshape(-1, 3), generic.reshape(-1, 3)])
    ids = np.concatenate([np.array([lm.id for lm in fx], np.int64), np.zeros(len(generic), np.int64)])
    cols = np.vstack([instance_colors(ids[: len(fx)]).reshape(-1, 3),
                      np.full((len(generic), 3), 150, np.uint8)]).astype(np.uint8)
    return pts, cols, ids


def draw_tracks(rgb: np.ndarray, frame: int, track_rows: list, history: int = 30) -> np.ndarray:
    """The frame with its boxes and ids, and each id's box-centre path over the last ``history`` frames."""
    import cv2

    img = np.ascontiguousarray(rgb.copy())
    by_id: dict = {}
    for f, i, b, _ in track_rows:
        if frame - history <= f <= frame:
            by_id.setdefault(i, []).append((f, b))
    for i, obs in sorted(by_id.items()):
        col = tuple(int(c) for c in instance_colors(np.array([i]))[0])
        obs.sort(key=lambda o: o[0])
        c = np.array([((b[0] + b[2]) / 2, (b[1] + b[3]) / 2) for _, b in obs])
        if len(c) > 1:
            cv2.polylines(img, [np.round(c).astype(np.int32).reshape(-1, 1, 2)], False, col, 2, cv2.LINE_AA)
        last_f, b = obs[-1]
        if last_f == frame:
            cv2.rectangle(img, (int(b[0]), int(b[1])), (int(b[2]), int(b[3])), col, 2)
            cv2.putText(img, str(i), (int(b[0]), max(12, int(b[1]) - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1,
                        cv2.LINE_AA)
    return img


def draw_top_view(points: np.ndarray, ids: np.ndarray, cam_centers: np.ndarray, size: tuple = (900, 600)) -> np.ndarray:
    """Landmarks and the camera path seen from above: the plane of the camera's mean right and forward axes
    (world = first camera, so x right and z forward), generic points grey, fruits in their id colours."""
    import cv2

    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    allp = np.vstack([points.reshape(-1, 3), cam_centers.reshape(-1, 3)])
    if len(allp) == 0:
        return img
    xy = allp[:, [0, 2]]
    lo, hi = np.percentile(xy, 1, axis=0), np.percentile(xy, 99, axis=0)
    span = np.maximum(hi - lo, 1e-9)
    s = 0.9 * min(W / span[0], H / span[1])
    off = np.array([W, H]) / 2 - s * (lo + hi) / 2

    def px(p):
        q = p[:, [0, 2]] * s + off
        return np.c_[q[:, 0], H - q[:, 1]].round().astype(np.int32)

    P = px(points.reshape(-1, 3)) if len(points) else np.zeros((0, 2), np.int32)
    for (u, v), i in zip(P, ids):
        if i == 0 and 0 <= u < W and 0 <= v < H:
            img[v, u] = (170, 170, 170)
    for (u, v), i in zip(P, ids):
        if i > 0:
            col = tuple(int(c) for c in instance_colors(np.array([i]))[0])
            cv2.circle(img, (int(u), int(v)), 4, col, -1, cv2.LINE_AA)
    if len(cam_centers) > 1:
        cv2.polylines(img, [px(cam_centers).reshape(-1, 1, 2)], False, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.putText(img, "top view: x right, z forward (first camera); black: camera path", (10, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img
