"""Scene files (TOML): validation with errors naming file, key path, value and
what is allowed; building the simulation, camera and render settings.

Every key, its type and its default is in SCHEMA (scene_schema.py): the one place where
defaults are documented (docs/scene-format.md is generated from it by
`taichi-splat scenes --reference`, scene_docs.py).
"""
import dataclasses
import functools
import math
import tomllib
from pathlib import Path

import numpy as np

from .errors import InputError
from .scene_schema import (  # noqa: F401 (the tables, importable from scene as before)
    Key, MATERIAL, PIN, CAPTURE, OBJECT, SCENE, RENDER, CAMERA, PLANE, SPHERE, BOX, ENVIRONMENT, PROBE, GRABBER,
    CUT, TOOLS, SCHEMA)

PACKAGE_SCENES = Path(__file__).resolve().parent / "scenes"  # (the top-level scenes/ links here)


# --------------------------------------------------------------------------- schema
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
        if sum(obj[k] is not None for k in ("shape", "mesh", "splats")) != 1:
            raise InputError(f"{src}: {where} needs exactly one of 'shape', 'mesh' and 'splats'")
        for key in ("mesh", "splats"):
            if obj[key] is not None:
                file_path = Path(obj[key])
                if not file_path.is_absolute() and base_dir is not None:
                    file_path = base_dir / file_path
                obj[key] = str(file_path)
        if obj["mesh"] is not None and Path(obj["mesh"]).suffix.lower() == ".ply":
            from .captures import is_gaussian_ply
            if is_gaussian_ply(obj["mesh"]):
                raise InputError(f"{src}: {where}.mesh = {obj['mesh']!r} is a Gaussian-splat capture, not a mesh; "
                                 f"load it with splats = {obj['mesh']!r}")
        cap = obj["capture"]
        if (cap["crop_min"] is None) != (cap["crop_max"] is None):
            raise InputError(f"{src}: {where}.capture needs both crop_min and crop_max")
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
    total = sum(o["count"] * o["repeat"] for o in scene["objects"] if o["spacing"] is None and o["splats"] is None)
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


@functools.lru_cache(maxsize=8)
def _captured(path: str, size: float | None, scale: float, recentre: bool, min_opacity: float, crop_min, crop_max,
              largest_component: bool, up: str):
    """Disks and Gaussians of a capture file, in its own frame (turned to `up`),
    recentred and scaled as a mesh would be (cached: copies share them)."""
    import warnings

    from .captures import ImportOptions, load_capture_splats
    splats, gaussians, report = load_capture_splats(path, ImportOptions(
        min_opacity=min_opacity, crop_min=crop_min, crop_max=crop_max, largest_component=largest_component, up=up))
    warnings.warn(report.line())
    if len(splats) > MAX_TOTAL_SPLATS:
        raise InputError(f"{path}: {len(splats)} Gaussians are kept, above the limit of {MAX_TOTAL_SPLATS} splats; "
                         "raise [objects.capture] min_opacity or give a crop box")
    lo, hi = splats.positions.min(0), splats.positions.max(0)
    matrix = np.eye(4)
    if recentre:
        matrix[:3, 3] = -(lo + hi) / 2.0
    factor = scale * (size / (0.5 * float(np.max(hi - lo))) if size else 1.0)
    if factor != 1.0:
        matrix = np.diag([factor, factor, factor, 1.0]) @ matrix
    if not np.allclose(matrix, np.eye(4)):
        splats = splats.transformed(matrix)
    area = float(np.pi * np.sum(splats.radii.astype(np.float64) ** 2) / 2.0)
    return splats, gaussians, area


def build_bodies(config: dict):
    from .model import Body, Material
    bodies = []
    seed0 = config["scene"]["seed"]
    for i, obj in enumerate(config["objects"]):
        seed = seed0 if obj["seed"] is None else obj["seed"]
        source = obj["shape"] or obj["mesh"]
        mat = dict(obj["material"])
        mat.pop("preset")  # already applied by _resolved_material
        material = Material(**{("yield_" if key == "yield" else key): value for key, value in mat.items()})
        gaussians = None
        try:
            mesh = None  # a capture has none
            if obj["splats"] is not None:
                cap = obj["capture"]
                splats, gaussians, area = _captured(obj["splats"], obj["size"], obj["scale"], obj["recentre"],
                                                    cap["min_opacity"], cap["crop_min"], cap["crop_max"],
                                                    cap["largest_component"], cap["up"])
                open_surface = True  # a shell of Gaussians: where it is seen from inside, the inside colour
            else:
                splats, area, open_surface, mesh = _sampled(source, obj["size"], obj["scale"], obj["count"],
                                                            obj["spacing"], obj["coverage"], seed, obj["recentre"],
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
            if gaussians is None:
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
            if gaussians is not None:  # a capture: its Gaussians turn with the placement
                body.gaussians = gaussians.turned(euler_matrix(obj["rotation"])[:3, :3])
                body.look = obj["capture"]["look"]
            if mesh is not None:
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
    from .simulation import Simulation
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
