"""Scene files (TOML): validation with errors naming file, key path, value and
what is allowed; building the simulation, camera and render settings.

Every key, its type and its default is in SCHEMA below: the one place where
defaults are documented (the README's scene reference is generated from it by
`taichi-splat scenes --reference`).
"""
import dataclasses
import functools
import math
import tomllib
from pathlib import Path

import numpy as np

from .errors import InputError

PACKAGE_SCENES = Path(__file__).resolve().parent / "scenes"  # (the top-level scenes/ links here)


# --------------------------------------------------------------------------- schema
@dataclasses.dataclass(frozen=True)
class Key:
    kind: str                 # float, int, bool, str, str/bool (a choice or true/false), vec3, size2, color, keyframes, table, tables, indices
    default: object = None
    help: str = ""
    lo: float | None = None
    hi: float | None = None
    choices: tuple = ()
    schema: dict | None = None  # for table / tables
    required: bool = False


def _material_schema() -> dict:
    """Material keys: defaults are those of the preset named by `preset` (or of
    Material, the default elastic solid), so every default lives in model.py."""
    from .model import PRESETS, Material
    d = Material()
    help_ = {
        "mode": ("str", "shape matching mode", dict(choices=("rigid", "linear", "quadratic"))),
        "alpha": ("float", "stiffness: fraction of the way to the goal per 1/120 s substep (the same "
                  "material at any substep); 1 = as stiff as the step allows", dict(lo=1e-6, hi=1.0)),
        "beta": ("float", "deformable share of the goal (linear/quadratic)", dict(lo=0.0, hi=1.0)),
        "solid": ("float", "share of the goal from the whole piece, the top level of the cluster hierarchy "
                  "(keeps the object a solid; rigid mode: 1)", dict(lo=0.0, hi=1.0)),
        "damping": ("float", "decay rate of motion relative to the piece's rigid motion, 1/s", dict(lo=0.0, hi=1e4)),
        "drag": ("float", "decay rate of all motion (air drag), 1/s", dict(lo=0.0, hi=1e4)),
        "density": ("float", "with youngs_modulus: kg/m3, mass per unit volume (scene lengths are metres); "
                    "otherwise mass per unit area", dict(lo=1e-9, hi=1e9)),
        "youngs_modulus": ("float", "Young's modulus E in Pa: a solid in physical units (projective dynamics over "
                           "surface and interior samples); 0 = the alpha/beta/solid goal blending", dict(lo=0.0, hi=1e13)),
        "poisson_ratio": ("float", "Poisson's ratio nu (with youngs_modulus)", dict(lo=0.0, hi=0.49)),
        "interior": ("float", "interior samples per surface splat (with youngs_modulus; closed meshes; 0 = a shell)",
                     dict(lo=0.0, hi=8.0)),
        "shell_thickness": ("float", "open surfaces with youngs_modulus: mass = density x area x this, metres; "
                            "0 = 2 splat spacings", dict(lo=0.0, hi=1e6)),
        "yield_stress": ("float", "plastic with youngs_modulus: yield stress in Pa (c_yield = yield_stress / E); "
                         "0 = use yield", dict(lo=0.0, hi=1e13)),
        "plastic": ("bool", "plastic flow (Mueller 2005 sec. 4.4, and of the piece's rest shape)", {}),
        "yield": ("float", "c_yield: strain (clusters) or offset / piece radius (pieces) where flow starts",
                  dict(lo=0.0, hi=1e3)),
        "creep": ("float", "c_creep, 1/s", dict(lo=0.0, hi=1e6)),
        "max_plastic": ("float", "c_max", dict(lo=0.0, hi=1e3)),
        "fracture": ("float", "eps_frac; 0 disables fracture", dict(lo=0.0, hi=1e6)),
        "moments": ("str/bool", "disk second moments in A_pq/A_qq (splats): cluster = R_c M_c (cluster rotation "
                    "times its rest moment sum), splat = each splat's moment turned by its own frame (the older "
                    "variant, a rotation per splat per substep), off; true = cluster, false = off",
                    dict(choices=("cluster", "splat", "off"))),
        "thickness": ("float", "shell thickness for the moments; 0 = splat spacing", dict(lo=0.0, hi=1e6)),
        "centred_quadratic": ("bool", "centre the quadratic terms (conserves momentum)", {}),
        "volume_preserve": ("bool", "divide A by cbrt(det A)", {}),
        "friction": ("float", "Coulomb friction coefficient", dict(lo=0.0, hi=10.0)),
        "restitution": ("float", "normal restitution", dict(lo=0.0, hi=1.0)),
    }
    out = {"preset": Key("str", None, "start from a named material (then the keys below override it)",
                         choices=tuple(PRESETS))}
    for name, (kind, text, extra) in help_.items():
        value = getattr(d, "yield_" if name == "yield" else name)
        out[name] = Key(kind, None, f"{text}; default {value!r}", **extra)
    return out


