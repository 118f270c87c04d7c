"""Model stage: what the objects are (rest data, clusters, material).

Everything here is built once on the host in float64 and uploaded to Taichi
fields; the per-step code only reads it. Rest data that changes with fracture
or cutting (cluster centres of mass, A_qq inverses) is recomputed by
`cluster_rest_data` and lives in the State.
"""
import dataclasses
import math

import numpy as np
import taichi as ti

from . import runtime
from .clustering import Clustering, cluster_splats
from .errors import InputError
from .field_io import load_fields
from .geometry import Splats, shading_neighbours
from .geometry.clips import CLIP_LINES

# Taichi element types of the simulation's fields, shared by model, state and solver.
vec3 = ti.types.vector(3, ti.f32)
vec6 = ti.types.vector(6, ti.f32)
mat3 = ti.types.matrix(3, 3, ti.f32)

MODES = {"rigid": 0, "linear": 1, "quadratic": 2}
PRIMITIVES = {"splats": 0, "points": 1}
# How the disk second moments enter a cluster's A_pq (Material.moments; METHOD.md section 4):
# "cluster": R_c M_c, the cluster's rotation times its rest moment sum (the default);
# "splat": the sum of every splat's rest moment turned by the splat's own frame, sum w_i R_i J_i^0
# (the variant before the cluster-rotated moments; each splat's rotation is then updated every
# substep); "off": none. True and False mean "cluster" and "off".
MOMENTS = {"cluster": 1, "splat": 2, "off": 0}


# The substep at which `alpha` is the fraction of the way to the goal per substep
# (30 frames/s, 4 substeps). Other substeps get the same stiffness (see step_factors).
REFERENCE_SUBSTEP = 1.0 / 120.0
DEFAULT_SOLID = 0.5


def plastic_flows(mode: str, plastic: bool) -> bool:
    """Whether a material of `mode` with `plastic` set flows (a rigid one never deforms)."""
    return bool(plastic) and mode != "rigid"


