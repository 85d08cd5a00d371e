"""Registration of a later session to the reference by submaps (registration.py): the robust coarse-to-fine fit,
degenerate directions, the start-offset search, the checks along a session and the refusals."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from fruittrack.errors import AlignmentError
from fruittrack.geometry import invert, make_T, transform
from fruittrack.registration import AnchorMap, ReferenceTracker, Settings, bootstrap, register_submap, \
    search_alignment

VOXELS = (0.08, 0.04, 0.02)


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def _settings(**kw) -> Settings:
    base = dict(check_interval_m=0.5, submap_length_m=1.0, max_correction_m=0.1, max_correction_deg=3.0,
                max_unregistered_m=1.5, min_fitness=0.15, min_relative_fitness=0.6, min_coverage=0.3,
                search_radius_m=0.6, search_yaw_deg=25.0, search_step_m=0.08, search_yaw_step_deg=2.5,
                max_ambiguity=0.9, up_axis=2, global_registration=False, global_voxel_size_m=None,
                ransac_max_iterations=1000, ransac_confidence=0.99, seed=0)
    base.update(kw)
    return Settings(**base)


def _row(rng: np.random.Generator, length_m: float = 3.0, clutter: int = 0) -> np.ndarray:
    """A crop-row-like static scene: floor, two pipes along x, pots and leaning stems at irregular spacing, plus
    ``clutter`` random leaf-like patches (what changes between sessions)."""
    parts = []
    g = rng.uniform([-0.5, -0.2], [length_m + 0.5, 1.6], (6000, 2))
    parts.append(np.column_stack([g, np.zeros(len(g))]))
    for y in (0.35, 0.45):  # pipes along the row
        x = rng.uniform(-0.5, length_m + 0.5, 1500)
        a = rng.uniform(0, 2 * np.pi, len(x))
        parts.append(np.column_stack([x, y + 0.026 * np.cos(a), 0.1 + 0.026 * np.sin(a)]))
    x = 0.2
    while x < length_m:
        a = rng.uniform(0, 2 * np.pi, 500)
        h = rng.uniform(0, 0.3, 500)
        parts.append(np.column_stack([x + 0.09 * np.cos(a), 0.7 + 0.09 * np.sin(a), h]))  # pot
        lean = rng.normal(0, 0.06, 2)
        z = rng.uniform(0.3, 1.5, 400)
        parts.append(np.column_stack([x + lean[0] * (z - 0.3), 0.7 + lean[1] * (z - 0.3), z]))  # stem
        x += 0.4 * rng.uniform(0.85, 1.15)
    for _ in range(clutter):
        c = rng.uniform([0, 0.55, 0.3], [length_m, 0.85, 1.5])
        u, v = rng.normal(size=3), rng.normal(size=3)
        s = rng.uniform(-0.06, 0.06, (60, 2))
        parts.append(c + s[:, :1] * u / np.linalg.norm(u) + s[:, 1:] * v / np.linalg.norm(v))
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(1)
    static = _row(rng)
    ref_leaves = _row(np.random.default_rng(2), clutter=150)[len(static):]  # leaf patches of the reference
    cur_leaves = _row(np.random.default_rng(3), clutter=150)[len(static):]  # drawn anew for the later session
    return static, ref_leaves, cur_leaves


def _pose_error(A, B):
    D = invert(A) @ B
    return float(np.linalg.norm(D[:3, 3])), float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))


def _current_submap(static, cur_leaves, T_ref_from_cur, x0=0.0, x1=1.2, noise=0.003, seed=4):
    rng = np.random.default_rng(seed)
    pts = np.concatenate([static, cur_leaves])
    pts = pts[(pts[:, 0] >= x0) & (pts[:, 0] <= x1)]
    pts = pts + rng.normal(0, noise, pts.shape)
    return transform(invert(T_ref_from_cur), pts)  # expressed in the current session's own frame


def test_robust_fit_ignores_redrawn_leaves(scene):
    static, ref_leaves, cur_leaves = scene
    anchors = AnchorMap(np.concatenate([static, ref_leaves]), VOXELS)
    T_true = make_T(_rz(1.5), [0.03, -0.02, 0.01])
    src = _current_submap(static, cur_leaves, T_true)
    fit = register_submap(src, anchors, np.eye(4))
    dt, dr = _pose_error(fit.T_target_from_source, T_true)
    assert dt < 0.006 and dr < 0.25, (dt, dr)
    assert fit.degenerate_dims == 0
    assert 0.3 < fit.fitness < 1.0  # the new leaves do not fit


def test_degenerate_direction_keeps_the_prior():
    """A floor and a wall of leaves (two planes parallel to x) fix everything but x: x keeps the guess instead of
    a value fitted to noise."""
    rng = np.random.default_rng(0)
    g = rng.uniform([-1, -0.5], [3, 0.8], (8000, 2))
    floor = np.column_stack([g, np.zeros(len(g))])
    w = rng.uniform([-1, 0.4], [3, 1.5], (8000, 2))
    wall = np.column_stack([w[:, 0], np.full(len(w), 0.8), w[:, 1]])
    world = np.concatenate([floor, wall])
    anchors = AnchorMap(world, VOXELS)
    T_true = make_T(None, [0.0, 0.03, 0.02])
    src = transform(invert(T_true), world[(world[:, 0] > 0) & (world[:, 0] < 1.5)])
    guess = make_T(None, [0.05, 0.0, 0.0])  # 5 cm off along x, which nothing here measures
    fit = register_submap(src, anchors, guess)
    assert fit.degenerate_dims >= 1
    t = fit.T_target_from_source[:3, 3]
    assert abs(t[0] - 0.05) < 0.005  # x stays at the guess
    assert abs(t[1] - 0.03) < 0.004 and abs(t[2] - 0.02) < 0.004


def test_search_recovers_a_large_start_offset(scene):
    static, ref_leaves, cur_leaves = scene
    anchors = AnchorMap(np.concatenate([static, ref_leaves]), VOXELS)
    T_true = make_T(_rz(-14.0), [0.42, 0.12, 0.0])
    src = _current_submap(static, cur_leaves, T_true, 0.0, 2.0)
    res = search_alignment(src, anchors, np.eye(4), _settings())
    dt, dr = _pose_error(res.fit.T_target_from_source, T_true)
    assert res.method == "search"
    assert dt < 0.01 and dr < 0.4, (dt, dr)
    assert res.n_hypotheses > 1000


def test_guess_wins_among_equals_and_unrelated_is_refused(scene):
    static, ref_leaves, cur_leaves = scene
    anchors = AnchorMap(np.concatenate([static, ref_leaves]), VOXELS)
    src = _current_submap(static, cur_leaves, np.eye(4))
    res, info = bootstrap(src, None, anchors, np.eye(4), _settings(), (0, 10), "CUR")
    assert res.method == "guess" and info["offset_from_guess_m"] < 0.01
    other = _row(np.random.default_rng(9), clutter=150)
    other = other[(other[:, 0] > 0) & (other[:, 0] < 1.2)] + [0, 5.0, 0]  # nothing of the reference
    with pytest.raises(AlignmentError, match=r"CUR: frames 0-10 cannot be registered"):
        bootstrap(other, None, anchors, np.eye(4), _settings(), (0, 10), "CUR")


def _driving_frames(world: np.ndarray, n: int, drift_per_frame: float):
    """(frame, odometry pose, points in the camera) of a camera at y = 0 moving along x by 2 cm per frame through
    ``world (N,3)``; the odometry's pose drifts in y by ``drift_per_frame`` per frame."""
    for i in range(n):
        T_true = make_T(None, [0.02 * i, 0.0, 0.0])
        T_odo = make_T(None, [0.02 * i, drift_per_frame * i, 0.0])
        near = world[(np.abs(world[:, 0] - 0.02 * i - 0.3) < 0.4)]
        yield i, T_odo, transform(invert(T_true), near[::3])