MATERIAL = _material_schema()

PIN = {
    "below": Key("float", None, "pin splats whose height (y) is below this, in world units"),
    "above": Key("float", None, "pin splats whose height (y) is above this"),
    "box_min": Key("vec3", None, "pin splats inside the box [box_min, box_max]"),
    "box_max": Key("vec3", None, "see box_min"),
    "indices": Key("indices", None, "pin these splat indices (of this object)"),
}

OBJECT = {
    "name": Key("str", "object", "label"),
    "shape": Key("str", None, "procedural shape", choices=("sphere", "box", "torus", "capsule", "blob")),
    "mesh": Key("str", None, "mesh file, relative to the scene file (any format trimesh reads)"),
    "size": Key("float", None, "a shape's radius / half extent (default 0.5); a mesh is scaled so that its "
                "largest half extent is this (default: the file's own units)", 1e-6, 1e6),
    "recentre": Key("bool", True, "move a mesh's bounding-box centre to the origin (then position places it)"),
    "above_ground": Key("float", None, "move the object up or down so its lowest point is this high above the "
                        "ground (0: resting on it); unset, an unpinned object placed partly under the ground "
                        "is lifted to rest on it", 0.0, 1e6),
    "position": Key("vec3", (0.0, 0.0, 0.0), "translation"),
    "rotation": Key("vec3", (0.0, 0.0, 0.0), "rotation, XYZ Euler angles in degrees"),
    "scale": Key("float", 1.0, "uniform scale of a mesh", 1e-9, 1e9),
    "count": Key("int", 3000, "target splat count (ignored when spacing is set)", 8, 4_000_000),
    "spacing": Key("float", None, "target splat spacing, world units", 1e-7, 1e6),
    "coverage": Key("float", 0.999, "covered fraction the radii must reach", 0.5, 1.0),
    "clusters": Key("int", None, "K; default: splats / splats_per_cluster", 1, 1_000_000),
    "splats_per_cluster": Key("int", 80, "cluster size when clusters is not set", 4, 1_000_000),
    "overlap": Key("float", 2.0, "join clusters within (1 + overlap) * own distance", 0.0, 100.0),
    "primitive": Key("str", "splats", "splats, or points (classical shape matching)", choices=("splats", "points")),
    "color": Key("color", (0.85, 0.45, 0.40), "surface colour, RGB in [0, 1]"),
    "interior_color": Key("color", (0.70, 0.12, 0.12), "colour of the inside, seen through cuts, tears and open meshes"),
    "velocity": Key("vec3", (0.0, 0.0, 0.0), "initial velocity"),
    "seed": Key("int", None, "sampling/clustering seed (default: scene seed)", 0, 2**31 - 1),
    "repeat": Key("int", 1, "number of copies (a pile)", 1, 1000),
    "repeat_offset": Key("vec3", (0.0, 1.0, 0.0), "offset between copies"),
    "repeat_jitter": Key("float", 0.0, "seeded random horizontal offset per copy", 0.0, 1e6),
    "material": Key("table", {}, "material", schema=MATERIAL),
    "pin": Key("table", {}, "pinned splats", schema=PIN),
}

