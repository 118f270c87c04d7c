"""Coverage: the fraction of the surface the splats cover, and growing radii / inserting splats until the
target is met (hole-free).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..errors import InputError
from .splats import Splats, tangent_frames
from .clips import clip_keeps, no_clips
from .features import mesh_features
from .fit import MAX_RADIUS, _Fit, _ROW_OFFSET, _SplatSet, _dart_throw, _surface_normals


def surface_test_points(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    points, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return points, mesh.face_normals[faces]


def _clips_of(splats):
    """(m, d) of the splats' clip lines (geometry/clips.py; none: no clips)."""
    m = getattr(splats, "clip_normals", None)
    return no_clips(len(splats.positions)) if m is None else (m, splats.clip_offsets)


def _covering(splats, tree: cKDTree, points: np.ndarray, normals: np.ndarray,
              k: int = 8, plane_tol: float = 0.5, normal_cos: float = 0.3, limit: np.ndarray | None = None):
    """Per test point: covered?, and the nearest splat that could cover it with its
    in-plane distance (within `limit`, the largest radius of each splat, if given);
    and the k neighbours looked at (P, k). A point past a disk's clip line is never
    that disk's."""
    k = min(k, len(splats.positions))
    _, idx = tree.query(points, k=k, workers=-1)
    idx = idx.reshape(len(points), k)
    offset = points[:, None, :] - splats.positions[idx]
    n = splats.plane_normals[idx]
    height = np.einsum("pkd,pkd->pk", offset, n)
    inplane_sq = np.maximum(np.einsum("pkd,pkd->pk", offset, offset) - height**2, 0.0)
    radius = splats.radii[idx]
    facing = np.einsum("pkd,pd->pk", n, normals) > normal_cos
    near_plane = np.abs(height) <= plane_tol * np.maximum(radius, np.sqrt(inplane_sq))
    clip_m, clip_d = _clips_of(splats)
    candidate = facing & near_plane & clip_keeps(offset, clip_m[idx], clip_d[idx])
    covered = np.any(candidate & (inplane_sq <= radius**2), axis=1)
    if limit is not None:
        candidate &= inplane_sq <= limit[idx] ** 2
    # Grow candidate: the compatible splat with the smallest in-plane distance.
    cost = np.where(candidate, inplane_sq, np.inf)
    best = np.argmin(cost, axis=1)
    rows = np.arange(len(points))
    best_idx = idx[rows, best]
    best_dist = np.sqrt(inplane_sq[rows, best])
    has_candidate = np.isfinite(cost[rows, best])
    return covered, best_idx, best_dist, has_candidate, idx


# How far past edge-on a closed surface's back faces are still drawn (sin of the angle),
# judged by each disk's plane: the disks just past the outline cover its rim (where
# disks take the smooth normals' planes, those lean up to half the angle between faces;
# 0.2 or 0.35 here left more holes). The renderer culls by it (render/splat_binning.py);
# the view test below sizes disks for it.
RIM_COS = 0.5

# Coverage along view rays (what a camera sees, not only the projection along each
# disk's normal): a disk tilted off the surface (smooth normals on a coarse mesh,
# curvature, a crease) can cover a point along its normal and still leave a gap for
# an oblique ray. Each test point also gets a random view direction within
# acos(VIEW_COS) = 84 degrees of its face normal, cosine-weighted (as pixels are); the
# ray through the point must hit a disk the renderer draws (not culled: VIEW_CULL_COS,
# RIM_COS with a margin for perspective). Views past the smooth normals' outline
# (VIEW_SMOOTH_COS) are not asked for: there the splats' smooth surface has turned away.
VIEW_COS = 0.1
VIEW_CULL_COS = -(RIM_COS - 0.05)
VIEW_SMOOTH_COS = -0.3
VIEW_MISS = 2e-4     # fraction of view rays left to grow to that ends the rounds (normal test: 5e-4)
VIEW_INSERT_FROM = 4  # from this round on, a missed ray whose disk is held at its bound gets a new splat (_cover):
#                       growth first; from round 0 the shared bunny at 8000 took 5 % more splats, from 4 2 %
VIEW_ROUNDS = 8      # or after this many rounds in all: the last slivers are closed by VIEW_MARGIN
VIEW_MARGIN = 1.05   # on every radius at the end, within its bound (see _cover)
VIEW_LIMIT_SHARE = 0.9  # the view test grows a disk to at most this share of its bound (at the bound a
                        # disk may reach a little past an edge: the bound is a fit)