def test_tracker_removes_drift_and_refuses_a_lost_session(scene):
    static, ref_leaves, cur_leaves = scene
    anchors = AnchorMap(np.concatenate([static, ref_leaves]), VOXELS)
    world = np.concatenate([static, cur_leaves])
    s = _settings(check_interval_m=0.3, submap_length_m=0.6)

    frames = functools.partial(_driving_frames, world)

    tr = ReferenceTracker(anchors, np.eye(4), s, baseline_fitness=0.5, where="CUR")
    est = [tr.pose(i, T, p) for i, T, p in frames(120, 0.0002)]  # 2.4 cm of drift over 2.4 m
    err = abs(est[-1][1, 3])
    assert err < 0.008, err  # the checks took it out
    h = tr.health()
    assert h["checks"] >= 6 and h["ok"] == h["checks"]
    tr = ReferenceTracker(anchors, np.eye(4), s, baseline_fitness=0.5, where="CUR")
    with pytest.raises(AlignmentError, match=r"CUR: lost the reference from frame \d+ to frame \d+"):
        for i, T, p in frames(150, 0.01):  # 1 cm per frame: far beyond what a check may correct
            tr.pose(i, T, p)


def test_tracker_follows_a_row_whose_static_share_falls(scene):
    """Along a row the share of what stayed changes: here the static structure the later session sees thins from
    all of it at the start to a twentieth at 2.4 m, under the same redrawn leaves. The fitness falls well below 0.6 of
    the bootstrap's, yet every check is right: judged against the last accepted check's level the tracker follows
    (judged against the bootstrap's it declared the session lost; a lost one: the test above)."""
    static, _, cur_leaves = scene
    anchors = AnchorMap(static, VOXELS)  # the reference's static anchors; the later session's leaves are new
    keep = np.random.default_rng(5).uniform(size=len(static)) < 1.0 - 0.95 * np.clip(static[:, 0] / 2.4, 0, 1)
    world = np.concatenate([static[keep], cur_leaves])
    s = _settings(check_interval_m=0.3, submap_length_m=0.6)

    frames = functools.partial(_driving_frames, world)

    first = register_submap(np.concatenate([transform(T, p) for _, T, p in frames(15, 0.0)]), anchors, np.eye(4))
    tr = ReferenceTracker(anchors, np.eye(4), s, baseline_fitness=first.fitness, where="CUR")
    est = [tr.pose(i, T, p) for i, T, p in frames(120, 0.0002)]
    h = tr.health()
    fits = [c["fitness"] for c in h["check_log"]]
    assert min(fits) < 0.6 * first.fitness, (first.fitness, fits)  # the case the bootstrap's level refused
    assert h["checks"] >= 6 and h["ok"] == h["checks"] and h["relocalised"] == 0, h
    assert abs(est[-1][1, 3]) < 0.008


