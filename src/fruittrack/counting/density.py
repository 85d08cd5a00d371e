"""Fruit density grid in the map's ground plane (Lee et al., Sec. 5.3 and Fig. 11) and its writers.

The ground plane is spanned by the two world axes other than ``up_axis``, taken in cyclic order (x, y for z up) so
that the plane seen from above is right-handed. Cells of ``cell_size_m`` are anchored at the world origin (cell
(i, j) covers [i c, (i+1) c) x [j c, (j+1) c)), so two grids of the same world frame (a run and its ground truth)
line up cell by cell. Density = fruits in the cell / cell area (fruits per m^2).

Writers: CSV (one row per cell), GeoJSON (RFC 7946: one Polygon per cell in WGS84 longitude/latitude, the map's
origin placed at a configurable point, local tangent-plane approximation) and a heatmap PNG over the map's top
view with a colour legend.
"""

from __future__ import annotations

import csv
import io as _io
import json
import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..io import read_csv_rows

CSV_HEADER = ["cell_i", "cell_j", "x_min_m", "y_min_m", "x_max_m", "y_max_m", "count", "density_per_m2"]
EARTH_RADIUS_M = 6378137.0  # WGS84 semi-major axis


def ground_axes(up_axis: int) -> tuple[int, int]:
    if up_axis not in (0, 1, 2):
        raise ValueError(f"up_axis must be 0, 1 or 2, got {up_axis}")
    return (up_axis + 1) % 3, (up_axis + 2) % 3


@dataclass
class DensityGrid:
    cell_size_m: float
    i0: int  # index of the first cell along the first ground axis
    j0: int
    counts: np.ndarray  # (ni, nj) int: fruits per cell

    @property
    def area_m2(self) -> float:
        return self.cell_size_m ** 2

    @property
    def density_per_m2(self) -> np.ndarray:
        return self.counts / self.area_m2

    def cells(self):
        """(i, j, x_min, y_min, x_max, y_max, count) per cell, row-major over (i, j)."""
        c = self.cell_size_m
        ni, nj = self.counts.shape
        for a in range(ni):
            for b in range(nj):
                i, j = self.i0 + a, self.j0 + b
                yield i, j, i * c, j * c, (i + 1) * c, (j + 1) * c, int(self.counts[a, b])

    def as_dict(self) -> dict[tuple[int, int], int]:
        return {(i, j): n for i, j, *_, n in self.cells()}


def cell_index(points_ground: np.ndarray, cell_size_m: float) -> np.ndarray:
    return np.floor(np.asarray(points_ground, np.float64) / cell_size_m).astype(np.int64).reshape(-1, 2)


def density_grid(positions_world: np.ndarray, cell_size_m: float, up_axis: int = 2,
                 extent_points_world: np.ndarray | None = None) -> DensityGrid:
    """Counts of ``positions_world (N,3)`` per cell, over the cells covering the positions and
    ``extent_points_world`` (e.g. the map, so empty cells of the surveyed area appear with 0)."""
    if not cell_size_m > 0:
        raise ValueError(f"cell_size_m must be positive, got {cell_size_m}")
    a, b = ground_axes(up_axis)
    pos = np.asarray(positions_world, np.float64).reshape(-1, 3)
    idx = cell_index(pos[:, [a, b]], cell_size_m)
    ext = idx
    if extent_points_world is not None and len(extent_points_world):
        e = np.asarray(extent_points_world, np.float64).reshape(-1, 3)
        lo = cell_index(e[:, [a, b]].min(0, keepdims=True), cell_size_m)
        hi = cell_index(e[:, [a, b]].max(0, keepdims=True), cell_size_m)
        ext = np.concatenate([idx, lo, hi])
    if not len(ext):
        return DensityGrid(float(cell_size_m), 0, 0, np.zeros((0, 0), np.int64))
    lo, hi = ext.min(0), ext.max(0)
    counts = np.zeros((hi[0] - lo[0] + 1, hi[1] - lo[1] + 1), np.int64)
    np.add.at(counts, (idx[:, 0] - lo[0], idx[:, 1] - lo[1]), 1)
    return DensityGrid(float(cell_size_m), int(lo[0]), int(lo[1]), counts)


# --------------------------------------------------------------------------------------------- CSV


def grid_to_csv(grid: DensityGrid) -> str:
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_HEADER)
    for i, j, x0, y0, x1, y1, n in grid.cells():
        w.writerow([i, j, f"{x0:.6g}", f"{y0:.6g}", f"{x1:.6g}", f"{y1:.6g}", n, f"{n / grid.area_m2:.6g}"])
    return buf.getvalue()