VIEWS_PER_POINT = 1
VIEW_REACH = 1.25    # a disk grows for a view ray within this x its radius (slivers), not to rays that
                     # graze it far off (they would make it overhang the outline)


def view_directions(normals: np.ndarray, seed: int, per_point: int = VIEWS_PER_POINT,
                    view_cos: float = VIEW_COS) -> np.ndarray:
    """(P, per_point, 3) random unit directions within acos(view_cos) of each normal,
    cosine-weighted (as many as the pixels a camera from there would see of the
    surface; deterministic in `seed`)."""
    rng = np.random.default_rng(seed)
    shape = (len(normals), per_point)
    z = np.sqrt(rng.uniform(view_cos * view_cos, 1.0, shape))
    phi = rng.uniform(0.0, 2.0 * np.pi, shape)
    t1, t2 = tangent_frames(normals)
    s = np.sqrt(1.0 - z * z)
    return ((s * np.cos(phi))[..., None] * t1[:, None] + (s * np.sin(phi))[..., None] * t2[:, None]
            + z[..., None] * normals[:, None])


def _ray_covering(splats, idx: np.ndarray, points: np.ndarray, normals: np.ndarray, views: np.ndarray,
                  plane_tol: float = 0.5, normal_cos: float = 0.3, limit: np.ndarray | None = None):
    """As _covering, along view rays: per test point and view (P, V), whether the line
    through the point along the view hits a drawn disk among its neighbours `idx`
    (P, k) (not a culled back face, near the point) within its radius; and the facing
    disk that ray hits nearest its centre, with that distance (the radius it must grow
    to; within `limit`, if given)."""
    c, n = splats.positions[idx], splats.plane_normals[idx]              # (P, k, 3)
    clip_m, clip_d = _clips_of(splats)
    height = np.einsum("pkd,pkd->pk", c - points[:, None, :], n)[:, None]  # disk plane over the point
    along = np.einsum("pvd,pkd->pvk", views, n)                           # (P, V, k)
    ok = np.abs(along) > 1e-6
    t = height / np.where(ok, along, 1.0)
    hit = points[:, None, None, :] + t[..., None] * views[:, :, None, :]
    off = hit - c[:, None]
    dist_sq = np.einsum("pvkd,pvkd->pvk", off, off)
    radius = splats.radii[idx][:, None]
    reach = np.maximum(radius, np.sqrt(dist_sq))
    near = ok & (along > VIEW_CULL_COS) & (np.abs(height) <= plane_tol * reach) & (np.abs(t) <= 2.0 * reach)
    near &= clip_keeps(off, clip_m[idx][:, None], clip_d[idx][:, None])
    covered = np.any(near & (dist_sq <= radius**2), axis=2)
    candidate = near & (np.einsum("pkd,pd->pk", n, normals) > normal_cos)[:, None]
    if limit is not None:
        candidate &= dist_sq <= limit[idx][:, None] ** 2
    cost = np.where(candidate, dist_sq, np.inf)
    best = np.argmin(cost, axis=2)
    best_cost = np.take_along_axis(cost, best[..., None], axis=2)[..., 0]
    best_idx = np.take_along_axis(np.broadcast_to(idx[:, None], cost.shape), best[..., None], axis=2)[..., 0]
    return covered, best_idx, np.sqrt(best_cost), np.isfinite(best_cost)


def coverage_fraction(splats: Splats, mesh: trimesh.Trimesh, n_samples: int = 200_000, seed: int = 12345) -> float:
    """Fraction of random surface points lying inside some splat disk (METHOD.md 2.3)."""
    points, normals = surface_test_points(mesh, n_samples, seed)
    covered, *_ = _covering(splats, cKDTree(splats.positions), points, normals)
    return float(covered.mean())


def grow_radii_to_cover(splats: Splats, mesh: trimesh.Trimesh, target: float = 0.999, seed: int = 0,
                        max_rounds: int = 40, growth: float = 1.05) -> float:
    """Grow the radii of splats nearest to uncovered points until `target` is met
    (no radius bound, no splats added: sample_splats does both).

    Each round draws fresh surface points, so coverage is not fitted to one
    sample: a round whose sample already meets the target (with a margin) before
    any growth is an independent measurement of the final radii, and its covered
    fraction is what gets stored and returned. Radii only grow, so a point once
    covered stays covered.
    """
    if len(splats) == 0:
        raise InputError("splats: cannot cover a surface with no splats")
    radii = splats.radii.astype(np.float64)
    state = _SplatSet(splats.positions, np.zeros(len(splats), np.int64), splats.normals, splats.tangent_u,
                      splats.tangent_v, radii, np.full(len(splats), np.inf), *_clips_of(splats))
    measured = _cover(state, mesh, target=target, seed=seed, max_rounds=max_rounds, growth=growth)
    splats.radii[:] = state.radii
    splats.coverage = measured
    return measured


