"""CPU rendering with Open3D's RaycastingScene, and a RealSense-like sensor model.

One ``cast_rays`` call per frame casts every pixel's ray (directions ``((u-cx)/fx, (v-cy)/fy, 1)`` in the camera
frame, so ``t_hit`` is directly the depth along the optical axis). The hit geometry gives the instance id (fruits) and
the albedo; colour is Lambertian shading with ambient light plus a little specular on fruits and pipes.

Sensor model (``noise`` on; all documented in SimulationConfig):

* depth: Gaussian noise with sigma = depth_noise_base_m + depth_noise_quadratic_per_m * z^2 (stereo depth error grows
  with the square of the distance; 1.9 mm at 0.6 m, 7.4 mm at 1.6 m with the defaults), quantised to the depth scale
  (1 mm) on write; no measurement (0) outside [depth_min_range_m, depth_max_range_m], at random pixels
  (depth_hole_fraction) and, with depth_edge_hole_probability, at pixels next to a depth jump larger than
  depth_edge_jump_m (the invalid band at object edges of a stereo camera);
* colour: per-pixel Gaussian noise color_noise_std (in 8-bit levels) and a small per-frame exposure change.

With ``noise`` off the depth is exact (only the 1 mm quantisation of the PNG remains), with no holes and no colour
noise. Rendering is deterministic: each ray's hit does not depend on threading, and every random draw comes from a
generator seeded by (seed, session, frame).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .scene import MeshPart

log = logging.getLogger(__name__)

_LIGHT = np.array([0.35, -0.55, 0.76])
_LIGHT = _LIGHT / np.linalg.norm(_LIGHT)
_AMBIENT = 0.38
_DIFFUSE = 0.72
_MISS_RGB = np.array([0.80, 0.84, 0.86])  # glasshouse roof / far background


@dataclass
class RenderOutput:
    depth_m: np.ndarray  # (H,W) float32 exact z along the optical axis, 0 = no hit
    instance_ids: np.ndarray  # (H,W) uint16, 0 = background
    rgb: np.ndarray  # (H,W,3) float32 0..1, noise-free shading
    points_scene: np.ndarray  # (H,W,3) float32 hit points in the scene frame (undefined where depth is 0)


class Renderer:
    """A RaycastingScene of mesh parts and a pinhole camera (width x height, K)."""

    def __init__(self, parts: list[MeshPart], width: int, height: int, K: np.ndarray):
        import open3d as o3d

        self.o3d = o3d
        self.width, self.height, self.K = int(width), int(height), np.asarray(K, float)
        self.scene = o3d.t.geometry.RaycastingScene()
        n = len(parts)
        self.instance_of = np.zeros(n + 1, np.uint16)
        self.albedo_of = np.zeros((n + 1, 3), np.float32)
        self.specular_of = np.zeros(n + 1, np.float32)
        self.albedo_of[n] = _MISS_RGB
        tri_normals = []
        offsets = np.zeros(n + 1, np.int64)
        total = 0
        for k, part in enumerate(parts):
            v = np.ascontiguousarray(part.vertices, np.float32)
            t = np.ascontiguousarray(part.triangles, np.uint32)
            gid = self.scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(t))
            if gid != k:  # geometry ids are assigned 0, 1, 2, ... in order of addition
                raise RuntimeError(f"unexpected RaycastingScene geometry id {gid} for part {k}")
            self.instance_of[k] = part.instance_id
            self.albedo_of[k] = part.albedo
            self.specular_of[k] = part.specular
            tri_normals.append(_triangle_vertex_normals(part.vertices, part.triangles, part.smooth))
            offsets[k] = total
            total += len(part.triangles)
        self.offsets = offsets
        self.tri_normals = np.concatenate(tri_normals).astype(np.float32) if tri_normals else np.zeros((0, 3, 3))
        self.n_parts = n
        self.n_triangles = total
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        self.dirs_cam = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1],
                                  np.ones_like(u)], axis=-1).reshape(-1, 3)

    def render(self, T_scene_cam: np.ndarray) -> RenderOutput:
        o3d = self.o3d
        R, t = T_scene_cam[:3, :3], T_scene_cam[:3, 3]
        dirs = self.dirs_cam @ R.T
        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = t
        rays[:, 3:] = dirs
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        gid[~hit] = self.n_parts
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        uv = ans["primitive_uvs"].numpy()
        depth = np.where(hit, t_hit, 0.0).astype(np.float32)
        # Smooth (interpolated vertex) normals where the part asks for it; face normals otherwise.
        normals = np.zeros((len(dirs), 3), np.float32)
        idx = self.offsets[gid[hit]] + prim[hit]
        tn = self.tri_normals[idx]
        b1, b2 = uv[hit, 0:1], uv[hit, 1:2]
        n = (1 - b1 - b2) * tn[:, 0] + b1 * tn[:, 1] + b2 * tn[:, 2]
        view = dirs[hit]
        view = view / np.linalg.norm(view, axis=1, keepdims=True)
        # Face the viewer (leaves are two-sided).
        flip = np.sum(n * view, axis=1) > 0
        n[flip] = -n[flip]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        normals[hit] = n
        albedo = self.albedo_of[gid]
        lam = np.clip(normals @ _LIGHT, 0.0, None)
        shade = np.where(hit, _AMBIENT + _DIFFUSE * lam, 1.0).astype(np.float32)
        rgb = albedo * shade[:, None]
        # Blinn-Phong highlight for glossy fruits and pipes.
        spec = self.specular_of[gid]
        sel = hit & (spec > 0)
        if sel.any():
            hvec = _LIGHT[None, :] - dirs[sel] / np.linalg.norm(dirs[sel], axis=1, keepdims=True)
            hvec /= np.linalg.norm(hvec, axis=1, keepdims=True)
            hl = np.clip(np.sum(normals[sel] * hvec, axis=1), 0, None) ** 40
            rgb[sel] += (spec[sel] * hl)[:, None]
        points = (rays[:, :3] + rays[:, 3:] * np.where(hit, t_hit, 0.0)[:, None]).astype(np.float32)
        H, W = self.height, self.width
        return RenderOutput(depth.reshape(H, W), self.instance_of[gid].reshape(H, W),
                            np.clip(rgb, 0, 1).astype(np.float32).reshape(H, W, 3), points.reshape(H, W, 3))


def _triangle_vertex_normals(v: np.ndarray, t: np.ndarray, smooth: bool) -> np.ndarray:
    v = np.asarray(v, np.float64)
    t = np.asarray(t, np.int64)
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    if not smooth:
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
        return np.repeat(fn[:, None, :], 3, axis=1)
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, t[:, k], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    return vn[t]


@dataclass
class NoiseModel:
    enabled: bool = True
    depth_base_m: float = 0.001
    depth_quadratic_per_m: float = 0.0025
    hole_fraction: float = 0.015
    edge_jump_m: float = 0.03
    edge_hole_probability: float = 0.6
    min_range_m: float = 0.2
    max_range_m: float = 6.0
    color_std: float = 3.0

    @classmethod
    def from_config(cls, sim) -> "NoiseModel":
        return cls(sim.noise, sim.depth_noise_base_m, sim.depth_noise_quadratic_per_m, sim.depth_hole_fraction,
                   sim.depth_edge_jump_m, sim.depth_edge_hole_probability, sim.depth_min_range_m,
                   sim.depth_max_range_m, sim.color_noise_std)

    def apply(self, out: RenderOutput, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Sensor images: (rgb uint8 (H,W,3), depth float32 metres with 0 = no measurement)."""
        depth = out.depth_m.copy()
        rgb = out.rgb
        if not self.enabled:
            return _to_uint8(rgb), depth
        valid = (depth >= self.min_range_m) & (depth <= self.max_range_m)
        z = depth
        sigma = self.depth_base_m + self.depth_quadratic_per_m * z * z
        noisy = z + sigma * rng.standard_normal(z.shape, dtype=np.float32)
        # Depth jumps: invalidate pixels next to a discontinuity (stereo edge holes / flying pixels removed).
        jump = np.zeros(z.shape, bool)
        dx = np.abs(np.diff(z, axis=1)) > self.edge_jump_m
        dy = np.abs(np.diff(z, axis=0)) > self.edge_jump_m
        jump[:, 1:] |= dx
        jump[:, :-1] |= dx
        jump[1:, :] |= dy
        jump[:-1, :] |= dy
        holes = rng.random(z.shape, dtype=np.float32)
        keep = valid & (holes >= self.hole_fraction)
        edge_draw = rng.random(z.shape, dtype=np.float32)
        keep &= ~(jump & (edge_draw < self.edge_hole_probability))
        depth = np.where(keep, np.maximum(noisy, 0.0), 0.0).astype(np.float32)
        exposure = np.float32(1.0 + 0.04 * rng.standard_normal())
        noise = rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(self.color_std / 255.0)
        return _to_uint8(rgb * exposure + noise), depth


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