SCENE = {
    "name": Key("str", "scene", "title"),
    "description": Key("str", "", "one line shown by `taichi-splat scenes`"),
    "seed": Key("int", 0, "seed for sampling and clustering", 0, 2**31 - 1),
    "substeps": Key("int", 4, "solver substeps per frame (the least: stiff physical materials raise it, "
                    "see auto_substeps)", 1, 1000),
    "auto_substeps": Key("bool", True, "raise substeps for a stiff physical material until it vibrates at "
                         "its own frequency (with a warning naming the number)"),
    "gravity": Key("vec3", (0.0, -9.81, 0.0), "gravity"),
    "arch": Key("str", None, "Taichi arch (default: the one already initialised, else TAICHI_SPLAT_ARCH, else cpu)",
                choices=("cpu", "cuda", "vulkan", "gpu")),
    "orphans": Key("str", "reattach", "splats cut from every cluster", choices=("reattach", "drop", "free")),
    "on_divergence": Key("str", "stop", "NaN/inf or speed above max_speed: stop with a message, or reset "
                         "that object", choices=("stop", "reset")),
    "max_speed": Key("float", 1000.0, "speed limit of the health guard, world units/s", 1e-6, 1e30),
}

RENDER = {
    "resolution": Key("size2", (640, 480), "image width, height (pixels)"),
    "fps": Key("float", 30.0, "frames per second (the simulation frame time is 1/fps)", 1.0, 1000.0),
    "duration": Key("float", 3.0, "seconds of simulated time", 0.0, 3600.0),
    "supersample": Key("int", 1, "supersampling factor per axis", 1, 4),
    "output": Key("str", "renders/{name}.mp4", "MP4 path, relative to the working directory"),
    "background": Key("color", (0.92, 0.94, 0.97), "background colour"),
    "checker_floor": Key("bool", True, "draw a checker floor at the ground height"),
    "draw_tools": Key("bool", True, "draw the probes, grab handles, blades and obstacles (boxes, spheres, "
                      "planes) in steel grey; false hides them (the objects still feel them)"),
}

CAMERA = {
    "position": Key("vec3", None, "eye (default: framed on the objects)"),
    "target": Key("vec3", None, "look-at point (default: objects' centre)"),
    "up": Key("vec3", (0.0, 1.0, 0.0), "up vector"),
    "fov": Key("float", 40.0, "vertical field of view, degrees", 1.0, 170.0),
}

PLANE = {"point": Key("vec3", (0.0, 0.0, 0.0), "a point on the plane"),
         "normal": Key("vec3", (0.0, 1.0, 0.0), "plane normal (the free side)")}
SPHERE = {"centre": Key("vec3", required=True, help="centre"),
          "radius": Key("float", required=True, help="radius", lo=1e-9, hi=1e6)}
BOX = {"centre": Key("vec3", required=True, help="centre"),
       "half_extents": Key("vec3", required=True, help="half sizes along x, y, z")}
ENVIRONMENT = {
    "ground": Key("float", 0.0, "ground plane height; set ground_enabled = false for none"),
    "ground_enabled": Key("bool", True, "collide with the ground plane"),
    "piece_collisions": Key("bool", True, "pieces/objects collide through cluster-sphere proxies"),
    "planes": Key("tables", [], "static planes", schema=PLANE),
    "spheres": Key("tables", [], "static spheres", schema=SPHERE),
    "boxes": Key("tables", [], "static axis-aligned boxes", schema=BOX),
}

PROBE = {"radius": Key("float", required=True, help="probe sphere radius", lo=1e-9, hi=1e6),
         "keyframes": Key("keyframes", required=True, help="[[t, x, y, z], ...] positions over time")}
GRABBER = {"point": Key("vec3", required=True, help="grab centre at start"),
           "radius": Key("float", required=True, help="splats within this radius are grabbed: they follow the handle, their offsets turning as the material around them turns (a ball joint, not a clamp)", lo=1e-9, hi=1e6),
           "start": Key("float", 0.0, "grab time", 0.0, 1e6),
           "end": Key("float", 1e9, "release time", 0.0, 1e9),
           "keyframes": Key("keyframes", required=True, help="[[t, x, y, z], ...] handle positions")}