def _cover(state: _SplatSet, mesh: trimesh.Trimesh, target: float, seed: int, max_rounds: int = 40,
           growth: float = 1.05, insert: dict | None = None) -> float:
    """The coverage loop of sample_splats and grow_radii_to_cover (see there): per
    round, fresh test points; a splat that can cover an uncovered one within its
    limit grows to it; the rest get new splats (`insert`) or, without, their
    nearest splat grows a little. Returns the covered fraction measured."""
    n_test = int(np.clip(10 * len(state.positions), 50_000, 300_000))
    goal = min(1.0, target + 0.5 * (1 - target))  # a margin, so other samples also meet the target
    view_miss = VIEW_MISS if target < 1.0 else 0.0
    features = insert["fit"].features if insert is not None else mesh_features(mesh)
    measured = float("nan")
    for round_ in range(max_rounds):
        tree = cKDTree(state.positions)
        points, faces = trimesh.sample.sample_surface(mesh, n_test, seed=seed + 1000 + round_)
        face_n = mesh.face_normals[faces]
        covered, best_idx, best_dist, has_candidate, near = _covering(state, tree, points, face_n, limit=state.limit)
        measured = float(covered.mean())
        # The view rays: the disk a missed ray would hit nearest its centre grows to it,
        # if near (slivers); rays grazing a disk far off are left (growing to them would
        # overhang the outline), and get no new splats.
        unseen, view_idx, view_dist = _unseen_views(state, near, mesh, points, faces, features, seed + 5000 + round_)
        if measured >= goal and (round_ + 1 >= VIEW_ROUNDS or unseen.mean() <= view_miss):
            break
        grow_to = np.minimum(view_dist[unseen] * growth, VIEW_LIMIT_SHARE * state.limit[view_idx[unseen]])
        np.maximum.at(state.radii, view_idx[unseen], _short_of_features(state, view_idx[unseen], grow_to, insert))
        # Where that disk is held at its bound (a tight curve: the sag bound), the point
        # gets a splat of its own, as the normal test's misses do (from VIEW_INSERT_FROM).
        if insert is not None and round_ >= VIEW_INSERT_FROM:
            held = unseen & (view_dist > VIEW_LIMIT_SHARE * state.limit[view_idx])
            at = np.flatnonzero(held.any(axis=1))
            if len(at):
                _insert_splats(state, mesh, points[at], faces[at], seed + 64 * round_ + 31, growth=growth, **insert)
        if measured >= goal:
            continue
        miss = ~covered & has_candidate
        np.maximum.at(state.radii, best_idx[miss],
                      np.minimum(best_dist[miss] * growth, state.limit[best_idx[miss]]))
        stuck = ~covered & ~has_candidate
        if not stuck.any():
            continue
        if insert is None:  # no compatible splat near: grow the nearest one a little
            _, nearest = tree.query(points[stuck])
            state.radii[np.unique(nearest)] *= growth
            continue
        _insert_splats(state, mesh, points[stuck], faces[stuck], seed + 64 * round_, growth=growth, **insert)
    else:
        # Rounds ran out while still growing: measure the final radii on a fresh sample.
        points, normals = surface_test_points(mesh, n_test, seed + 99_991)
        covered, *_ = _covering(state, cKDTree(state.positions), points, normals)
        measured = float(covered.mean())
    # The gaps left for oblique rays are slivers a few percent of a radius wide
    # (measured: every ray still missed on the shared liver lies within 1.16 r of a
    # disk, most within 1.03 r), too thin for random test points to find them all:
    # close them at once with a margin on every radius, within its bound.
    every = np.arange(len(state.radii))
    grown = np.minimum(state.radii * VIEW_MARGIN, VIEW_LIMIT_SHARE * state.limit)
    np.maximum(state.radii, _short_of_features(state, every, grown, insert), out=state.radii)
    return measured


def _short_of_features(state: _SplatSet, which: np.ndarray, radii: np.ndarray, insert: dict | None) -> np.ndarray:
    """`radii` for splats `which`, but their current radius where the larger disk would
    reach a feature edge: the rows along a crease or border are sized to reach just
    past it (the outline), and the view test must not push them farther."""
    if insert is None or not insert["fit"].features.n_features or len(which) == 0:
        return radii
    dist = insert["fit"].feature_distance(state.positions[which], upper=float(radii.max()))
    return np.where(dist > radii, radii, state.radii[which])


