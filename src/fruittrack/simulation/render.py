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
_LIGHT32 = _LIGHT.astype(np.float32)
_AMBIENT = np.float32(0.38)
_DIFFUSE = np.float32(0.72)
_MISS_RGB = np.array([0.80, 0.84, 0.86])  # glasshouse roof / far background


@dataclass
class RenderOutput:
    depth_m: np.ndarray  # (H,W) float32 exact z along the optical axis, 0 = no hit
    instance_ids: np.ndarray  # (H,W) uint16, 0 = background
    rgb: np.ndarray  # (H,W,3) float32 0..1, noise-free shading


class Renderer:
    """A RaycastingScene of mesh parts and a pinhole camera (width x height, K)."""

    def __init__(self, parts: list[MeshPart], width: int, height: int, K: np.ndarray):
        import open3d as o3d

        self.o3d = o3d
        self.width, self.height, self.K = int(width), int(height), np.asarray(K, float)
        # All parts go into ONE geometry (one BVH: faster than thousands of small geometries); per-triangle tables
        # give each triangle its part's instance id, albedo, specular weight and vertex normals.
        self.scene = o3d.t.geometry.RaycastingScene()
        verts, tris, tri_normals, inst, albedo, spec, smooth = [], [], [], [], [], [], []
        base = 0
        for part in parts:
            nt = len(part.triangles)
            verts.append(np.asarray(part.vertices, np.float64))
            tris.append(np.asarray(part.triangles, np.int64) + base)
            base += len(part.vertices)
            tri_normals.append(_triangle_vertex_normals(part.vertices, part.triangles, part.smooth))
            inst.append(np.full(nt, part.instance_id, np.uint16))
            a = np.asarray(part.albedo, np.float32)
            albedo.append(a if a.ndim == 2 else np.tile(a, (nt, 1)))
            spec.append(np.full(nt, part.specular, np.float32))
            smooth.append(np.full(nt, part.smooth, bool))
        # One extra row at the end for rays that hit nothing.
        self.instance_of = np.concatenate(inst + [np.zeros(1, np.uint16)])
        self.albedo_of = np.concatenate(albedo + [_MISS_RGB[None].astype(np.float32)])
        self.specular_of = np.concatenate(spec + [np.zeros(1, np.float32)])
        self.smooth_of = np.concatenate(smooth + [np.zeros(1, bool)])
        self.tri_normals = np.concatenate(tri_normals + [np.zeros((1, 3, 3))]).astype(np.float32)
        fn = self.tri_normals.sum(axis=1)
        self.face_normals = (fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)).astype(np.float32)
        self.face_light = self.face_normals @ _LIGHT32
        all_v = np.concatenate(verts) if verts else np.zeros((0, 3))
        all_t = np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
        self.tri_v0 = all_v[all_t[:, 0]].astype(np.float32)
        self.n_triangles = base_t = len(self.instance_of) - 1
        self.n_parts = len(parts)
        if base_t:
            self.scene.add_triangles(o3d.core.Tensor(np.concatenate(verts).astype(np.float32)),
                                     o3d.core.Tensor(np.concatenate(tris).astype(np.uint32)))
        self.u_term = ((np.arange(self.width) - self.K[0, 2]) / self.K[0, 0]).astype(np.float32)
        self.v_term = ((np.arange(self.height) - self.K[1, 2]) / self.K[1, 1]).astype(np.float32)
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        self.dirs_cam = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1],
                                  np.ones_like(u)], axis=-1).reshape(-1, 3).astype(np.float32)

    def render(self, T_scene_cam: np.ndarray) -> RenderOutput:
        o3d = self.o3d
        R = np.asarray(T_scene_cam[:3, :3], np.float32)
        t = np.asarray(T_scene_cam[:3, 3], np.float32)
        rays = np.empty((self.dirs_cam.shape[0], 6), np.float32)
        rays[:, :3] = t
        # Separable ray directions: R @ (a_u, b_v, 1) = a_u R0 + (b_v R1 + R2); no BLAS (a multithreaded BLAS on
        # (N,3) @ (3,3) fights the raycaster's threads).
        H, W = self.height, self.width
        cols = self.u_term[:, None] * R[:, 0]  # (W,3)
        rows = self.v_term[:, None] * R[:, 1] + R[:, 2]  # (H,3)
        rays.reshape(H, W, 6)[:, :, 3:] = rows[:, None, :] + cols[None, :, :]
        view = rays[:, 3:]
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t_hit = ans["t_hit"].numpy()
        # Misses have an invalid primitive id (2^32 - 1): clamp it onto the extra "miss" row of the tables.
        g = np.minimum(ans["primitive_ids"].numpy(), np.uint32(self.n_triangles)).astype(np.intp)
        depth = np.where(g < self.n_triangles, t_hit, np.float32(0)).astype(np.float32)
        # Flat parts: one colour per triangle and frame (Lambert with the face turned toward the camera).
        to_tri = self.tri_v0 - t
        facing = np.where(np.einsum("ij,ij->i", self.face_normals[:-1], to_tri) < 0, np.float32(1), np.float32(-1))
        sgn = np.append(facing, np.float32(1))
        lam_t = np.clip(sgn * self.face_light, 0, None)
        col_t = self.albedo_of * (_AMBIENT + _DIFFUSE * lam_t)[:, None]
        col_t[-1] = self.albedo_of[-1]
        rgb = np.take(col_t, g, axis=0)
        # Smooth parts (fruits, stems, pipes): interpolated vertex normals per pixel, specular on fruits.
        sm = np.flatnonzero(np.take(self.smooth_of, g))
        if len(sm):
            gs = g[sm]
            uv = ans["primitive_uvs"].numpy()[sm]
            t3 = np.take(self.tri_normals, gs, axis=0)
            bary = np.empty((len(sm), 3), np.float32)
            bary[:, 1:] = uv
            bary[:, 0] = 1.0 - uv[:, 0] - uv[:, 1]
            n = np.einsum("ij,ijk->ik", bary, t3)
            n *= (sgn[gs] / np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n)), 1e-9))[:, None]
            lam = np.clip(n[:, 0] * _LIGHT32[0] + n[:, 1] * _LIGHT32[1] + n[:, 2] * _LIGHT32[2], 0, None)
            col = self.albedo_of[gs] * (_AMBIENT + _DIFFUSE * lam)[:, None]
            spec = self.specular_of[gs]
            sel = np.flatnonzero(spec > 0)
            if len(sel):
                vs = view[sm[sel]]
                vs = vs / np.sqrt(np.einsum("ij,ij->i", vs, vs))[:, None]
                hvec = _LIGHT32[None, :] - vs
                hvec /= np.sqrt(np.einsum("ij,ij->i", hvec, hvec))[:, None]
                x = np.clip(np.einsum("ij,ij->i", n[sel], hvec), 0, None)
                x2 = x * x
                x5 = x2 * x2 * x
                x10 = x5 * x5
                x20 = x10 * x10
                col[sel] += (spec[sel] * (x20 * x20))[:, None]
            rgb[sm] = col
        np.clip(rgb, 0, 1, out=rgb)
        return RenderOutput(depth.reshape(H, W), np.take(self.instance_of, g).reshape(H, W), rgb.reshape(H, W, 3))

    def points_cam(self, depth_m: np.ndarray, stride: int = 1) -> np.ndarray:
        """Camera-frame points (h,w,3) of a depth image (this renderer's rays), on every ``stride``-th pixel."""
        d = self.dirs_cam.reshape(self.height, self.width, 3)[::stride, ::stride]
        return d * depth_m[::stride, ::stride, None]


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
        noise = _noise_bank(rgb.size, rng) * np.float32(self.color_std / 255.0)
        return _to_uint8(rgb * exposure + noise.reshape(rgb.shape)), depth


_BANK: dict = {}


def _noise_bank(size: int, rng: np.random.Generator) -> np.ndarray:
    """``size`` standard normal values: a random window of a fixed bank (much cheaper than fresh draws per pixel)."""
    bank = _BANK.get("bank")
    if bank is None or len(bank) < 2 * size:
        bank = _BANK["bank"] = np.random.default_rng(20240620).standard_normal(2 * size + 1, dtype=np.float32)
    off = int(rng.integers(0, len(bank) - size))
    return bank[off:off + size]


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