CUT = {"time": Key("float", 0.0, "when the cut happens (a blade: starts), seconds", 0.0, 1e6),
       "point": Key("vec3", required=True, help="a point on the cut plane; for a blade, one end of its edge"),
       "normal": Key("vec3", None, "plane normal (a plane or disk cut)"),
       "radius": Key("float", 0.0, "disk radius around point; 0 = the whole plane", 0.0, 1e6),
       "blade_end": Key("vec3", None, "other end of a blade's edge (a blade cut, with sweep)"),
       "sweep": Key("vec3", None, "how far the blade's edge moves; it cuts the surface it sweeps"),
       "duration": Key("float", 0.0, "seconds the blade's sweep takes; 0 = at once", 0.0, 1e6)}
TOOLS = {"probes": Key("tables", [], "kinematic sphere probes", schema=PROBE),
         "grabbers": Key("tables", [], "scripted grabbers", schema=GRABBER),
         "cuts": Key("tables", [], "timed cuts", schema=CUT)}

SCHEMA = {
    "scene": Key("table", {}, "global settings", schema=SCENE),
    "render": Key("table", {}, "render settings", schema=RENDER),
    "camera": Key("table", {}, "camera", schema=CAMERA),
    "environment": Key("table", {}, "ground and obstacles", schema=ENVIRONMENT),
    "tools": Key("table", {}, "probes, grabbers, cuts", schema=TOOLS),
    "objects": Key("tables", [], "the objects", schema=OBJECT, required=True),
}

MAX_TOTAL_SPLATS = 4_000_000
DEFAULT_SHAPE_SIZE = 0.5


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_value(key: Key, value, where: str, src: str):
    def bad(allowed: str):
        raise InputError(f"{src}: {where} = {value!r} is invalid; allowed: {allowed}")

    kind = key.kind
    if kind == "float":
        if not _is_number(value) or not math.isfinite(value):
            bad("a finite number")
        value = float(value)
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            bad("an integer")
    elif kind == "bool":
        if not isinstance(value, bool):
            bad("true or false")
    elif kind == "str":
        if not isinstance(value, str):
            bad("a string")
        if key.choices and value not in key.choices:
            bad(", ".join(key.choices))
        return value
    elif kind == "str/bool":  # one of the choices, or true / false
        if isinstance(value, bool):
            return value
        if not isinstance(value, str) or value not in key.choices:
            bad(", ".join(key.choices) + ", true, false")
        return value
    elif kind in ("vec3", "color"):
        if not (isinstance(value, list) and len(value) == 3 and all(_is_number(x) and math.isfinite(x) for x in value)):
            bad("a list of 3 finite numbers")
        value = tuple(float(x) for x in value)
        if kind == "color" and not all(0.0 <= x <= 1.0 for x in value):
            bad("3 numbers in [0, 1]")
        return value
    elif kind == "size2":
        if not (isinstance(value, list) and len(value) == 2 and all(isinstance(x, int) and not isinstance(x, bool)
                                                                    for x in value)):
            bad("[width, height] as two integers")
        if not all(16 <= x <= 8192 for x in value):
            bad("width and height in [16, 8192]")
        return tuple(value)
    elif kind == "keyframes":
        ok = isinstance(value, list) and len(value) >= 1 and all(
            isinstance(k, list) and len(k) == 4 and all(_is_number(x) and math.isfinite(x) for x in k) for k in value)
        if not ok:
            bad("a non-empty list of [t, x, y, z] lists of finite numbers")
        times = [k[0] for k in value]
        if any(b < a for a, b in zip(times, times[1:])):
            bad("keyframes sorted by time")
        return [(float(k[0]), tuple(float(x) for x in k[1:])) for k in value]
    elif kind == "indices":
        if not (isinstance(value, list) and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0
                                                for x in value)):
            bad("a list of non-negative integers")
        return list(value)
    if key.choices and value not in key.choices:
        bad(", ".join(map(str, key.choices)))
    if key.lo is not None and value < key.lo or key.hi is not None and value > key.hi:
        bad(f"[{key.lo:g}, {key.hi:g}]")
    return value