def test_search_turns_about_the_robot_not_the_submap(scene):
    """A robot parked 0.47 m off and turned 20 deg: about its own position that is a 0.47 m offset, inside the
    search radius; about the submap's centroid a metre ahead it would need a shift beyond the radius."""
    static, ref_leaves, cur_leaves = scene
    anchors = AnchorMap(np.concatenate([static, ref_leaves]), VOXELS)
    T_true = make_T(_rz(20.0), [-0.4, 0.25, 0.0])
    src = _current_submap(static, cur_leaves, T_true, 0.0, 2.0)
    c = src.mean(axis=0)
    shift_about_centroid = T_true[:3, 3] + T_true[:3, :3] @ c - c
    assert np.linalg.norm(shift_about_centroid[:2]) > _settings().search_radius_m  # the case that failed before
    res, info = bootstrap(src, None, anchors, np.eye(4), _settings(), (0, 10), "CUR")
    dt, dr = _pose_error(res.fit.T_target_from_source, T_true)
    assert dt < 0.01 and dr < 0.4, (dt, dr, info)


def _periodic_row(rng, stand: bool) -> np.ndarray:
    """Identical pots and straight stems every 0.4 m (a row that repeats exactly) and, optionally, one stand at
    x = 2.0-2.3 m that does not repeat."""
    parts = []
    for x in np.arange(0.0, 3.01, 0.4):
        a = rng.uniform(0, 2 * np.pi, 800)
        parts.append(np.column_stack([x + 0.09 * np.cos(a), 0.7 + 0.09 * np.sin(a), rng.uniform(0, 0.3, 800)]))
        parts.append(np.column_stack([np.full(300, x), np.full(300, 0.7), rng.uniform(0.3, 1.5, 300)]))
    if stand:
        p = rng.uniform([2.0, 0.55, 0.3], [2.3, 0.75, 0.6], (4000, 3))
        k = rng.integers(0, 3, len(p))  # onto the faces of the box
        lo, hi = np.array([2.0, 0.55, 0.3]), np.array([2.3, 0.75, 0.6])
        p[np.arange(len(p)), k] = np.where(rng.random(len(p)) < 0.5, lo[k], hi[k])
        parts.append(p)
    return np.concatenate(parts)


