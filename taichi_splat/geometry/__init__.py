"""Geometry stage: meshes in, splats out (METHOD.md section 2).

Host-side setup only (numpy, float64): load or build a triangle mesh, sample
blue-noise splat centres on it, give each a normal and tangent frame, and grow
the radii until the surface is covered hole-free.

Modules, bottom up: splats, meshes (loading, repair, parts), features (creases, borders), fit (helpers),
coverage, sampling, interior (samples inside closed meshes), splat_io (files).
"""
from .splats import (  # noqa: F401
    MAX_SPLATS, Splats, SplatFields, tangent_frames, NORMAL_NEIGHBOURS, shading_neighbours)
from .meshes import (  # noqa: F401
    SHAPES, MESH_SUFFIXES, MAX_MESH_FACES, make_shape, load_mesh, stl_problem, validate_mesh, describe_mesh,
    face_components, TOUCH_GAP, join_touching_parts)
from .features import CREASE_ANGLE, MeshFeatures, mesh_features  # noqa: F401
from .fit import MAX_RADIUS, OVERHANG, MIN_RADIUS  # noqa: F401
from .coverage import surface_test_points, coverage_fraction, grow_radii_to_cover  # noqa: F401
from .sampling import poisson_disk_sample, morton_order, cell_radii, spacing_for_count, sample_splats  # noqa: F401
from .interior import (  # noqa: F401
    DEPTH_PROBES, ELASTIC_CLUSTER_DEPTHS, MIN_INTERIOR_PER_CLUSTER, MIN_SAMPLES_PER_CLUSTER,
    elastic_cluster_count, with_interior, interior_samples, inside_along_x)
from .splat_io import write_splats_ply, read_splats_ply  # noqa: F401