def validate(data: dict, schema: dict, where: str, src: str) -> dict:
    """A dict with every key of `schema` (defaults filled in), or InputError."""
    if not isinstance(data, dict):
        raise InputError(f"{src}: {where or 'top level'} must be a table")
    out = {}
    for name in data:
        if name not in schema:
            path = f"{where}.{name}" if where else name
            raise InputError(f"{src}: unknown key {path!r}; allowed here: {', '.join(schema)}")
    for name, key in schema.items():
        path = f"{where}.{name}" if where else name
        if name not in data:
            if key.required:
                raise InputError(f"{src}: missing required key {path!r} ({key.help})")
            value = key.default
            if key.kind == "table":
                value = validate({}, key.schema, path, src)
            out[name] = value
            continue
        value = data[name]
        if key.kind == "table":
            out[name] = validate(value, key.schema, path, src)
        elif key.kind == "tables":
            if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
                raise InputError(f"{src}: {path} must be an array of tables ([[{path}]])")
            out[name] = [validate(v, key.schema, f"{path}[{i}]", src) for i, v in enumerate(value)]
        else:
            out[name] = _check_value(key, value, path, src)
    return out


def _resolved_material(mat: dict) -> dict:
    """The material table with every key filled in from its preset (or the default
    material); 'preset' kept for reference."""
    from .model import Material
    # Scene keys are Material's fields ('yield' is a Python keyword there: yield_).
    given = {("yield_" if key == "yield" else key): value for key, value in mat.items()
             if value is not None and key != "preset"}
    material = Material.preset(mat["preset"], **given) if mat.get("preset") else Material(**given)
    out = {("yield" if key == "yield_" else key): value for key, value in dataclasses.asdict(material).items()}
    out["preset"] = mat.get("preset")
    return out