def read_density_csv(path) -> tuple[float, dict[tuple[int, int], int]]:
    """(cell size, {(i, j): count}) of a density CSV written by :func:`grid_to_csv`."""
    rows = read_csv_rows(path, "a density CSV")
    try:
        cells = {(int(r["cell_i"]), int(r["cell_j"])): int(r["count"]) for r in rows}
        sizes = {round(float(r["x_max_m"]) - float(r["x_min_m"]), 9) for r in rows}
    except (KeyError, ValueError, TypeError):
        raise InputError(path, f"expected a CSV with header {','.join(CSV_HEADER)}") from None
    if len(sizes) > 1:
        raise InputError(path, "expected one cell size for every row")
    return (sizes.pop() if sizes else float("nan")), cells


# --------------------------------------------------------------------------------------------- GeoJSON


def local_to_lonlat(ground_xy: np.ndarray, lat0_deg: float, lon0_deg: float, heading_deg: float) -> np.ndarray:
    """Ground-plane metres (N,2) -> (lon, lat) degrees (N,2): the first ground axis rotated ``heading_deg``
    counter-clockwise from east, local tangent plane at (lat0, lon0) (error < 1 mm over a few hundred metres)."""
    h = math.radians(heading_deg)
    p = np.asarray(ground_xy, np.float64).reshape(-1, 2)
    east = p[:, 0] * math.cos(h) - p[:, 1] * math.sin(h)
    north = p[:, 0] * math.sin(h) + p[:, 1] * math.cos(h)
    m_per_deg = math.pi * EARTH_RADIUS_M / 180.0
    lat = lat0_deg + north / m_per_deg
    lon = lon0_deg + east / (m_per_deg * math.cos(math.radians(lat0_deg)))
    return np.stack([lon, lat], axis=1)


def grid_to_geojson(grid: DensityGrid, lat0_deg: float = 0.0, lon0_deg: float = 0.0, heading_deg: float = 0.0,
                    fruits_world: np.ndarray | None = None, up_axis: int = 2) -> dict:
    """A FeatureCollection: one Polygon per cell (properties cell_i, cell_j, count, density_per_m2 and the cell's
    bounds in map metres) and, with ``fruits_world``, one Point per counted fruit."""
    feats = []
    for i, j, x0, y0, x1, y1, n in grid.cells():
        ring = local_to_lonlat(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]), lat0_deg, lon0_deg,
                               heading_deg)  # counter-clockwise: the exterior-ring rule of RFC 7946
        feats.append({"type": "Feature",
                      "geometry": {"type": "Polygon", "coordinates": [[[round(float(lo), 10), round(float(la), 10)]
                                                                       for lo, la in ring]]},
                      "properties": {"kind": "cell", "cell_i": i, "cell_j": j, "count": n,
                                     "density_per_m2": round(n / grid.area_m2, 6),
                                     "x_min_m": x0, "y_min_m": y0, "x_max_m": x1, "y_max_m": y1}})
    if fruits_world is not None:
        a, b = ground_axes(up_axis)
        pts = np.asarray(fruits_world, np.float64).reshape(-1, 3)
        ll = local_to_lonlat(pts[:, [a, b]], lat0_deg, lon0_deg, heading_deg)
        for k, (lo, la) in enumerate(ll):
            feats.append({"type": "Feature",
                          "geometry": {"type": "Point", "coordinates": [round(float(lo), 10), round(float(la), 10)]},
                          "properties": {"kind": "fruit", "index": k, "x_m": round(float(pts[k, a]), 6),
                                         "y_m": round(float(pts[k, b]), 6)}})
    return {"type": "FeatureCollection", "features": feats,
            "fruittrack": {"cell_size_m": grid.cell_size_m, "units": "fruits per m^2",
                           "origin_lat_deg": lat0_deg, "origin_lon_deg": lon0_deg, "heading_deg": heading_deg}}


def geojson_text(obj: dict) -> str:
    return json.dumps(obj, indent=1) + "\n"


# --------------------------------------------------------------------------------------------- heatmap PNG


@dataclass(frozen=True)
class HeatmapLayout:
    width: int
    height: int
    map_width: int  # pixels of the top view (left part); the legend is to its right
    legend_bar: tuple[int, int, int, int]  # x0, y0, x1, y1 of the colour bar (top = maximum density)
    vmax: float


MARGIN_PX = 10
LEGEND_W = 150
MIN_HEIGHT = 220


def heatmap_layout(grid: DensityGrid, px_per_m: float, vmax: float | None = None) -> HeatmapLayout:
    ni, nj = grid.counts.shape
    mw = max(int(round(ni * grid.cell_size_m * px_per_m)), 1) + 2 * MARGIN_PX
    mh = max(int(round(nj * grid.cell_size_m * px_per_m)), 1) + 2 * MARGIN_PX
    h = max(mh, MIN_HEIGHT)
    vm = float(vmax) if vmax is not None else float(grid.density_per_m2.max()) if grid.counts.size else 0.0
    bar = (mw + 20, 40, mw + 45, h - 30)
    return HeatmapLayout(mw + LEGEND_W, h, mw, bar, vm if vm > 0 else 1.0)


