"""Per-fruit size and ripeness from the map (issue 16; Lobefaro et al. 2025 monitor fruit growth): pure functions
over numpy arrays, used by :mod:`fruittrack.pipeline` for the ``fruits.csv`` columns ``diameter_m``,
``volume_m3``, ``n_views``, ``quality`` and ``hue_deg``.

The surface of a fruit that an RGB-D camera sees is a cap: one side of it, never the back. Its size comes from a
sphere fitted to that cap, in three steps:

1. algebraic least squares (Kasa 1976; the linear "sphere fit": ``|p|^2 = 2 c.p + (r^2 - |c|^2)``), which needs no
   starting point but shrinks the radius on small caps;
2. a geometric refinement of ``|p - c| - r`` by iteratively reweighted Gauss-Newton with Huber weights (Huber 1964;
   tuning constant 1.345 x the residual scale, Holland & Welsch 1977, 95 % efficiency under Gaussian noise), the
   scale being 1.4826 x the median absolute residual (Rousseeuw & Croux 1993), so stray leaf or background voxels
   that carry the fruit's label weigh little;
3. checks: the centre must lie behind the visible surface as seen from every camera position that saw the fruit
   (a cap is convex towards the camera), and the cap must constrain the radius: its standard error from the
   Gauss-Newton covariance (``s^2 (J^T W J)^-1``) must be a small fraction of the radius. A cap that is too flat or
   too small for its noise fails this and is flagged instead of reported.

Where the fit is ``ok`` and the silhouette estimate is larger, the two are averaged (:func:`combined_diameter_m`).

Quality flags: ``ok`` (the fit is used), ``partial`` (points enough but the cap does not constrain the sphere, or
its centre is in front of the surface), ``few_points`` (fewer points than a fit needs). Where the fit is not
``ok`` the caller keeps the silhouette estimate (:mod:`fruittrack.instances` rule 4).

Known limits (benchmarks/results/fruit_size.md): the simulated fruits are lobed, blocky pepper shapes whose
truth is the mean of their bounding-box extents, and a sphere fitted to their visible side is within a few per cent
of it; on the real Azure Kinect frames of ``../shared/data/grap_orchard`` the time-of-flight surface of the
reference tennis balls is more curved than the balls (a sphere fitted to every pixel of the 60 mm ball gives
47-49 mm, of the 120 mm ball 107-109 mm), so a fit alone is 7-22 % small there; raised halfway towards the larger
silhouette (:func:`combined_diameter_m`) both balls are within 9 % on both frames, at the cost of the simulated
median error going from 4.4 to 5.7 % (p90 10.1 -> 11.3 %). Requiring the sphere to fill the masks' outlines also
corrects the balls but not the peppers (their outline is not a circle): tried, it put the simulated median error
from 4 % to 17 %, so it is not used.

Hue: the circular mean (Mardia & Jupp 2000, Sec. 2.2.1) of the per-point hue on the ripening scale of
:func:`hue_deg_of_rgb` (green 120, yellow 60, red 0, purplish reds below 0): a plain mean of angles fails across
the red wrap (359 and 1 average to 180, not 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .config import MeasurementConfig

QUALITY_OK, QUALITY_PARTIAL, QUALITY_FEW_POINTS = "ok", "partial", "few_points"
QUALITIES = (QUALITY_OK, QUALITY_PARTIAL, QUALITY_FEW_POINTS)
# Consistency constant of the median absolute deviation for Gaussian noise (Rousseeuw & Croux 1993).
MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class SphereFit:
    """A sphere fitted to surface points: centre (3,), radius, the radius's standard error, the robust residual
    scale (metres) and the number of points."""

    center: np.ndarray
    radius_m: float
    radius_std_m: float
    residual_scale_m: float
    n_points: int


@dataclass(frozen=True)
class FruitSize:
    """The size of one fruit: ``diameter_m`` (the fit's where ``quality`` is ok, else the fallback given),
    ``fit`` (None when no sphere could be fitted) and ``quality`` (one of :data:`QUALITIES`)."""

    diameter_m: float
    quality: str
    fit: SphereFit | None


def fit_sphere_algebraic(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Linear least-squares sphere (Kasa 1976) through ``points (N,3)``, N >= 4: ``(center (3,), radius_m)``.
    Raises ValueError when the points are degenerate (coplanar or collinear: no unique sphere)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) < 4:
        raise ValueError(f"a sphere needs at least 4 points, got {len(p)}")
    mean = p.mean(axis=0)
    q = p - mean  # centred: the normal equations stay well conditioned far from the origin
    A = np.column_stack([2.0 * q, np.ones(len(q))])
    b = (q ** 2).sum(axis=1)
    sol, _, rank, sv = np.linalg.lstsq(A, b, rcond=None)
    if rank < 4 or sv[-1] <= 1e-9 * sv[0]:
        raise ValueError("the points are coplanar or collinear: no unique sphere")
    c = sol[:3]
    r2 = sol[3] + c @ c
    if not np.isfinite(r2) or r2 <= 0:
        raise ValueError("no real sphere fits the points")
    return c + mean, float(math.sqrt(r2))


def _huber(x: np.ndarray, k: float) -> np.ndarray:
    """Huber's IRLS weight psi(x)/x of standardised residuals x (Huber 1964)."""
    a = np.abs(x)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))