@dataclasses.dataclass
class Material:
    """Per-object simulation parameters (METHOD.md sections 4 and 6).

    Stiffness and damping are rates, not per-substep fractions, so a material
    behaves the same at any frame rate and substep count (see `step_factors`)."""
    mode: str = "linear"            # rigid | linear | quadratic
    alpha: float = 0.5              # stiffness: fraction of the way to the goal per 1/120 s substep (a frequency, see step_factors)
    beta: float = 0.5               # deformable share of the goal (linear/quadratic)
    solid: float | None = None      # share of the goal from the whole piece (top of the hierarchy); None: 1 if rigid, else 0.5
    damping: float = 20.0           # decay rate of deformation velocity (relative to the piece's rigid motion), 1/s
    drag: float = 0.0               # decay rate of all velocity (air drag), 1/s
    density: float = 1.0            # with youngs_modulus: kg/m3 (mass per unit volume); else mass per unit surface area
    youngs_modulus: float = 0.0     # Pa; > 0: a physical solid (elastic.py: projective dynamics, alpha/beta/solid unused)
    poisson_ratio: float = 0.3      # with youngs_modulus; [0, 0.49]
    interior: float = 0.5           # with youngs_modulus: interior samples per surface splat (closed surfaces)
    shell_thickness: float = 0.0    # with youngs_modulus, open surfaces: mass = density x area x this; 0: 2 splat spacings
    yield_stress: float = 0.0       # with youngs_modulus and plastic: Pa (sets c_yield = yield_stress / E); 0: use yield
    plastic: bool = False
    yield_: float = 0.05            # c_yield
    creep: float = 5.0              # c_creep, 1/s
    max_plastic: float = 0.6        # c_max
    fracture: float = 0.0           # eps_frac; 0 disables fracture
    moments: bool | str = "cluster"  # disk second moments in A_pq / A_qq (splats only): cluster | splat | off (MOMENTS)
    thickness: float = 0.0          # shell thickness for the moment; 0 means the splat spacing
    centred_quadratic: bool = True  # centre the quadratic terms (conserves momentum)
    volume_preserve: bool = True    # divide A by cbrt(det A)
    friction: float = 0.5
    restitution: float = 0.2

    def validate(self, where: str = "material") -> None:
        if self.mode not in MODES:
            raise InputError(f"{where}.mode: unknown mode {self.mode!r}; allowed: {', '.join(MODES)}")
        if not isinstance(self.moments, bool) and not (isinstance(self.moments, str) and self.moments in MOMENTS):
            raise InputError(f"{where}.moments: {self.moments!r} is invalid; allowed: {', '.join(MOMENTS)}, "
                             "true (= cluster), false (= off)")
        if self.solid is not None and not (isinstance(self.solid, (int, float)) and not isinstance(self.solid, bool)
                                           and 0.0 <= self.solid <= 1.0):
            raise InputError(f"{where}.solid: {self.solid!r} is out of range; allowed: [0, 1]")
        checks = {"alpha": (0.0, 1.0, False), "beta": (0.0, 1.0, True),
                  "damping": (0.0, 1e4, True), "drag": (0.0, 1e4, True),
                  "density": (0.0, 1e12, False), "yield_": (0.0, 1e3, True), "creep": (0.0, 1e6, True),
                  "max_plastic": (0.0, 1e3, True), "fracture": (0.0, 1e6, True), "thickness": (0.0, 1e6, True),
                  "friction": (0.0, 10.0, True), "restitution": (0.0, 1.0, True),
                  "youngs_modulus": (0.0, 1e13, True), "poisson_ratio": (0.0, 0.49, True),
                  "interior": (0.0, 8.0, True), "shell_thickness": (0.0, 1e6, True), "yield_stress": (0.0, 1e13, True)}
        for name, (lo, hi, lo_ok) in checks.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) \
                    or value > hi or value < lo or (value == lo and not lo_ok):
                bound = "[" if lo_ok else "("
                raise InputError(f"{where}.{name.rstrip('_')}: {value!r} is out of range; "
                                 f"allowed: {bound}{lo:g}, {hi:g}]")
        if self.youngs_modulus > 0 and self.mode != "rigid" and self.fracture > 0:
            raise InputError(f"{where}.fracture: {self.fracture!r} with youngs_modulus: tearing a physical solid is "
                             "not supported yet (cuts are); set fracture = 0 or youngs_modulus = 0")

    def flows(self) -> bool:
        """Its rest shape flows plastically (plastic, and not rigid)."""
        return plastic_flows(self.mode, self.plastic)

    def physical(self) -> bool:
        """A solid in physical units (youngs_modulus set, not rigid): elastic.py moves it."""
        return self.youngs_modulus > 0 and self.mode != "rigid"

    def yield_strain(self) -> float:
        """c_yield: the given strain, or yield_stress / E when both are set."""
        if self.physical() and self.yield_stress > 0:
            return self.yield_stress / self.youngs_modulus
        return self.yield_

    @classmethod
    def preset(cls, name: str, **overrides) -> "Material":
        """A named starting point (PRESETS), with any field overridden."""
        if name not in PRESETS:
            raise InputError(f"material.preset: unknown preset {name!r}; allowed: {', '.join(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    def step_factors(self, h: float) -> tuple[float, float, float]:
        """(pull, damp, drag) per substep of length h.

        pull: the fraction of the way to the goal. alpha is that fraction at
        REFERENCE_SUBSTEP h0. It stands for the angular frequency w of a mode that
        lies wholly outside the goal space, w h0 = 2 asin(sqrt(alpha) / 2): the
        update v += pull (g - x) / h, x += h v (symplectic Euler) oscillates at
        exactly w when pull = 4 sin^2(w h / 2). So a substep of any length h pulls
        4 sin^2(w h / 2), capped at 1 (a full projection; reached at w h = pi/3):
        the same wobble period at any substep count and frame rate, where the
        compliant form k h^2 / (1 + k h^2) was 30 % slower at h0 than at h0 / 4.
        damp, drag: 1 - exp(-rate h), exact for any h."""
        if self.mode == "rigid" and self.solid_share() == 1.0:
            # A rigid body: positions and velocities projected on the piece's rigid motion.
            return 1.0, 1.0, float(-np.expm1(-self.drag * h))
        if self.physical():
            return 0.0, float(-np.expm1(-self.damping * h)), float(-np.expm1(-self.drag * h))
        return self.pull(h), float(-np.expm1(-self.damping * h)), float(-np.expm1(-self.drag * h))

    def frequency(self) -> float:
        """Angular frequency (rad/s) of a mode wholly outside the goal space."""
        return 2.0 * math.asin(math.sqrt(self.alpha) / 2.0) / REFERENCE_SUBSTEP

    def pull(self, h: float) -> float:
        """Fraction of the way to the goal per substep of length h (see step_factors)."""
        half_angle = 0.5 * self.frequency() * h
        if half_angle >= math.pi / 6.0:
            return 1.0
        return min(1.0, 4.0 * math.sin(half_angle) ** 2)

    def moments_mode(self) -> str:
        """How the disk moments enter A_pq: "cluster", "splat" or "off" (True/False: cluster/off)."""
        if isinstance(self.moments, bool):
            return "cluster" if self.moments else "off"
        return self.moments

    def solid_share(self) -> float:
        """Share of the whole-piece goal; by default all of it in rigid mode (a rigid body)."""
        if self.physical():
            return 0.0  # the elastic solve holds the solid together (drawn frames from the clusters)
        if self.solid is None:
            return 1.0 if self.mode == "rigid" else DEFAULT_SOLID
        return float(self.solid)


# Named materials users can start from (README: sag and recovery measured for each).
PRESETS = {
    # Restitution 0: the bounce comes from the elasticity (a per-splat restitution adds energy at fine substeps).
    "rubber": dict(mode="linear", alpha=0.5, beta=0.3, solid=0.5, damping=5.0, restitution=0.0),
    "soft_tissue": dict(mode="quadratic", alpha=0.3, beta=0.6, solid=0.4, damping=30.0, restitution=0.1,
                        friction=0.8),
    "clay": dict(mode="linear", alpha=0.5, beta=0.5, solid=0.5, damping=40.0, plastic=True, yield_=0.02,
                 creep=10.0, max_plastic=0.8, restitution=0.0, friction=0.8),
    "rigid": dict(mode="rigid", damping=0.0, restitution=0.3),
    # Physical materials (youngs_modulus in Pa, density in kg/m3; README "Held objects"). Typical
    # values, not one sample's: silicone rubber (Sylgard 184 type) E 1-3 MPa, 1030-1100 kg/m3;
    # liver 3-10 kPa (transient elastography of healthy livers, about 5 kPa; ex vivo
    # indentation), 1060 kg/m3; plasticine E about 1-3 MPa with a yield stress of tens of kPa,
    # 1500-1800 kg/m3.
    "silicone": dict(mode="linear", youngs_modulus=1.0e6, density=1100.0, damping=5.0, restitution=0.0),
    "liver": dict(mode="quadratic", youngs_modulus=5.0e3, density=1060.0, damping=10.0, restitution=0.0,
                  friction=0.8),
    "plasticine": dict(mode="linear", youngs_modulus=2.0e6, density=1700.0, damping=40.0, plastic=True,
                       yield_stress=4.0e4, creep=10.0, max_plastic=0.8, restitution=0.0, friction=0.8),
}


@dataclasses.dataclass
class Body:
    """One object: its splats (already placed in the world), clusters and material."""
    splats: Splats
    clustering: Clustering
    material: Material = dataclasses.field(default_factory=Material)
    primitive: str = "splats"              # splats | points (classical shape matching)
    name: str = "object"
    color: tuple = (0.85, 0.45, 0.40)
    interior_color: tuple = (0.75, 0.15, 0.15)
    pinned: np.ndarray | None = None       # (N,) bool
    velocity: tuple = (0.0, 0.0, 0.0)      # initial velocity
    area: float = 0.0                      # surface area, for masses
    open_surface: bool = False             # an open mesh: its back faces show the interior colour
    overlap: float = 2.0                   # cluster overlap (the elastic clusters use it too)
    interior_pinned: np.ndarray | None = None  # (M,) bool: interior samples held with the pins (physical materials)
    interior_mass: float = 0.0             # mass of one interior sample (solid_masses)
    gaussians: object | None = None        # captures.GaussianRest of a Gaussian-splat capture (None: sampled)
    look: str = "surface"                  # captured: drawn as Gaussians; surface: opaque surface splatting
    mesh: object = None                    # the source trimesh, placed as the splats are (skinning.py); None: none

    @classmethod
    def from_splats(cls, splats: Splats, clusters: int, *, overlap: float = 2.0, seed: int = 0,
                    area: float | None = None, **kw) -> "Body":
        """Cluster `splats` into K clusters and wrap them as a body."""
        clustering = cluster_splats(splats.positions, clusters, overlap=overlap, seed=seed,
                                    components=splats.components)
        splats.cluster_ids = clustering.assignment
        if area is None:
            area = float(np.pi * np.sum(splats.radii.astype(np.float64) ** 2) / 2.0)
        return cls(splats, clustering, area=area, overlap=overlap, **kw)

    @classmethod
    def from_arrays(cls, positions, normals=None, radii=None, offsets=None, members=None, *,
                    clusters: int | None = None, **kw) -> "Body":
        """A body from numpy arrays: positions (N,3), normals (N,3), radii (N,), and
        either CSR memberships (offsets (K+1,), members (M,)) or a cluster count."""
        positions = np.asarray(positions, np.float64)
        n = len(positions)
        normals = np.tile([0.0, 1.0, 0.0], (n, 1)) if normals is None else normals
        radii = np.zeros(n) if radii is None else radii
        splats = Splats.from_arrays(positions, normals, radii)
        if offsets is None:
            return cls.from_splats(splats, clusters or max(1, n // 50), **kw)
        offsets, members = np.asarray(offsets, np.int64), np.asarray(members, np.int32)
        if offsets[0] != 0 or offsets[-1] != len(members) or np.any(np.diff(offsets) < 0):
            raise InputError("memberships: offsets must start at 0, rise, and end at len(members)")
        if len(members) and (members.min() < 0 or members.max() >= n):
            raise InputError(f"memberships: member indices must lie in [0, {n})")
        if np.any(np.bincount(members, minlength=n) == 0):
            raise InputError("memberships: every splat must belong to at least one cluster")
        cluster_of = np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))
        centres = np.stack([np.bincount(cluster_of, positions[members, d], len(offsets) - 1)
                            for d in range(3)], 1) / np.maximum(np.diff(offsets), 1)[:, None]
        own = np.zeros(n, np.int32)
        own[members[::-1]] = cluster_of[::-1]
        clustering = Clustering(centres, own, offsets, members, float("nan"), 0)
        area = kw.pop("area", float(n))
        return cls(splats, clustering, area=area, **kw)


def solid_masses(body: "Body") -> np.ndarray:
    """Masses of a physical body's splats (returned) and of each interior sample
    (set on the body): a closed surface weighs density x enclosed volume, the
    interior samples a grid cell each (at most 90 %), the splats the rest by disk
    area; an open one density x area x shell thickness (default 2 splat spacings)."""
    mat, splats = body.material, body.splats
    share = splats.radii.astype(np.float64) ** 2
    share = share / share.sum() if share.sum() > 0 else np.full(len(splats), 1.0 / len(splats))
    n_in = 0 if splats.interior is None else len(splats.interior)
    if splats.volume > 0:
        total = mat.density * splats.volume
        inner = min(n_in * mat.density * splats.interior_spacing ** 3, 0.9 * total) if n_in else 0.0
        body.interior_mass = inner / n_in if n_in else 0.0
        return (total - inner) * share
    thickness = mat.shell_thickness or 2.0 * (splats.spacing or np.sqrt(max(body.area, 1e-12) / len(splats)))
    body.interior_mass = 0.0
    return mat.density * max(body.area, 1e-12) * thickness * share


def stable_inverse(m: np.ndarray, rel_tol: float = 1e-7) -> np.ndarray:
    """Inverse of symmetric positive semi-definite matrices (..., d, d); the
    pseudo-inverse where an eigenvalue is below rel_tol of the largest."""
    w, v = np.linalg.eigh(m)
    cutoff = rel_tol * np.maximum(w[..., -1:], 1e-300)
    inv_w = np.where(w > cutoff, 1.0 / np.where(w > cutoff, w, 1.0), 0.0)
    return np.einsum("...ij,...j,...kj->...ik", v, inv_w, v)


def quadratic_terms(q: np.ndarray) -> np.ndarray:
    """[qx^2, qy^2, qz^2, qx qy, qy qz, qz qx] for (..., 3)."""
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    return np.stack([x * x, y * y, z * z, x * y, y * z, z * x], axis=-1)


def group_sums(group: np.ndarray, values: np.ndarray, groups: int) -> np.ndarray:
    """Sums of `values` (m, ...) by `group` (m,) into (groups, ...): np.add.at's result
    (the same additions in the same order), by one np.bincount per entry: 2-5x faster."""
    shape = (groups,) + values.shape[1:]
    if len(values) == 0:
        return np.zeros(shape)
    flat = values.reshape(len(values), -1)
    return np.stack([np.bincount(group, flat[:, j], minlength=groups) for j in range(flat.shape[1])], 1).reshape(shape)


def cluster_rest_data(rest_pos, mass, moment, mem_splat, mem_cluster, k, *, moments_on, centred):
    """Rest quantities of every cluster from its (weighted) memberships, float64.

    Membership weights are 1 / (number of clusters of the splat), so that cluster
    sums partition each splat's mass and the averaged goals conserve momentum.
    `moments_on` and `centred` are per-cluster bool arrays. Returns a dict of arrays.
    """
    n = len(rest_pos)
    count = np.bincount(mem_splat, minlength=n).astype(np.float64)
    weight = 1.0 / np.maximum(count[mem_splat], 1.0)
    wm = weight * mass[mem_splat]
    cmass = np.bincount(mem_cluster, wm, minlength=k)
    safe = np.maximum(cmass, 1e-300)
    cm = np.stack([np.bincount(mem_cluster, wm * rest_pos[mem_splat, d], k) for d in range(3)], 1) / safe[:, None]
    q = rest_pos[mem_splat] - cm[mem_cluster]
    quad = quadratic_terms(q)
    lift = np.concatenate([q, quad], axis=1)
    lift_sum = np.stack([np.bincount(mem_cluster, wm * lift[:, d], k) for d in range(9)], 1)
    mu = lift_sum[:, 3:] / safe[:, None] * centred[:, None]
    qt = np.concatenate([q, quad - mu[mem_cluster]], axis=1)
    aqq9 = group_sums(mem_cluster, wm[:, None, None] * qt[:, :, None] * qt[:, None, :], k)
    mom = group_sums(mem_cluster, weight[:, None, None] * moment[mem_splat], k)
    mom *= moments_on[:, None, None]
    aqq9[:, :3, :3] += mom
    aqq3 = aqq9[:, :3, :3]
    proxy = np.sqrt(np.bincount(mem_cluster, wm * np.einsum("md,md->m", q, q), k) / safe)
    return {"weight": weight, "mass_weight": wm, "mass": cmass, "cm": cm, "quad_mean": mu, "q": q, "lift_sum": lift_sum,
            "aqq_inv": stable_inverse(aqq3), "aqq9_inv": scale_free_inverse9(aqq9, proxy), "proxy_radius": proxy,
            "moment": mom}


def scale_free_inverse9(aqq9: np.ndarray, radius: np.ndarray, rel_tol: float = 1e-4) -> np.ndarray:
    """(pseudo-)inverse of the 9x9 quadratic A_qq, with its eigenvalue cut made on
    offsets in units of the cluster radius: the matrix mixes length^2 and length^4
    entries, so a cut on it as it stands would depend on the unit of length."""
    length = np.where(radius > 0, radius, 1.0)[:, None]
    d = np.concatenate([np.repeat(1.0 / length, 3, 1), np.repeat(1.0 / length ** 2, 6, 1)], axis=1)
    normalised = d[:, :, None] * aqq9 * d[:, None, :]
    return d[:, :, None] * stable_inverse(normalised, rel_tol=rel_tol) * d[:, None, :]


def piece_rest_data(rest_pos, mass, moment, piece_of, n_pieces):
    """Rest data of the top level of the hierarchy: one cluster per piece holding
    all of its splats at full mass (float64). Splats with piece -1 (in no cluster)
    are left out. Returns offsets q of every splat from its piece's centre, the
    piece masses, A_qq inverses and disk-moment sums."""
    live = piece_of >= 0
    p = np.where(live, piece_of, 0)
    m = np.where(live, mass, 0.0)
    pmass = np.bincount(p, m, n_pieces)
    safe = np.maximum(pmass, 1e-300)
    cm = np.stack([np.bincount(p, m * rest_pos[:, d], n_pieces) for d in range(3)], 1) / safe[:, None]
    q = np.where(live[:, None], rest_pos - cm[p], 0.0)
    aqq = group_sums(p, m[:, None, None] * q[:, :, None] * q[:, None, :], n_pieces)
    mom = group_sums(p, np.where(live[:, None, None], moment, 0.0), n_pieces)
    aqq += mom
    radius = np.sqrt(np.trace(aqq - mom, axis1=1, axis2=2) / safe)
    return {"q": q, "cm": cm, "mass": pmass, "aqq_inv": stable_inverse(aqq), "moment": mom, "radius": radius}


@ti.data_oriented
class Model:
    """All bodies of a simulation concatenated into flat Taichi fields.

    Splat i belongs to object `object_id[i]`; cluster c to `cluster_object[c]`.
    Immutable during simulation.
    """

    def __init__(self, bodies: list[Body]):
        runtime.ensure_init()
        if not bodies:
            raise InputError("scene: no objects to simulate")
        self.bodies = bodies
        for i, b in enumerate(bodies):
            b.material.validate(f"objects[{i}].material")
            if b.primitive not in PRIMITIVES:
                raise InputError(f"objects[{i}].primitive: unknown {b.primitive!r}; allowed: {', '.join(PRIMITIVES)}")
        sizes = [len(b.splats) for b in bodies]
        ks = [b.clustering.k for b in bodies]
        self.splat_start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.cluster_start = np.concatenate([[0], np.cumsum(ks)]).astype(np.int64)
        self.n, self.k, self.n_objects = int(self.splat_start[-1]), int(self.cluster_start[-1]), len(bodies)

        cat = lambda f: np.concatenate([f(b) for b in bodies]).astype(np.float64)  # noqa: E731
        self.host_rest_position = cat(lambda b: b.splats.positions)
        self.host_normal = cat(lambda b: b.splats.normals)
        self.host_tangent_u = cat(lambda b: b.splats.tangent_u)
        self.host_tangent_v = cat(lambda b: b.splats.tangent_v)
        self.host_radius = cat(lambda b: b.splats.radii)
        self.host_clip = cat(lambda b: b.splats.disk_clips())  # each disk's clip lines in its own (s, t)
        self.host_object = np.repeat(np.arange(self.n_objects), sizes).astype(np.int32)
        self.host_cluster_object = np.repeat(np.arange(self.n_objects), ks).astype(np.int32)
        self.host_mass = cat(lambda b: solid_masses(b) if b.material.physical()
                             else np.full(len(b.splats), b.material.density * max(b.area, 1e-12) / len(b.splats)))
        self.host_velocity = cat(lambda b: np.tile(np.asarray(b.velocity, np.float64), (len(b.splats), 1)))
        self.host_pinned = np.concatenate([np.zeros(len(b.splats), bool) if b.pinned is None
                                           else np.asarray(b.pinned, bool).reshape(len(b.splats))
                                           for b in bodies])
        self.host_color = cat(lambda b: b.splats.colors if b.splats.colors is not None
                              else np.tile(np.asarray(b.color, np.float64), (len(b.splats), 1)))
        self.host_moment = self._splat_moments()
        self.host_open_surface = np.repeat([bool(b.open_surface) for b in bodies], sizes)
        # Each splat's nearest splats of its own object and mesh part, which its
        # normal gradient is fitted to when drawn (Phong splatting, render.frames).
        parts = np.concatenate([np.zeros(len(b.splats), np.int64) if b.splats.components is None
                                else b.splats.components.astype(np.int64) for b in bodies])
        self.host_shading_neighbours = shading_neighbours(self.host_rest_position, self.host_object.astype(np.int64) * (1 << 32) + parts)
        self.object_moments = [MOMENTS[b.material.moments_mode()] if b.primitive == "splats" else 0 for b in bodies]
        self.splat_moments = any(m == MOMENTS["splat"] for m in self.object_moments)  # a splat frame every substep
        # The solver's kernels compile the quadratic fit only where some object uses it
        # (materials are fixed when the model is built): the rest compile in less time.
        self.any_quadratic = any(b.material.mode == "quadratic" for b in bodies)
        self.any_plastic = any(b.material.flows() for b in bodies)
        moments_on = np.array([m > 0 for m in self.object_moments], bool)[self.host_object]
        self.host_moment_used = self.host_moment * moments_on[:, None, None]
        # Initial memberships, sorted by cluster (global splat and cluster indices).
        mem_splat, mem_cluster = [], []
        for b, s0, c0 in zip(bodies, self.splat_start, self.cluster_start):
            cl = b.clustering
            mem_splat.append(cl.members.astype(np.int64) + s0)
            mem_cluster.append(np.repeat(np.arange(cl.k), np.diff(cl.offsets)) + c0)
        self.host_mem_splat = np.concatenate(mem_splat)
        self.host_mem_cluster = np.concatenate(mem_cluster)
        self.m = len(self.host_mem_splat)
        self.membership_capacity = self.m + self.n  # room for re-attaching orphans after cuts

        obj = self.host_cluster_object
        mats = [b.material for b in bodies]
        self.cluster_moments_on = np.array([self.object_moments[o] > 0 for o in obj], bool)
        self.cluster_centred = np.array([mats[o].centred_quadratic for o in obj])

        # Per-splat rest data.
        n = self.n
        self.rest_position = ti.Vector.field(3, ti.f32, n)
        self.rest_normal = ti.Vector.field(3, ti.f32, n)
        self.rest_tangent_u = ti.Vector.field(3, ti.f32, n)
        self.rest_tangent_v = ti.Vector.field(3, ti.f32, n)
        self.radius = ti.field(ti.f32, n)
        self.mass = ti.field(ti.f32, n)
        self.moment = ti.Matrix.field(3, 3, ti.f32, n)
        self.object_id = ti.field(ti.i32, n)
        self.color = ti.Vector.field(3, ti.f32, n)
        self.clip = ti.Matrix.field(CLIP_LINES, 3, ti.f32, n)  # lines (a, b, e): s a + t b <= e is drawn (geometry/clips.py)
        self.shading_neighbours = ti.Vector.field(self.host_shading_neighbours.shape[1], ti.i32, n)
        self.cluster_object = ti.field(ti.i32, self.k)
        # Per-object material.
        no = self.n_objects
        self.obj_mode = ti.field(ti.i32, no)
        self.obj_points = ti.field(ti.i32, no)
        self.obj_alpha = ti.field(ti.f32, no)
        self.obj_beta = ti.field(ti.f32, no)
        self.obj_damping = ti.field(ti.f32, no)
        self.obj_plastic = ti.field(ti.i32, no)
        self.obj_yield = ti.field(ti.f32, no)
        self.obj_creep = ti.field(ti.f32, no)
        self.obj_max_plastic = ti.field(ti.f32, no)
        self.obj_fracture = ti.field(ti.f32, no)
        self.obj_moments = ti.field(ti.i32, no)      # MOMENTS: 0 off, 1 cluster (R_c M_c), 2 splat (sum R_i J_i)
        self.obj_volume = ti.field(ti.i32, no)
        self.obj_friction = ti.field(ti.f32, no)
        self.obj_restitution = ti.field(ti.f32, no)
        self.obj_interior = ti.Vector.field(3, ti.f32, no)
        self.obj_solid = ti.field(ti.f32, no)        # share of the whole-piece goal
        self.obj_physical = ti.field(ti.i32, no)     # 1: moved by the elastic solve (elastic.py)
        # Per-substep factors of the current substep length (set_substep): pull to
        # the goal, deformation damping, drag.
        self.obj_pull = ti.field(ti.f32, no)
        self.obj_damp = ti.field(ti.f32, no)
        self.obj_drag = ti.field(ti.f32, no)
        self.substep_length = None
        self._upload()

    def _splat_moments(self) -> np.ndarray:
        """m_i R_i^0 diag(r^2/4, r^2/4, t^2/12) R_i^0T: a disk's second moment."""
        thick = np.concatenate([np.full(len(b.splats), b.material.thickness or b.splats.spacing or 0.0)
                                for b in self.bodies])
        r2 = self.host_radius ** 2 / 4.0
        t2 = thick ** 2 / 12.0
        outer = lambda a: a[:, :, None] * a[:, None, :]  # noqa: E731
        return self.host_mass[:, None, None] * (r2[:, None, None] * (outer(self.host_tangent_u) + outer(self.host_tangent_v))
                                                + t2[:, None, None] * outer(self.host_normal))

    def switch_mode(self, obj: int, mode: str, plastic: bool) -> None:
        """Change object `obj`'s mode and plasticity in place (the benchmarks time every
        mode on one build). The kernels hold the quadratic fit and the plastic flow only
        if the model was built with them (any_quadratic, any_plastic): asking for more
        than was built is refused instead of silently running without it."""
        if (mode == "quadratic" and not self.any_quadratic) or (plastic_flows(mode, plastic) and not self.any_plastic):
            raise InputError(f"objects[{obj}]: the model was built without {mode}{' + plastic' if plastic else ''} "
                             "objects, so its kernels cannot run them: build it with such an object")
        self.obj_mode[obj] = MODES[mode]
        self.obj_plastic[obj] = int(plastic_flows(mode, plastic))

    def _upload(self) -> None:
        """Rest data and materials into their fields, in one kernel (field_io.load_fields);
        again after a material changed (bench.peer)."""
        mats = [b.material for b in self.bodies]
        load_fields([
            (self.rest_position, self.host_rest_position), (self.rest_normal, self.host_normal),
            (self.rest_tangent_u, self.host_tangent_u), (self.rest_tangent_v, self.host_tangent_v),
            (self.radius, self.host_radius), (self.mass, self.host_mass), (self.moment, self.host_moment),
            (self.object_id, self.host_object), (self.color, self.host_color), (self.clip, self.host_clip),
            (self.shading_neighbours, self.host_shading_neighbours), (self.cluster_object, self.host_cluster_object),
            (self.obj_mode, [MODES[m.mode] for m in mats]),
            (self.obj_points, [PRIMITIVES[b.primitive] for b in self.bodies]),
            (self.obj_plastic, [int(m.flows()) for m in mats]),
            (self.obj_moments, self.object_moments),
            (self.obj_volume, [int(m.volume_preserve) for m in mats]),
            (self.obj_physical, [int(m.physical()) for m in mats]),
            (self.obj_alpha, [m.alpha for m in mats]), (self.obj_beta, [m.beta for m in mats]),
            (self.obj_damping, [m.damping for m in mats]),
            (self.obj_yield, [m.yield_strain() for m in mats]),
            (self.obj_creep, [m.creep for m in mats]),
            (self.obj_max_plastic, [m.max_plastic for m in mats]),
            (self.obj_fracture, [m.fracture for m in mats]),
            (self.obj_friction, [m.friction for m in mats]),
            (self.obj_restitution, [m.restitution for m in mats]),
            (self.obj_interior, [b.interior_color for b in self.bodies]),
            (self.obj_solid, [m.solid_share() for m in mats])])

    def set_substep(self, h: float) -> None:
        """Per-substep stiffness and damping factors for substeps of length h."""
        if h != self.substep_length:
            factors = np.array([b.material.step_factors(h) for b in self.bodies], np.float32)
            self._load_substep_factors(factors)
            self.substep_length = h

    @ti.kernel
    def _load_substep_factors(self, factors: ti.types.ndarray(dtype=ti.f32, ndim=2)):
        for o in range(self.n_objects):
            self.obj_pull[o], self.obj_damp[o], self.obj_drag[o] = factors[o, 0], factors[o, 1], factors[o, 2]

    def rest_data(self, mem_splat: np.ndarray, mem_cluster: np.ndarray) -> dict:
        return cluster_rest_data(self.host_rest_position, self.host_mass, self.host_moment, mem_splat, mem_cluster,
                                 self.k, moments_on=self.cluster_moments_on, centred=self.cluster_centred)

    def piece_rest(self, rest_pos: np.ndarray, piece_of: np.ndarray, n_pieces: int) -> dict:
        return piece_rest_data(rest_pos, self.host_mass, self.host_moment_used, piece_of, n_pieces)

    def field_bytes(self) -> dict[str, int]:
        """Bytes of every Taichi field the model owns."""
        return _field_bytes(self)


def _field_bytes(obj) -> dict[str, int]:
    out = {}
    for name, value in vars(obj).items():
        if type(value).__name__ == "StructField":  # every member, as a field of its own
            for key in value.keys:
                out[f"{name}.{key}"] = _one_field_bytes(value.get_member_field(key))
        elif isinstance(value, (ti.Field, ti.MatrixField)) or type(value).__name__ in ("ScalarField", "MatrixField"):
            out[name] = _one_field_bytes(value)
    return out


def _one_field_bytes(field) -> int:
    shape = field.shape
    count = int(np.prod(shape)) if shape else 1
    n_el = getattr(field, "n", 1) * getattr(field, "m", 1)
    return count * n_el * 4  # every field here is 32-bit