def _unseen_views(state: _SplatSet, near: np.ndarray, mesh, points, faces, features, seed: int):
    """The view test of _cover on its test points, among their neighbours `near` (P, k):
    per (point, view), whether the ray is missed by every drawn disk while a facing one
    could grow to it (within VIEW_REACH x its radius); that disk and the radius it needs."""
    face_n = mesh.face_normals[faces]
    views = view_directions(face_n, seed)
    seen, view_idx, view_dist, candidate = _ray_covering(state, near, points, face_n, views, limit=state.limit)
    unseen = ~seen & candidate & (view_dist <= VIEW_REACH * state.radii[view_idx])
    # only views that see the splats' smooth surface too: on a coarse mesh a face may
    # face the camera where the smooth normals have turned away (past their outline)
    p, v = np.nonzero(unseen)
    smooth = _surface_normals(mesh, points[p], faces[p], features)
    unseen[p, v] = np.einsum("nd,nd->n", views[p, v], smooth) >= VIEW_SMOOTH_COS
    return unseen, view_idx, view_dist


def _pair_covers(pos, nrm, radius, points, normals, clips, plane_tol: float = 0.5, normal_cos: float = 0.3):
    """Whether each disk covers its paired point, by the test of _covering (`clips`:
    the disks' (m, d))."""
    off = points - pos
    h = np.einsum("nd,nd->n", off, nrm)
    inplane = np.sqrt(np.maximum(np.einsum("nd,nd->n", off, off) - h * h, 0.0))
    return ((np.einsum("nd,nd->n", nrm, normals) > normal_cos) & clip_keeps(off, *clips)
            & (np.abs(h) <= plane_tol * np.maximum(radius, inplane)) & (inplane <= radius))


def _insert_splats(state: _SplatSet, mesh, points, faces, seed: int, *, fit: _Fit,
                   spacing: float, tol: float, sag: float, growth: float = 1.05, max_passes: int = 16) -> None:
    """Cover `points` (uncovered, out of every splat's reach) with new splats: at a
    blue-noise subset of them (half the spacing apart), each as large as its bound
    allows up to the spacing (near a feature edge, moved away from it: see below);
    new splats grow to the points they can reach, and the points still left get
    the next pass."""
    normals = np.asarray(mesh.face_normals, np.float64)[faces]
    r_max = MAX_RADIUS * spacing
    for pass_ in range(max_passes):
        if len(points) == 0:
            break
        priority = np.random.default_rng(seed + pass_).permutation(len(points))
        chosen = _dart_throw(points, priority, 0.5 * spacing)
        p, f = points[chosen], faces[chosen]
        n = _surface_normals(mesh, p, f, fit.features)
        limit = fit.radii(p, f, r_max, tol, sag)
        if fit.features.n_features:
            # Near a feature edge a splat at the point itself can only be about tol
            # large: put it a row's distance from the edge instead, where it still
            # covers the point and a long stretch of the edge, if that holds.
            q, qf = fit.away_from_features(p, f, _ROW_OFFSET * spacing, mesh)
            moved = np.flatnonzero(np.any(q != p, axis=1))
            qn = _surface_normals(mesh, q[moved], qf[moved], fit.features)
            ql = fit.radii(q[moved], qf[moved], r_max, tol, sag)
            ok = (_pair_covers(q[moved], fit.disk_normals(qf[moved], qn), np.minimum(0.95 * ql, spacing), p[moved],
                               normals[chosen[moved]], fit.clips(q[moved], qf[moved]))
                  & (ql > limit[moved]))
            sel = moved[ok]
            p, f, n, limit = p.copy(), f.copy(), n.copy(), limit.copy()
            p[sel], f[sel], n[sel], limit[sel] = q[sel], qf[sel], qn[ok], ql[ok]
        t1, t2 = tangent_frames(fit.disk_normals(f, n))
        new = _SplatSet(p, f, n, t1, t2, np.minimum(limit, spacing), limit, *fit.clips(p, f))
        covered, best_idx, best_dist, reach, _ = _covering(new, cKDTree(p), points, normals, limit=limit)
        grow = ~covered & reach
        np.maximum.at(new.radii, best_idx[grow], np.minimum(best_dist[grow] * growth, limit[best_idx[grow]]))
        state.append(**dataclasses.asdict(new))
        left = ~covered & ~reach
        left[chosen] = False  # not covered even by its own splat (a degenerate spot): give up on it
        points, faces, normals = points[left], faces[left], normals[left]