def test_ambiguous_bootstrap_grows_until_unique(monkeypatch):
    """Half a spacing off on a row that repeats exactly: the first metre fits two places equally, so the
    bootstrap grows; the longer submap reaches the stand that does not repeat and is registered (issue 11). When
    every submap stays ambiguous, the session is refused with one line."""
    from types import SimpleNamespace

    from fruittrack import pipeline
    from fruittrack.config import Config
    from fruittrack.errors import AmbiguousAlignmentError

    world = _periodic_row(np.random.default_rng(0), stand=True)
    anchors = AnchorMap(world, VOXELS)
    T_true = make_T(None, [0.2, 0.0, 0.0])
    cur = transform(invert(T_true), world + np.random.default_rng(1).normal(0, 0.002, world.shape))
    short = cur[(cur[:, 0] > 0.3) & (cur[:, 0] < 1.3)]
    long_ = cur[(cur[:, 0] > 0.3) & (cur[:, 0] < 2.5)]
    cfg = Config()
    cfg.alignment.global_registration = False
    seq = SimpleNamespace(root="CUR")
    ref = SimpleNamespace(fruits=SimpleNamespace(centroids=np.zeros((0, 3))))

    def submaps(*subs):
        def gen(seq, cfg, gate_only):
            for k, s in enumerate(subs):
                yield s, None, 10 * (k + 1), np.zeros((0, 3)), None
        return gen

    monkeypatch.setattr(pipeline, "bootstrap_submaps", submaps(short, long_))
    found, info = pipeline.register_bootstrap(seq, cfg, False, anchors, np.eye(4), ref)
    dt, _ = _pose_error(found.fit.T_target_from_source, T_true)
    assert dt < 0.01 and info["grown_after_ambiguity"] and info["frames"] == [0, 19], (dt, info)
    monkeypatch.setattr(pipeline, "bootstrap_submaps", submaps(short, short))
    with pytest.raises(AmbiguousAlignmentError, match=r"CUR: frames 0-19 fit the reference in more than one place"):
        pipeline.register_bootstrap(seq, cfg, False, anchors, np.eye(4), ref)


# ------------------------------------------------------------------------------------------ free space

POSTS_X = np.arange(0.0, 2.81, 0.4)  # a row that starts at x = 0 and repeats exactly every 0.4 m
_K = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
_R_REF_FROM_CAM = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # looking along +y at the row, x to the right


def _render_depth(T_ref_from_cam: np.ndarray, w: int = 160, h: int = 120) -> np.ndarray:
    """Ray-cast depth of the floor (z = 0) and plants (cylinders of radius 10 cm), 1.2 m tall,
    at ``POSTS_X`` on y = 0.7."""
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    d_cam = np.stack([(u - _K[0, 2]) / _K[0, 0], (v - _K[1, 2]) / _K[1, 1], np.ones_like(u)], axis=-1)
    d = d_cam @ T_ref_from_cam[:3, :3].T
    o = T_ref_from_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        a = d[..., 0] ** 2 + d[..., 1] ** 2
        for x in POSTS_X:
            b = 2 * (d[..., 0] * (o[0] - x) + d[..., 1] * (o[1] - 0.7))
            c = (o[0] - x) ** 2 + (o[1] - 0.7) ** 2 - 0.1 ** 2
            tc = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
            hit = np.isfinite(tc) & (tc > 0) & (o[2] + tc * d[..., 2] >= 0) & (o[2] + tc * d[..., 2] <= 1.2)
            t = np.where(hit & (tc < t), tc, t)
    return np.where(np.isfinite(t), t, 0.0)  # the depth: d_cam has unit z


