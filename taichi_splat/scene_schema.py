"""The scene file's schema: every key, its type, default, range and meaning (Key), table by table. The one place
where defaults live: scene.py validates against it and scene_docs.py prints it as docs/scene-format.md.
"""
import dataclasses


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

CAPTURE = {
    "min_opacity": Key("float", 1.0 / 255.0, "drop Gaussians whose opacity is below this (the renderer skips "
                       "alpha below 1/255, so the default drops none that show)", 0.0, 1.0),
    "crop_min": Key("vec3", None, "keep only Gaussians inside the box [crop_min, crop_max] (after `up`, before "
                    "recentre/size/position), e.g. to cut away a stand"),
    "crop_max": Key("vec3", None, "see crop_min"),
    "largest_component": Key("bool", False, "keep only the largest connected group of Gaussians (drops floaters "
                             "and detached stands)"),
    "up": Key("str", "+y", "the file's up axis, turned to +y (COLMAP-based captures: -y)",
              choices=("+y", "-y", "+z", "-z", "+x", "-x")),
    "look": Key("str", "captured", "captured: drawn as Gaussians (falloff, opacity, SH colour, depth-sorted); "
                "surface: the opaque surface splatting of sampled meshes", choices=("captured", "surface")),
}

OBJECT = {
    "name": Key("str", "object", "label"),
    "shape": Key("str", None, "procedural shape", choices=("sphere", "box", "torus", "capsule", "blob")),
    "mesh": Key("str", None, "mesh file, relative to the scene file (any format trimesh reads)"),
    "splats": Key("str", None, "a Gaussian-splat capture (3DGS / 2DGS / SuperSplat compressed PLY), relative to the "
                  "scene file: its Gaussians become the object's splats (a shell; see [objects.capture])"),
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
    "capture": Key("table", {}, "import options of a `splats` capture", schema=CAPTURE),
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