def fit_sphere_robust(points: np.ndarray, huber_k: float, max_iterations: int,
                      min_scale_m: float = 1e-4) -> SphereFit:
    """Sphere through surface ``points (N,3)``, N >= 4: :func:`fit_sphere_algebraic`, then Huber-weighted
    Gauss-Newton on the geometric residuals ``|p - c| - r`` (module docstring, step 2; ``huber_k`` and
    ``max_iterations`` as in ``cfg.measurement``). ``min_scale_m``: floor of
    the residual scale (noise-free points would otherwise give infinite weights). Raises ValueError on degenerate
    points."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    c, r = fit_sphere_algebraic(p)
    x = np.append(c, r)

    def linearise(x):
        d = p - x[:3]
        dist = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        e = dist - x[3]
        scale = max(MAD_TO_SIGMA * float(np.median(np.abs(e - np.median(e)))), min_scale_m)
        return e, np.column_stack([-d / dist[:, None], -np.ones(len(p))]), _huber(e / scale, huber_k), scale

    for _ in range(max_iterations):
        e, J, w, _ = linearise(x)
        JW = J * w[:, None]
        try:
            step = np.linalg.solve(JW.T @ J, -JW.T @ e)
        except np.linalg.LinAlgError:
            raise ValueError("the sphere fit is singular (degenerate points)") from None
        x = x + step
        if not np.isfinite(x).all():
            raise ValueError("the sphere fit diverged")
        if np.linalg.norm(step) < 1e-9:
            break
    e, J, w, scale = linearise(x)
    # The M-estimator's covariance (Huber 1981, Sec. 7.6): s^2 sum(psi^2) / (n - p) / mean(psi')^2 (J^T J)^-1 with
    # psi the Huber function of the standardised residuals. Where most residuals lie beyond the Huber threshold
    # (a fluke scale from few points) mean(psi') is small and the radius is rightly uncertain.
    u = e / scale
    psi = np.clip(u, -huber_k, huber_k)
    inliers = float((np.abs(u) <= huber_k).mean())
    s2 = scale ** 2 * float((psi ** 2).sum()) / max(len(p) - 4, 1) / max(inliers, 1e-6) ** 2
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        raise ValueError("the sphere fit is singular (degenerate points)") from None
    if x[3] <= 0:
        raise ValueError("the sphere fit diverged")
    return SphereFit(x[:3].copy(), float(x[3]), float(math.sqrt(max(cov[3, 3], 0.0))), scale, len(p))


def center_behind_surface(fit: SphereFit, points: np.ndarray, view_centers: np.ndarray) -> bool:
    """True when, from every camera position ``view_centers (V,3)``, the sphere's centre is further away than
    the centroid of the visible surface ``points (N,3)``: a camera sees the near side of a convex fruit, so the
    centre lies behind what it saw. True without view positions (nothing to check)."""
    v = np.asarray(view_centers, np.float64).reshape(-1, 3)
    if len(v) == 0:
        return True
    s = np.asarray(points, np.float64).reshape(-1, 3).mean(axis=0)
    return bool((np.linalg.norm(fit.center - v, axis=1) > np.linalg.norm(s - v, axis=1)).all())


def measure_fruit(points: np.ndarray, view_centers: np.ndarray, fallback_diameter_m: float,
                  m: "MeasurementConfig") -> FruitSize:
    """Size of one fruit from its own surface points ``(N,3)`` (world frame) and the camera positions that saw
    it ``(V,3)``, with the settings ``m`` (``cfg.measurement``): the sphere fit's diameter when it passes the checks
    of the module docstring (quality ok), else ``fallback_diameter_m`` flagged ``partial`` or ``few_points``."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) < m.min_points:
        return FruitSize(float(fallback_diameter_m), QUALITY_FEW_POINTS, None)
    try:
        fit = fit_sphere_robust(p, m.huber_k, m.max_iterations)
    except ValueError:
        return FruitSize(float(fallback_diameter_m), QUALITY_PARTIAL, None)
    ok = fit.radius_std_m <= m.max_radius_rel_std * fit.radius_m and center_behind_surface(fit, p, view_centers)
    if not ok:
        return FruitSize(float(fallback_diameter_m), QUALITY_PARTIAL, fit)
    return FruitSize(combined_diameter_m(2.0 * fit.radius_m, fallback_diameter_m), QUALITY_OK, fit)