def _post_row_anchors() -> np.ndarray:
    """The reference's anchors: the plants and the strip of floor they stand on."""
    g = np.arange(-1.5, 4.0, 0.02)
    floor = np.array([(x, y, 0.0) for x in g for y in np.arange(0.4, 1.0, 0.02)])
    a = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    posts = np.array([(x + 0.1 * np.cos(t), 0.7 + 0.1 * np.sin(t), z) for x in POSTS_X for t in a
                      for z in np.arange(0.0, 1.2, 0.02)])
    return np.concatenate([floor, posts])


def _post_row_session(T_ref_from_odom: np.ndarray):
    """A later session driving from x = -0.6 to 0.6 m (reference frame) past the row's start: its submap (odometry
    frame) and its depth views."""
    from fruittrack.registration import DepthViews

    T_odom_from_cam, depths, pts = [], [], []
    for x in np.linspace(-0.6, 0.6, 25):
        T_ref_from_cam = make_T(_R_REF_FROM_CAM, [x, 0.0, 0.6])
        D = _render_depth(T_ref_from_cam)
        T_oc = invert(T_ref_from_odom) @ T_ref_from_cam
        vv, uu = np.nonzero(D[::4, ::4] > 0)
        z = D[::4, ::4][vv, uu]
        p_cam = np.column_stack([(4 * uu - _K[0, 2]) * z / _K[0, 0], (4 * vv - _K[1, 2]) * z / _K[1, 1], z])
        pts.append(transform(T_oc, p_cam[z < 2.5]))
        T_odom_from_cam.append(T_oc)
        depths.append(D[::2, ::2])
    views = DepthViews(np.array(T_odom_from_cam), np.array(depths), 2, _K, 0.1, 2.5, 0.001, 0.0015)
    return np.concatenate(pts), views


def test_free_space_rules_out_a_plant_spacing_alias():
    """The row repeats exactly every 0.4 m and the later session starts 0.2 m from the same-start guess: the
    truth and the alias 0.4 m further along fit its points equally (floor and plants), and no fruit tells
    them apart: refused before. Under the alias the reference's first plant stands where the camera saw the floor
    behind it; the free-space test rules it out (issue 11)."""
    from fruittrack.errors import AmbiguousAlignmentError
    from fruittrack.registration import free_space_consistency

    anchors = AnchorMap(_post_row_anchors(), VOXELS)
    T_true = make_T(None, [-0.2, 0.0, 0.0])
    T_alias = make_T(None, [0.2, 0.0, 0.0])
    src, views = _post_row_session(T_true)
    c_true, n_true = free_space_consistency(views, anchors.levels[-1][0], T_true, 0.03)
    c_alias, n_alias = free_space_consistency(views, anchors.levels[-1][0], T_alias, 0.03)
    # below 1 at the truth: the points on a plant's silhouette, whose pixels miss it
    assert c_true > 0.9 and n_true > 10000, (c_true, n_true)
    assert c_alias < c_true - 0.2, (c_alias, c_true)
    with pytest.raises(AmbiguousAlignmentError, match="fit the reference in more than one place"):
        bootstrap(src, None, anchors, np.eye(4), _settings(), (0, 24), "CUR")  # without the views
    res, info = bootstrap(src, None, anchors, np.eye(4), _settings(), (0, 24), "CUR", views=views)
    dt, dr = _pose_error(res.fit.T_target_from_source, T_true)
    assert dt < 0.01 and dr < 0.3, (dt, dr, info)
    assert info["free_space"]["resolved"] and info["free_space"]["ambiguity"] < 0.9, info["free_space"]
