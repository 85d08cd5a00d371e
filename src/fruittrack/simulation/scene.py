"""Scene generation and session evolution of the synthetic glasshouse row.

Frames
------
*scene frame*: x along the row, z up, floor at z = 0. The front row of plants stands at y = camera_distance_m,
the second row at y = second_row_distance_m; the robot drives along +x at y = 0 and its camera looks toward +y
(the row is on the robot's left).

*base frame* (the robot): origin on the floor under the camera, x forward (along the row), y left, z up.

*camera frame*: the optical frame (x right, y down, z forward). ``base_from_camera`` puts the camera at
camera_height_m, looking along base +y, pitched by camera_pitch_deg (negative: down).

A session's *world frame* is its first base frame (as in the authors' data), so its gt_poses start at identity;
``gt_T_scene_from_world.txt`` maps it to the common scene frame.

What stays and what changes between sessions (Lobefaro et al. 2025, Sec. III-D: plant bases are the stable
features):
floor, heating pipes, pots and stems never move; leaves are perturbed, some removed and some added
(``leaf_redraw_fraction``, ``leaf_motion_scale``); fruits grow, move, ripen, some are harvested (never seen again)
and new ones appear (ids above all previous ones). ``later_sessions_other_row`` breaks this on purpose.

Why one long module: the whole simulated world (plants, fruits, leaves, pipes, floor, and how it evolves between
sessions) is drawn in one place, from one random generator, so that a seed decides all of it.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from ..config import SimulationConfig
from ..geometry import make_T

# sRGB albedos (0..1)
FRUIT_COLORS = {
    "green": np.array([0.20, 0.42, 0.12]),
    "yellow": np.array([0.92, 0.76, 0.10]),
    "orange": np.array([0.93, 0.45, 0.08]),
    "red": np.array([0.72, 0.06, 0.05]),
}
FINAL_COLORS = ("yellow", "orange", "red")


# --------------------------------------------------------------------------------------------- scene objects


@dataclass
class Fruit:
    id: int
    row: int  # 0 front row (the one of interest), 1 second row
    plant: int
    center: np.ndarray  # (3,) scene frame
    diameter_m: float
    shape_seed: int
    elongation: float
    yaw_rad: float
    tilt_rad: float
    tilt_dir_rad: float
    ripeness: float  # 0 green .. 1 final colour
    final_color: str
    born_session: int = 0

    @property
    def color_name(self) -> str:
        return "green" if self.ripeness < 0.5 else self.final_color

    @property
    def albedo(self) -> np.ndarray:
        r = float(np.clip(self.ripeness, 0.0, 1.0))
        # Green until ~0.3, turning over 0.3..0.8, final colour after.
        w = float(np.clip((r - 0.3) / 0.5, 0.0, 1.0))
        return (1 - w) * FRUIT_COLORS["green"] + w * FRUIT_COLORS[self.final_color]


@dataclass
class Leaf:
    plant: int
    row: int
    attach: np.ndarray  # (3,) point on the stem
    azimuth_rad: float
    elevation_rad: float
    roll_rad: float
    length_m: float
    width_ratio: float
    droop: float
    shade: float  # albedo multiplier


@dataclass
class Plant:
    index: int
    row: int
    base: np.ndarray  # (3,) foot of the pot on the floor
    pot_radius_m: float
    lean: np.ndarray  # (2,) xy offset of the stem top relative to its bottom

    def stem_point(self, z: float, pot_height: float, plant_height: float) -> np.ndarray:
        s = (z - pot_height) / max(plant_height - pot_height, 1e-6)
        return np.array([self.base[0] + s * self.lean[0], self.base[1] + s * self.lean[1], z])


@dataclass
class SceneState:
    """Everything that can change between sessions; plants, pots, pipes and floor are in ``Row``."""

    session: int
    fruits: list[Fruit]
    leaves: list[Leaf]


@dataclass
class Row:
    cfg: SimulationConfig
    plants: list[Plant]
    row_y: list[float]
    x_range: tuple[float, float]
    state: SceneState = field(default=None)  # type: ignore[assignment]


# --------------------------------------------------------------------------------------------- generation


def _row_ys(cfg: SimulationConfig) -> list[float]:
    ys = [cfg.camera_distance_m]
    if cfg.second_row:
        ys.append(cfg.second_row_distance_m)
    return ys


def generate_row(cfg: SimulationConfig, rng: np.random.Generator) -> Row:
    """The static row (plants) and the state of session 0 (fruits, leaves)."""
    row_ys = _row_ys(cfg)
    plants: list[Plant] = []
    for r, y in enumerate(row_ys):
        # The second row is offset by half a spacing and extends a bit beyond the camera's wider view at its depth.
        x0 = -0.6 * r
        x1 = cfg.row_length_m + 0.6 * r
        x = x0 + cfg.plant_spacing_m * (0.5 if r == 0 else 0.25)
        while x < x1:
            base = np.array([x + rng.normal(0, 0.02 * cfg.plant_spacing_m), y + rng.normal(0, 0.015), 0.0])
            lean = rng.normal(0, 0.06, size=2)
            lean[1] = float(np.clip(lean[1], -0.08, 0.08))
            plants.append(Plant(len(plants), r, base, float(rng.uniform(0.08, 0.10)), lean))
            x += cfg.plant_spacing_m * float(rng.uniform(0.9, 1.1))
    row = Row(cfg, plants, row_ys, (-0.6, cfg.row_length_m + 0.6))
    fruits: list[Fruit] = []
    next_id = 1
    for r in range(len(row_ys)):
        for p in (p for p in plants if p.row == r):
            n = int(rng.poisson(cfg.fruits_per_plant))
            for _ in range(n):
                f = _new_fruit(row, p, rng, next_id, fruits, session=0, young=False)
                if f is not None:
                    fruits.append(f)
                    next_id += 1
    leaves = [leaf for p in plants for leaf in _plant_leaves(cfg, p, rng)]
    row.state = SceneState(0, fruits, leaves)
    return row


def _new_fruit(row: Row, plant: Plant, rng: np.random.Generator, fid: int, existing: list[Fruit], session: int,
               young: bool) -> Fruit | None:
    cfg = row.cfg
    lo, hi = cfg.fruit_min_diameter_m, cfg.fruit_max_diameter_m
    d = float(rng.uniform(lo, lo + 0.3 * (hi - lo))) if young else float(rng.uniform(lo, hi))
    near = [f for f in existing if f.plant == plant.index]
    for _ in range(40):
        z = float(rng.uniform(cfg.fruit_min_height_m, cfg.fruit_max_height_m))
        az = float(rng.uniform(0, 2 * np.pi))
        off = 0.02 + d / 2 + float(rng.uniform(0.0, 0.03))
        c = plant.stem_point(z, cfg.pot_height_m, cfg.plant_height_m) + np.array(
            [off * math.cos(az), off * math.sin(az), 0.0])
        if all(np.linalg.norm(c - f.center) > 0.55 * (d + f.diameter_m) + 0.005 for f in near):
            break
    else:
        return None
    ripeness = 0.0 if young else float(rng.uniform(0.0, 0.9))
    return Fruit(fid, plant.row, plant.index, c, d, int(rng.integers(0, 2**31 - 1)),
                 float(rng.uniform(1.0, 1.3)), float(rng.uniform(0, 2 * np.pi)), float(rng.normal(0, 0.25)),
                 float(rng.uniform(0, 2 * np.pi)), ripeness, str(rng.choice(FINAL_COLORS)), session)


def _plant_leaves(cfg: SimulationConfig, plant: Plant, rng: np.random.Generator) -> list[Leaf]:
    leaves = []
    z0 = cfg.pot_height_m + 0.08
    n = max(int(cfg.leaves_per_plant), 0)
    zs = np.sort(rng.uniform(z0, cfg.plant_height_m, size=n))
    az0 = float(rng.uniform(0, 2 * np.pi))
    for k, z in enumerate(zs):
        leaves.append(_leaf(cfg, plant, float(z), az0 + k * 2.4 + float(rng.normal(0, 0.3)), rng))
    return leaves


def _leaf(cfg: SimulationConfig, plant: Plant, z: float, az: float, rng: np.random.Generator) -> Leaf:
    return Leaf(plant.index, plant.row, plant.stem_point(z, cfg.pot_height_m, cfg.plant_height_m), az,
                float(rng.uniform(-0.5, 0.5)), float(rng.normal(0, 0.3)),
                float(rng.uniform(cfg.leaf_min_length_m, cfg.leaf_max_length_m)), float(rng.uniform(0.4, 0.6)),
                float(rng.uniform(1.0, 3.0)), float(rng.uniform(0.8, 1.2)))


# --------------------------------------------------------------------------------------------- evolution


def _gamma_displacements(rng: np.random.Generator, n: int, mean: float, shape: float = 1.7) -> np.ndarray:
    """Magnitudes with mean ``mean`` and std ~0.77 mean (Lobefaro et al. 2025, Table V: 2.95 +- 2.77,
    17.64 +- 13.47 cm)."""
    if mean <= 0:
        return np.zeros(n)
    return rng.gamma(shape, mean / shape, size=n)


def evolve(row: Row, state: SceneState, rng: np.random.Generator, next_id: int) -> tuple[SceneState, list[Fruit]]:
    """The same row some days later: returns the new state and the fruits harvested since ``state``."""
    cfg = row.cfg
    fruits = [copy.deepcopy(f) for f in state.fruits]
    # Harvest: the ripest fruits are the most likely to go.
    n_harvest = int(round(cfg.harvest_fraction * len(fruits)))
    harvested: list[Fruit] = []
    if n_harvest and fruits:
        w = np.array([0.05 + f.ripeness ** 2 for f in fruits])
        idx = rng.choice(len(fruits), size=min(n_harvest, len(fruits)), replace=False, p=w / w.sum())
        gone = set(int(i) for i in idx)
        harvested = [f for i, f in enumerate(fruits) if i in gone]
        fruits = [f for i, f in enumerate(fruits) if i not in gone]
    # Move, grow, ripen.
    mags = _gamma_displacements(rng, len(fruits), cfg.displacement_m)
    for f, m in zip(fruits, mags):
        f.center = _displace(row, f, float(m), rng)
        f.diameter_m = float(min(f.diameter_m * (1 + rng.uniform(0, 2 * cfg.growth_fraction)),
                                 1.25 * cfg.fruit_max_diameter_m))
        f.ripeness = float(min(1.0, f.ripeness + rng.uniform(0.5, 1.5) * cfg.ripening_per_session))
        f.yaw_rad += float(rng.normal(0, 0.2))
        f.tilt_rad += float(rng.normal(0, 0.1))
    # New fruits, ids above all previous ones.
    n_new = int(round(cfg.new_fraction * len(state.fruits)))
    plants = row.plants
    for _ in range(n_new):
        p = plants[int(rng.integers(0, len(plants)))]
        f = _new_fruit(row, p, rng, next_id, fruits, session=state.session + 1, young=True)
        if f is not None:
            fruits.append(f)
            next_id += 1
    # Leaves: perturbed, a share removed (de-leafing) and about as many new ones (leaf_redraw_fraction).
    leaves = []
    redraw, s = cfg.leaf_redraw_fraction, cfg.leaf_motion_scale
    for leaf in state.leaves:
        if rng.random() < redraw:
            continue
        leaf = copy.deepcopy(leaf)
        leaf.azimuth_rad += float(rng.normal(0, 0.25 * s))
        leaf.elevation_rad = float(np.clip(leaf.elevation_rad + rng.normal(0, 0.15 * s), -0.8, 0.8))
        leaf.roll_rad += float(rng.normal(0, 0.15 * s))
        leaf.length_m *= float(rng.uniform(1.0, 1.0 + 0.1 * s))
        leaf.droop *= float(rng.uniform(1.0 - 0.1 * s, 1.0 + 0.1 * s))
        leaves.append(leaf)
    for p in plants:
        for _ in range(int(rng.poisson(redraw * cfg.leaves_per_plant))):
            z = float(rng.uniform(cfg.pot_height_m + 0.08, cfg.plant_height_m))
            leaves.append(_leaf(cfg, p, z, float(rng.uniform(0, 2 * np.pi)), rng))
    return SceneState(state.session + 1, fruits, leaves), harvested


def _displace(row: Row, f: Fruit, magnitude: float, rng: np.random.Generator) -> np.ndarray:
    """Move by exactly ``magnitude`` in a random direction that keeps the fruit plausible (on its row, above the
    pot); the magnitude distribution is therefore exactly the configured one."""
    cfg = row.cfg
    y_row = row.row_y[f.row]
    last = f.center
    for _ in range(50):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        c = f.center + magnitude * d
        last = c
        if (abs(c[1] - y_row) <= 0.16 and cfg.pot_height_m + 0.05 <= c[2] <= cfg.plant_height_m + 0.1
                and row.x_range[0] <= c[0] <= row.x_range[1]):
            return c
    return last


# --------------------------------------------------------------------------------------------- meshes


@dataclass
class MeshPart:
    """One geometry of the raycasting scene."""

    vertices: np.ndarray  # (V,3) float64, scene frame
    triangles: np.ndarray  # (T,3) int
    albedo: np.ndarray  # (3,) or per triangle (T,3), sRGB 0..1
    instance_id: int = 0  # fruit id, 0 = background
    smooth: bool = False
    specular: float = 0.0
    kind: str = "background"


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_axis(axis: np.ndarray, a: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


_SPHERE_CACHE: dict = {}


def _unit_sphere(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    if resolution not in _SPHERE_CACHE:
        import open3d as o3d

        m = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=resolution)
        _SPHERE_CACHE[resolution] = (np.asarray(m.vertices).copy(), np.asarray(m.triangles).copy())
    return _SPHERE_CACHE[resolution]


def fruit_local_shape(f: Fruit, resolution: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """A sweet-pepper-like blocky lobed ellipsoid centred at its bounding-box centre, before scaling to size.

    Returns unit-size vertices whose mean bounding-box extent is 1 (scale by diameter_m) and triangles.
    """
    v, t = _unit_sphere(resolution)
    rng = np.random.default_rng(f.shape_seed)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    # Blocky: push the sphere toward a rounded cube (superellipsoid with exponent p).
    p = float(rng.uniform(2.8, 3.6))
    n = (np.abs(x) ** p + np.abs(y) ** p + np.abs(z) ** p) ** (1.0 / p)
    v = v / n[:, None]
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    phi = np.arctan2(y, x)
    lobes = int(rng.choice([3, 4, 4]))
    r = 1.0 + 0.07 * np.cos(lobes * phi + rng.uniform(0, 2 * np.pi)) * (1 - 0.5 * z ** 2)
    r *= 1.0 + 0.03 * np.sin(2 * phi + rng.uniform(0, 2 * np.pi)) * z
    # Narrower towards the blossom end (bottom), flat shoulders on top.
    taper = 1.0 - 0.12 * np.clip(-z, 0, 1)
    v = np.stack([x * r * taper, y * r * taper, z * f.elongation], axis=1)
    v[:, 2] = np.where(v[:, 2] > 0, v[:, 2] * 0.85, v[:, 2])
    lo, hi = v.min(0), v.max(0)
    v = (v - (lo + hi) / 2) / float(np.mean(hi - lo))
    return v, t


def fruit_mesh(f: Fruit) -> tuple[np.ndarray, np.ndarray]:
    v, t = fruit_local_shape(f)
    R = _rot_axis(np.array([math.cos(f.tilt_dir_rad), math.sin(f.tilt_dir_rad), 0.0]), f.tilt_rad) @ _rot_z(f.yaw_rad)
    return (v * f.diameter_m) @ R.T + f.center, t


def _leaf_mesh(leaf: Leaf) -> tuple[np.ndarray, np.ndarray]:
    ns, nt = 6, 2
    L, W = leaf.length_m, leaf.length_m * leaf.width_ratio
    verts = []
    for i in range(ns + 1):
        s = i / ns
        half = 0.5 * W * math.sin(math.pi * min(s, 0.999)) ** 0.7
        for j in range(-nt, nt + 1):
            tt = j / nt
            xl = 0.02 + s * L  # petiole gap from the stem
            yl = tt * half
            zl = -leaf.droop * (s * L) ** 2 - 0.15 * abs(yl)  # droop along the blade, slight fold
            verts.append((xl, yl, zl))
    v = np.array(verts)
    tris = []
    m = 2 * nt + 1
    for i in range(ns):
        for j in range(m - 1):
            a, b, c, d = i * m + j, i * m + j + 1, (i + 1) * m + j, (i + 1) * m + j + 1
            tris.append((a, c, b))
            tris.append((b, c, d))
    R = _rot_z(leaf.azimuth_rad) @ _rot_axis(np.array([0, 1.0, 0]), -leaf.elevation_rad) @ _rot_axis(
        np.array([1.0, 0, 0]), leaf.roll_rad)
    return v @ R.T + leaf.attach, np.array(tris)


def _cylinder(p0: np.ndarray, p1: np.ndarray, radius: float, resolution: int = 10,
              caps: bool = True) -> tuple[np.ndarray, np.ndarray]:
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    a = axis / length
    ref = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(a, ref)
    u /= np.linalg.norm(u)
    w = np.cross(a, u)
    ang = np.arange(resolution) * 2 * np.pi / resolution
    ring = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w
    v = np.concatenate([p0 + radius * ring, p1 + radius * ring, [p0, p1]])
    tris = []
    n = resolution
    for k in range(n):
        k1 = (k + 1) % n
        tris += [(k, k1, n + k), (k1, n + k1, n + k)]
        if caps:
            tris += [(2 * n, k1, k), (2 * n + 1, n + k, n + k1)]
    return v, np.array(tris)


def _box(center: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import itertools

    corners = np.array(list(itertools.product([-0.5, 0.5], repeat=3))) * size + center
    tris = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return corners, tris


# Floor appearances: (albedo, tile edge m, shade range of the tiles). White foil: bright plastic sheet with almost
# no texture (a hard case for colour features); concrete: fine grey panels; soil: dark, strongly varying.
FLOORS = {
    "default": (np.array([0.55, 0.53, 0.50]), 0.5, 0.85, 1.1),
    "white_foil": (np.array([0.90, 0.90, 0.88]), 1.0, 0.98, 1.01),
    "concrete": (np.array([0.62, 0.61, 0.58]), 0.25, 0.9, 1.1),
    "soil": (np.array([0.33, 0.25, 0.18]), 0.2, 0.7, 1.25),
}


def static_parts(row: Row) -> list[MeshPart]:
    """Floor, heating pipes, pots and stems (and the far wall): identical in every session."""
    cfg = row.cfg
    parts: list[MeshPart] = []
    x0, x1 = row.x_range[0] - 3.0, row.x_range[1] + 3.0
    y_far = max(row.row_y) + 3.0
    # Floor as a grid of tiles with slightly different shades (texture for the eye; geometry stays flat).
    rng = np.random.default_rng(12345)
    albedo, tile, lo, hi = FLOORS[cfg.floor]
    for xa in np.arange(x0, x1, tile):
        for ya in np.arange(-2.0, y_far, tile):
            v = np.array([[xa, ya, 0], [xa + tile, ya, 0], [xa + tile, ya + tile, 0], [xa, ya + tile, 0]], float)
            parts.append(MeshPart(v, np.array([[0, 1, 2], [0, 2, 3]]), albedo * float(rng.uniform(lo, hi)),
                                  kind="floor"))
    if cfg.pipes:
        parts += _pipes(row, x0, x1)
    for p in row.plants:
        # Pot (dark plastic) with a rockwool block on top.
        v, t = _cylinder(p.base, p.base + np.array([0, 0, cfg.pot_height_m]), p.pot_radius_m, resolution=14)
        parts.append(MeshPart(v, t, np.array([0.12, 0.12, 0.13]), smooth=False, specular=0.1, kind="pot"))
        v, t = _box(p.base + np.array([0, 0, cfg.pot_height_m + 0.03]), np.array([0.1, 0.1, 0.06]))
        parts.append(MeshPart(v, t, np.array([0.75, 0.70, 0.55]), kind="pot"))
        top = p.stem_point(cfg.plant_height_m, cfg.pot_height_m, cfg.plant_height_m)
        v, t = _cylinder(p.base + np.array([0, 0, cfg.pot_height_m]), top, 0.011, resolution=8, caps=False)
        parts.append(MeshPart(v, t, np.array([0.30, 0.45, 0.18]), smooth=True, kind="stem"))
    if cfg.far_wall_distance_m is not None:
        parts += _wall(x0, x1, float(cfg.far_wall_distance_m), WALL_HEIGHT_M)
    return parts


WALL_HEIGHT_M = 3.0


def _pipes(row: Row, x0: float, x1: float) -> list[MeshPart]:
    """Heating pipes: the rail pair in the path between the rows and a growing pipe along the plants."""
    parts = []
    pipe_ys = []
    for k in range(len(row.row_y) - 1):
        mid = 0.5 * (row.row_y[k] + row.row_y[k + 1])
        pipe_ys += [(mid - 0.28, 0.10), (mid + 0.28, 0.10)]
    pipe_ys.append((row.row_y[0] - 0.15, 0.12))
    for y, z in pipe_ys:
        v, t = _cylinder(np.array([x0, y, z]), np.array([x1, y, z]), 0.026, resolution=12, caps=False)
        parts.append(MeshPart(v, t, np.array([0.78, 0.78, 0.80]), smooth=True, kind="pipe"))
    return parts


def _wall(x0: float, x1: float, y: float, height_m: float) -> list[MeshPart]:
    """A flat vertical wall at y (facing the camera) in 0.5 m panels of slightly different shades."""
    rng = np.random.default_rng(54321)
    parts = []
    tile = 0.5
    for xa in np.arange(x0, x1, tile):
        for za in np.arange(0.0, height_m, tile):
            v = np.array([[xa, y, za], [xa + tile, y, za], [xa + tile, y, za + tile], [xa, y, za + tile]], float)
            parts.append(MeshPart(v, np.array([[0, 1, 2], [0, 2, 3]]),
                                  np.array([0.70, 0.72, 0.72]) * float(rng.uniform(0.9, 1.05)), kind="wall"))
    return parts


def dynamic_parts(state: SceneState) -> list[MeshPart]:
    parts = []
    for k, leaf in enumerate(state.leaves):
        v, t = _leaf_mesh(leaf)
        # Per-triangle shade variation: a little texture (veins, blotches) on the flat-shaded blades.
        rng = np.random.default_rng([int(leaf.shade * 1e6), k])
        tex = rng.uniform(0.85, 1.12, size=(len(t), 1)) * np.array([0.16, 0.38, 0.10]) * leaf.shade
        parts.append(MeshPart(v, t, tex, smooth=False, kind="leaf"))
    for f in state.fruits:
        v, t = fruit_mesh(f)
        parts.append(MeshPart(v, t, f.albedo, instance_id=f.id, smooth=True, specular=0.5, kind="fruit"))
    return parts


# --------------------------------------------------------------------------------------------- camera and motion


def intrinsics(cfg: SimulationConfig) -> tuple[int, int, np.ndarray]:
    w, h = (cfg.height, cfg.width) if cfg.portrait else (cfg.width, cfg.height)
    K = np.array([[cfg.focal_px, 0, w / 2.0], [0, cfg.focal_px, h / 2.0], [0, 0, 1.0]])
    return w, h, K


def base_from_camera(cfg: SimulationConfig) -> np.ndarray:
    """Camera at camera_height_m above the base origin, optical axis along base +y, pitched, optionally portrait."""
    # Level camera looking along +y: x_cam = +x_base, y_cam = -z_base, z_cam = +y_base.
    R_level = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    p = math.radians(cfg.camera_pitch_deg)
    # Pitch about the camera x axis; negative pitch tilts the optical axis down (toward -z_base).
    c, s = math.cos(p), math.sin(p)
    R_pitch = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    R = R_level @ R_pitch
    if cfg.portrait:
        R = R @ _rot_z(math.pi / 2)
    return make_T(R, np.array([0.0, 0.0, cfg.camera_height_m]))


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, amplitude: float, periods_s=(7.0, 3.1, 1.3)) -> np.ndarray:
    out = np.zeros_like(t)
    weights = np.array([0.6, 0.3, 0.1])
    for w, period in zip(weights, periods_s):
        out += w * np.sin(2 * np.pi * t / (period * rng.uniform(0.8, 1.25)) + rng.uniform(0, 2 * np.pi))
    return amplitude * out


def trajectory(cfg: SimulationConfig, n_frames: int, rng: np.random.Generator,
               T_scene_start: np.ndarray) -> np.ndarray:
    """T_scene_from_base (F,4,4): along +x at speed_mps, with smooth height/lateral/heading jitter."""
    t = np.arange(n_frames) / cfg.fps
    speed = cfg.speed_mps * (1 + _smooth_noise(rng, t, 0.05))
    x = np.concatenate([[0.0], np.cumsum(speed[1:] / cfg.fps)])
    y = _smooth_noise(rng, t, cfg.jitter_lateral_m)
    z = _smooth_noise(rng, t, cfg.jitter_height_m, (2.3, 0.9, 0.4))
    yaw = np.radians(_smooth_noise(rng, t, cfg.jitter_heading_deg))
    roll = np.radians(_smooth_noise(rng, t, 0.3, (2.1, 0.8, 0.35)))
    pitch = np.radians(_smooth_noise(rng, t, 0.3, (2.7, 1.1, 0.5)))
    poses = np.zeros((n_frames, 4, 4))
    for i in range(n_frames):
        R = _rot_z(yaw[i]) @ _rot_axis(np.array([0, 1.0, 0]), pitch[i]) @ _rot_axis(np.array([1.0, 0, 0]), roll[i])
        poses[i] = T_scene_start @ make_T(R, np.array([x[i], y[i], z[i]]))
    if cfg.start_heading_recovery_m is not None:
        # Straighten up: the start heading offset fades out (raised cosine) over the first recovery distance, and
        # the path runs parallel to the row instead of along the askew heading.
        yaw0 = math.atan2(T_scene_start[1, 0], T_scene_start[0, 0])
        w = 0.5 * (1 + np.cos(np.pi * np.clip(x / cfg.start_heading_recovery_m, 0.0, 1.0)))
        for i in range(n_frames):
            R = _rot_z(yaw[i] + w[i] * yaw0) @ _rot_axis(np.array([0, 1.0, 0]), pitch[i]) @ _rot_axis(
                np.array([1.0, 0, 0]), roll[i])
            poses[i] = make_T(R, T_scene_start[:3, 3] + np.array([x[i], y[i], z[i]]))
    return poses


def start_offset(cfg: SimulationConfig, rng: np.random.Generator, session: int) -> np.ndarray:
    """T_scene_from_start: session 0 starts at the scene origin, later ones offset by start_offset_m/deg."""
    if session == 0:
        return np.eye(4)
    # A robot in the same aisle (or on the heating-pipe rails) starts earlier or later along the row, and only a
    # little closer to or farther from it: the offset lies within 20 degrees of the row axis.
    a = rng.uniform(-math.radians(20), math.radians(20)) + (0.0 if rng.random() < 0.5 else math.pi)
    t = cfg.start_offset_m * np.array([math.cos(a), math.sin(a), 0.0])
    yaw = math.radians(cfg.start_offset_deg) * (1 if rng.random() < 0.5 else -1)
    return make_T(_rot_z(yaw), t)
