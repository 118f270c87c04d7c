"""Benchmark of the geometry and clustering stages on this machine.

    python -m taichi_splat.bench.geometry [--splats 50000] [--points 100000] [--k 500] [--repeats 3]

Times (median of `repeats` runs): Poisson-disk sampling, radii + coverage for a
`--splats`-splat sphere; K-means of `--points` splat positions into `--k`
clusters, against scikit-learn's KMeans (n_init=1, k-means++ init, same data,
same process) when scikit-learn is installed.
"""
from __future__ import annotations

import argparse
import statistics
import time



def _median_time(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main(argv=None) -> dict:
    from .. import clustering, geometry, runtime

    ap = argparse.ArgumentParser(prog="python -m taichi_splat.bench.geometry", description=__doc__.splitlines()[0])
    ap.add_argument("--splats", type=int, default=50_000)
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--k", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--shape", default="sphere")
    args = ap.parse_args(argv)
    runtime.ensure_init()
    results = {}

    mesh, _ = geometry.load_mesh(args.shape)
    spacing = geometry.spacing_for_count(mesh.area, args.splats)

    def sample():
        return geometry.poisson_disk_sample(mesh, spacing, seed=0)

    t_sample, (pts, _) = _median_time(sample, args.repeats)
    t_total, splats = _median_time(lambda: geometry.sample_splats(mesh, count=args.splats, seed=0), args.repeats)
    # sample_splats samples once more when the first pass misses the count by > 2 %.
    passes = 1 if abs(len(pts) / args.splats - 1) <= 0.02 else 2
    t_radii = max(t_total - passes * t_sample, 0.0)
    results.update(sampling_s=t_sample, sample_splats_s=t_total, radii_coverage_s=t_radii,
                   splats=len(splats), coverage=splats.coverage,
                   mean_radius_over_spacing=float(splats.radii.mean() / splats.spacing))
    print(f"[geometry] {args.shape}: {len(splats)} splats, coverage {splats.coverage:.5f}, "
          f"mean radius {results['mean_radius_over_spacing']:.3f} x spacing")
    print(f"[geometry] one Poisson-disk pass {t_sample:.3f} s; sample_splats total {t_total:.3f} s "
          f"({passes} sampling pass(es) ~{passes * t_sample:.3f} s, normals + radii + coverage ~{t_radii:.3f} s)")

    blob, _ = geometry.load_mesh("blob")
    points = geometry.sample_splats(blob, count=args.points, seed=0).positions
    k = min(args.k, len(points))
    clustering.kmeans(points[: min(len(points), 2000)], min(k, 50))  # compile outside the timing
    t_ours, (_, _, inertia, iters) = _median_time(lambda: clustering.kmeans(points, k, seed=0), args.repeats)
    results.update(kmeans_points=len(points), kmeans_k=k, kmeans_s=t_ours, kmeans_inertia=inertia,
                   kmeans_iterations=iters)
    print(f"[kmeans] {len(points)} points, K={k}: ours {t_ours:.3f} s ({iters} iterations, inertia {inertia:.6g})")
    try:
        from sklearn.cluster import KMeans
    except ImportError:
        print("[kmeans] scikit-learn not installed: no reference timing")
        return results

    def sk():
        return KMeans(k, n_init=1, init="k-means++", random_state=0).fit(points)

    t_sk, km = _median_time(sk, args.repeats)
    results.update(sklearn_s=t_sk, sklearn_inertia=float(km.inertia_), speedup_vs_sklearn=t_sk / t_ours)
    print(f"[kmeans] scikit-learn KMeans(n_init=1): {t_sk:.3f} s ({km.n_iter_} iterations, "
          f"inertia {km.inertia_:.6g})")
    print(f"[kmeans] ratio sklearn/ours = {t_sk / t_ours:.2f}x; inertia ours/sklearn = "
          f"{inertia / km.inertia_:.4f}")
    return results


if __name__ == "__main__":
    main()