def combined_diameter_m(fit_diameter_m: float, silhouette_diameter_m: float) -> float:
    """The sphere fit's diameter, raised halfway towards the silhouette estimate when that is the larger.

    The two err for different reasons. Occlusion only ever shrinks a silhouette, so a smaller silhouette says
    nothing against the fit. A larger one is evidence that the depth surface itself is too curved: time-of-flight
    depth on a small cap (the 60 mm reference ball of the real orchard frames fits a 47-49 mm sphere at any pixel
    density; benchmarks/results/fruit_size_orchard.md). Then the mean of the two independent estimates is taken.
    """
    sil = float(silhouette_diameter_m)
    if not np.isfinite(sil) or sil <= fit_diameter_m:
        return float(fit_diameter_m)
    return 0.5 * (float(fit_diameter_m) + sil)


def sphere_volume_m3(diameter_m: np.ndarray | float) -> np.ndarray:
    """Volume of a sphere of that diameter (NaN stays NaN)."""
    return np.pi / 6.0 * np.asarray(diameter_m, np.float64) ** 3


def hue_deg_of_rgb(rgb: np.ndarray) -> np.ndarray:
    """Hue in degrees of colours ``(N,3)`` uint8 on the ripening scale of peppers, apples and tomatoes: green 120,
    yellow 60, orange 30, red 0; purplish reds (hue above 300) continue below 0, so ripening only ever lowers it.
    NaN for greys (no hue)."""
    c = np.asarray(rgb, np.float64).reshape(-1, 3) / 255.0
    r, g, b = c[:, 0], c[:, 1], c[:, 2]
    mx, mn = c.max(axis=1), c.min(axis=1)
    span = mx - mn
    grey = span < 1e-6
    span = np.where(grey, 1.0, span)
    h = np.where(mx == r, 60.0 * (((g - b) / span) % 6.0),
                 np.where(mx == g, 60.0 * ((b - r) / span + 2.0), 60.0 * ((r - g) / span + 4.0)))
    h = np.where(h > 300.0, h - 360.0, h)
    return np.where(grey, np.nan, h)


def circular_mean_hue_deg(rgb: np.ndarray) -> float:
    """Circular mean of the hue of colours ``(N,3)`` (greys left out), on the scale of :func:`hue_deg_of_rgb`;
    NaN when no colour has a hue."""
    h = hue_deg_of_rgb(rgb)
    h = np.radians(h[np.isfinite(h)])
    if len(h) == 0:
        return float("nan")
    m = math.degrees(math.atan2(float(np.sin(h).sum()), float(np.cos(h).sum())))  # in (-180, 180]
    m %= 360.0
    return float(m - 360.0 if m > 300.0 else m)


def group_by_label(labels: np.ndarray, ids: np.ndarray) -> list[np.ndarray]:
    """For each id of ``ids (M,)``, the indices of ``labels (N,)`` that carry it (one sort, not M scans)."""
    labels = np.asarray(labels, np.int64)
    order = np.argsort(labels, kind="stable")
    sorted_labels = labels[order]
    lo = np.searchsorted(sorted_labels, ids, side="left")
    hi = np.searchsorted(sorted_labels, ids, side="right")
    return [order[a:b] for a, b in zip(lo, hi)]