def colormap(values01: np.ndarray) -> np.ndarray:
    """Viridis (OpenCV's table) of values in [0, 1] -> RGB uint8 (..., 3)."""
    import cv2

    v = np.clip(np.rint(np.asarray(values01, np.float64) * 255), 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(v.reshape(-1, 1), cv2.COLORMAP_VIRIDIS).reshape(*v.shape, 3)
    return bgr[..., ::-1].copy()


def render_heatmap(grid: DensityGrid, map_points_world: np.ndarray | None, fruits_world: np.ndarray | None,
                   px_per_m: float = 100.0, up_axis: int = 2, vmax: float | None = None,
                   title: str = "") -> np.ndarray:
    """RGB uint8 image: the map's top view (grey, brighter = higher), each cell tinted by its density, the
    counted fruits as red dots, and a colour bar labelled in fruits/m^2 to the right. The first ground axis runs
    to the right, the second upwards."""
    import cv2

    lay = heatmap_layout(grid, px_per_m, vmax)
    img = np.full((lay.height, lay.width, 3), 255, np.uint8)
    a, b = ground_axes(up_axis)
    c = grid.cell_size_m
    ni, nj = grid.counts.shape
    x_org, y_org = grid.i0 * c, grid.j0 * c
    mh = int(round(nj * c * px_per_m))

    def to_px(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = MARGIN_PX + (g[:, 0] - x_org) * px_per_m
        v = MARGIN_PX + mh - (g[:, 1] - y_org) * px_per_m
        return np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)

    view = np.full((lay.height, lay.map_width), np.nan)
    if map_points_world is not None and len(map_points_world):
        p = np.asarray(map_points_world, np.float64).reshape(-1, 3)
        u, v = to_px(p[:, [a, b]])
        ok = (u >= 0) & (u < lay.map_width) & (v >= 0) & (v < lay.height)
        hgt = p[ok, up_axis]
        flat = v[ok] * lay.map_width + u[ok]
        top = np.full(lay.height * lay.map_width, -np.inf)
        np.maximum.at(top, flat, hgt)
        top = top.reshape(lay.height, lay.map_width)
        seen = np.isfinite(top)
        if seen.any():
            lo, hi = np.percentile(top[seen], [2, 98])
            view[seen] = np.clip((top[seen] - lo) / max(hi - lo, 1e-9), 0, 1)
    grey = np.where(np.isfinite(view), 90 + 140 * np.nan_to_num(view), 245).astype(np.uint8)
    img[:, :lay.map_width] = grey[..., None]
    dens = grid.density_per_m2
    for ia in range(ni):
        for jb in range(nj):
            u0 = MARGIN_PX + int(round(ia * c * px_per_m))
            u1 = MARGIN_PX + int(round((ia + 1) * c * px_per_m))
            v1 = MARGIN_PX + mh - int(round(jb * c * px_per_m))
            v0 = MARGIN_PX + mh - int(round((jb + 1) * c * px_per_m))
            col = colormap(np.array([dens[ia, jb] / lay.vmax]))[0].astype(np.float64)
            patch = img[v0:v1, u0:u1].astype(np.float64)
            img[v0:v1, u0:u1] = np.clip(0.45 * patch + 0.55 * col, 0, 255).astype(np.uint8)
            cv2.rectangle(img, (u0, v0), (u1 - 1, v1 - 1), (40, 40, 40), 1)
            if u1 - u0 >= 40 and v1 - v0 >= 16:
                cv2.putText(img, f"{dens[ia, jb]:.2f}", (u0 + 3, v0 + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                            (255, 255, 255), 1, cv2.LINE_AA)
    if fruits_world is not None and len(fruits_world):
        f = np.asarray(fruits_world, np.float64).reshape(-1, 3)
        u, v = to_px(f[:, [a, b]])
        for uu, vv in zip(u.tolist(), v.tolist()):
            cv2.circle(img, (uu, vv), 2, (220, 20, 20), -1, cv2.LINE_AA)
    # Legend: colour bar from 0 (bottom) to vmax (top), labelled.
    x0, y0, x1, y1 = lay.legend_bar
    ramp = np.linspace(1.0, 0.0, y1 - y0)
    img[y0:y1, x0:x1] = colormap(ramp)[:, None, :]
    cv2.rectangle(img, (x0 - 1, y0 - 1), (x1, y1), (0, 0, 0), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, "fruits/m^2", (x0 - 12, y0 - 22), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{lay.vmax:.2f}", (x1 + 5, y0 + 5), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{lay.vmax / 2:.2f}", (x1 + 5, (y0 + y1) // 2 + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "0", (x1 + 5, y1), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"cell {c:g} m", (x0 - 12, y1 + 20), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (MARGIN_PX, lay.height - 4), font, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    return img