def load_scene_dict(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such scene file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid TOML: {exc}") from None
    return parse_scene(data, str(path), base_dir=path.parent)


def parse_scene(data: dict, src: str = "<scene>", base_dir: Path | None = None) -> dict:
    scene = validate(data, SCHEMA, "", src)
    if not scene["objects"]:
        raise InputError(f"{src}: 'objects' is empty; add at least one [[objects]] table")
    for i, obj in enumerate(scene["objects"]):
        where = f"objects[{i}]"
        if (obj["shape"] is None) == (obj["mesh"] is None):
            raise InputError(f"{src}: {where} needs exactly one of 'shape' and 'mesh'")
        if obj["mesh"] is not None:
            mesh_path = Path(obj["mesh"])
            if not mesh_path.is_absolute() and base_dir is not None:
                mesh_path = base_dir / mesh_path
            obj["mesh"] = str(mesh_path)
        obj["material"] = _resolved_material(obj["material"])
        pin = obj["pin"]
        if (pin["box_min"] is None) != (pin["box_max"] is None):
            raise InputError(f"{src}: {where}.pin needs both box_min and box_max")
    from .contact import cut_problem
    for i, cut in enumerate(scene["tools"]["cuts"]):
        problem = cut_problem(cut["point"], cut["normal"], cut["radius"], cut["blade_end"], cut["sweep"],
                              cut["duration"])
        if problem:
            raise InputError(f"{src}: tools.cuts[{i}]: {problem}")
    total = sum(o["count"] * o["repeat"] for o in scene["objects"] if o["spacing"] is None)
    if total > MAX_TOTAL_SPLATS:
        raise InputError(f"{src}: the objects ask for {total} splats in all, above the limit of {MAX_TOTAL_SPLATS}")
    scene["source"] = src
    return scene


# --------------------------------------------------------------------------- building
@dataclasses.dataclass
class BuiltScene:
    config: dict
    sim: object
    camera: object
    frames: int
    fps: float
    resolution: tuple
    output: str
    bounds: tuple
    has_points: bool


def euler_matrix(degrees) -> np.ndarray:
    import trimesh
    rx, ry, rz = np.radians(degrees)
    return trimesh.transformations.euler_matrix(rx, ry, rz, "sxyz")


@functools.lru_cache(maxsize=32)
def _sampled(source: str, size: float | None, scale: float, count: int | None, spacing: float | None,
             coverage: float, seed: int, recentre: bool = True, interior: float = 0.0):
    """Splats of a shape or mesh, in its own frame (cached: copies share samples)."""
    from . import geometry
    is_shape = source in geometry.SHAPES
    mesh, label = geometry.load_mesh(source, size=size if is_shape and size else DEFAULT_SHAPE_SIZE, seed=seed)
    if not is_shape and (recentre or size):
        mesh = mesh.copy()
        if recentre:
            mesh.apply_translation(-mesh.bounds.mean(axis=0))
        if size:
            mesh.apply_scale(size / (0.5 * float(np.max(mesh.extents))))
    if scale != 1.0:
        mesh = mesh.copy()
        mesh.apply_scale(scale)
    splats = geometry.sample_splats(mesh, count=None if spacing else count, spacing=spacing,
                                    coverage=coverage, seed=seed, label=label)
    splats = geometry.with_interior(splats, mesh, interior, seed)
    return splats, float(mesh.area), not mesh.is_watertight, mesh


def build_bodies(config: dict):
    from .model import Body, Material
    bodies = []
    seed0 = config["scene"]["seed"]
    for i, obj in enumerate(config["objects"]):
        seed = seed0 if obj["seed"] is None else obj["seed"]
        source = obj["shape"] or obj["mesh"]
        mat = dict(obj["material"])
        preset = mat.pop("preset")
        material = Material(**{("yield_" if key == "yield" else key): value for key, value in mat.items()})
        try:
            splats, area, open_surface, mesh = _sampled(source, obj["size"], obj["scale"], obj["count"], obj["spacing"],
                                    obj["coverage"], seed, obj["recentre"],
                                    material.interior if material.physical() else 0.0)
        except InputError as exc:  # name the scene file and the object too
            raise InputError(f"{config['source']}: objects[{i}]: {exc}") from None
        k = obj["clusters"] or int(np.clip(round(len(splats) / obj["splats_per_cluster"]), 1, max(1, len(splats) // 4)))
        if k > len(splats):
            raise InputError(f"{config['source']}: objects[{i}].clusters = {k} exceeds the splat count {len(splats)}")
        rng = np.random.default_rng(seed + 7919 * i)
        clustering_cache = None
        for copy in range(obj["repeat"]):
            offset = np.asarray(obj["repeat_offset"]) * copy
            if obj["repeat_jitter"] > 0:
                offset = offset + np.array([rng.uniform(-1, 1), 0.0, rng.uniform(-1, 1)]) * obj["repeat_jitter"]
            transform = euler_matrix(obj["rotation"])
            transform[:3, 3] = np.asarray(obj["position"]) + offset
            placed = splats.transformed(transform)
            ground, lowest = config["environment"]["ground"], float(placed.positions[:, 1].min())
            if obj["above_ground"] is not None:
                transform = _translation([0.0, ground + obj["above_ground"] - lowest, 0.0]) @ transform
            elif config["environment"]["ground_enabled"] and lowest < ground and not _has_pins(obj["pin"]):
                # Placed partly under the ground (e.g. a recentred mesh at the default
                # position): the ground would fling it into the air; rest it on the ground.
                transform = _translation([0.0, ground - lowest, 0.0]) @ transform
            placed = splats.transformed(transform)
            placed.colors = np.tile(np.asarray(obj["color"], np.float32), (len(placed), 1))
            if clustering_cache is None:
                body = Body.from_splats(placed, k, overlap=obj["overlap"], seed=seed, area=area)
                clustering_cache = body.clustering
            else:  # copies are congruent: reuse the clustering
                body = Body(placed, clustering_cache, area=area, overlap=obj["overlap"])
                placed.cluster_ids = clustering_cache.assignment
            body.material = material
            body.primitive = obj["primitive"]
            body.name = obj["name"] if obj["repeat"] == 1 else f"{obj['name']}[{copy}]"
            body.color, body.interior_color = obj["color"], obj["interior_color"]
            body.velocity = obj["velocity"]
            body.open_surface = open_surface
            body.mesh = mesh.copy().apply_transform(transform)  # placed as its splats are (skinning.py)
            body.pinned = _pinned(obj["pin"], placed.positions, config["source"], f"objects[{i}].pin")
            if placed.interior is not None and len(placed.interior):  # a region pin holds the inside too
                body.interior_pinned = _pinned(dict(obj["pin"], indices=None), placed.interior, config["source"],
                                               f"objects[{i}].pin")
            bodies.append(body)
    return bodies


def _has_pins(pin: dict) -> bool:
    return any(value is not None for value in pin.values())


def _translation(offset) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = offset
    return out


def _pinned(pin: dict, x: np.ndarray, src: str, where: str):
    mask = np.zeros(len(x), bool)
    if pin["below"] is not None:
        mask |= x[:, 1] < pin["below"]
    if pin["above"] is not None:
        mask |= x[:, 1] > pin["above"]
    if pin["box_min"] is not None:
        mask |= np.all((x >= pin["box_min"]) & (x <= pin["box_max"]), axis=1)
    if pin["indices"]:
        idx = np.asarray(pin["indices"])
        if idx.max() >= len(x):
            raise InputError(f"{src}: {where}.indices has {idx.max()}, but the object has {len(x)} splats")
        mask[idx] = True
    return mask if mask.any() else None


def build_environment(config: dict):
    from .contact import Box, Cut, Environment, Grabber, Plane, Probe, Sphere
    env, tools = config["environment"], config["tools"]
    return Environment(
        ground=env["ground"] if env["ground_enabled"] else None,
        planes=[Plane(p["point"], p["normal"]) for p in env["planes"]],
        spheres=[Sphere(s["centre"], s["radius"]) for s in env["spheres"]],
        boxes=[Box(b["centre"], b["half_extents"]) for b in env["boxes"]],
        probes=[Probe(p["radius"], p["keyframes"]) for p in tools["probes"]],
        grabbers=[Grabber(g["point"], g["radius"], g["start"], g["end"], g["keyframes"]) for g in tools["grabbers"]],
        cuts=[Cut(c["time"], c["point"], c["normal"], c["radius"], c["blade_end"], c["sweep"], c["duration"])
              for c in tools["cuts"]],
        piece_collisions=env["piece_collisions"])


def build(config: dict, *, arch: str | None = None, resolution=None, frames: int | None = None):
    """Simulation, camera and render settings of a validated scene."""
    from . import runtime
    from .render import Camera
    from .solver import Simulation
    requested = arch or config["scene"]["arch"]
    runtime.init(requested) if requested else runtime.ensure_init()
    render = config["render"]
    bodies = build_bodies(config)
    env = build_environment(config)
    sc = config["scene"]
    sim = Simulation(bodies, env, dt=1.0 / render["fps"], substeps=sc["substeps"], gravity=sc["gravity"],
                     orphans=sc["orphans"], seed=sc["seed"], auto_substeps=sc["auto_substeps"])
    x = sim.model.host_rest_position
    lo, hi = x.min(0), x.max(0)
    res = tuple(resolution or render["resolution"])
    cam_cfg = config["camera"]
    frame_lo, frame_hi = motion_bounds(config, sim.model)
    camera = Camera.framing(frame_lo, frame_hi, fov_y=cam_cfg["fov"], aspect=res[0] / res[1])
    if cam_cfg["target"] is not None:
        camera.target = np.asarray(cam_cfg["target"], np.float64)
    if cam_cfg["position"] is not None:
        camera.position = np.asarray(cam_cfg["position"], np.float64)
    camera.up = np.asarray(cam_cfg["up"], np.float64)
    camera.fov_y = cam_cfg["fov"]
    n_frames = frames if frames is not None else max(1, int(round(render["duration"] * render["fps"])))
    return BuiltScene(config, sim, camera, n_frames, render["fps"], res, output_path(config), (lo, hi),
                      any(b.primitive == "points" for b in bodies))


def motion_bounds(config: dict, model):
    """A box that holds the objects over the whole scene, not only at frame 0, for
    the default camera: each object where it starts; landed on the ground (when
    gravity pulls it down); carried by its initial velocity over the duration
    (horizontally, as if sliding); and dragged by every grabber keyframe."""
    env, gravity = config["environment"], np.asarray(config["scene"]["gravity"], np.float64)
    duration = config["render"]["duration"]
    x, object_id = model.host_rest_position, model.host_object
    boxes, starts = [], []
    for o, body in enumerate(model.bodies):  # one body per object copy
        xo = x[object_id == o]
        if not len(xo):
            continue
        lo, hi = xo.min(0), xo.max(0)
        starts.append((lo, hi))
        boxes.append((lo, hi))
        if env["ground_enabled"] and gravity[1] < 0 and lo[1] > env["ground"]:
            drop = np.array([0.0, env["ground"] - lo[1], 0.0])
            boxes.append((lo + drop, hi + drop))
        slide = np.asarray(body.velocity, np.float64) * duration
        slide[1] = 0.0
        if np.any(slide):
            boxes.append((lo + slide, hi + slide))
    for g in config["tools"]["grabbers"]:
        for _, position in g["keyframes"]:
            pull = np.asarray(position, np.float64) - np.asarray(g["point"], np.float64)
            boxes.extend((lo + pull, hi + pull) for lo, hi in starts)
    lows, highs = zip(*boxes) if boxes else ([x.min(0)], [x.max(0)])
    return np.min(lows, axis=0), np.max(highs, axis=0)


def output_path(config: dict) -> str:
    """The scene's MP4 path (render.output with {name} filled in), known before building."""
    name = config["scene"]["name"]
    return config["render"]["output"].replace("{name}", _slug(name if name != "scene" else Path(config["source"]).stem))


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name.strip().lower()) or "scene"


def shipped_scenes() -> list[Path]:
    return sorted(PACKAGE_SCENES.glob("*.toml"))


def find_scene(name_or_path: str) -> Path:
    """A scene file by path, or a shipped scene by name (with or without .toml)."""
    path = Path(name_or_path)
    if path.exists():
        return path
    for candidate in shipped_scenes():
        if candidate.stem == name_or_path or candidate.name == name_or_path:
            return candidate
    names = ", ".join(p.stem for p in shipped_scenes())
    raise InputError(f"{name_or_path}: no such scene file, and not a shipped scene ({names})")


def reference_markdown() -> str:
    """The scene format reference, from SCHEMA (for the README)."""
    lines = []

    def emit(schema, prefix, header):
        nested = []
        if any(key.kind not in ("table", "tables") for key in schema.values()):
            lines.append(f"\n**{header}**\n")
            lines.append("| key | type | default | meaning |")
            lines.append("|---|---|---|---|")
        for name, key in schema.items():
            if key.kind in ("table", "tables"):
                nested.append((name, key))
                continue
            default = "required" if key.required else ("—" if key.default is None else repr(key.default))
            extra = f" ({', '.join(key.choices)})" if key.choices else (
                f" [{key.lo:g}, {key.hi:g}]" if key.lo is not None else "")
            lines.append(f"| `{name}` | {key.kind} | {default} | {key.help}{extra} |")
        for name, key in nested:
            sub = f"{prefix}.{name}" if prefix else name
            emit(key.schema, sub, f"[[{sub}]]" if key.kind == "tables" else f"[{sub}]")

    emit(SCHEMA, "", "top level")
    return "\n".join(lines)
