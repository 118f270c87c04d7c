"""The skinned meshes out to other tools: one USD stage, or a folder of OBJ files.

USD (usd-core, `pip install "taichi-splat[usd]"`): one stage with a
UsdGeom.Mesh per object and piece, its topology written once and its points,
normals and extent time-sampled at every exported step (time code = step);
timeCodesPerSecond = framesPerSecond = the scene's fps, start and end time
codes, metersPerUnit, up axis Y. A cut or a tear that splits an object starts a
new group of meshes (/World/<object>/split_<g>/piece_<p>): each mesh keeps its
topology and is visible only while its split lasts.

OBJ: one step_NNNNNN.obj per exported step, an `o <object>_piece_<p>` per piece
(vertices, vertex normals, triangles; no extra dependency).

Both are written under a temporary name and renamed when complete.
"""
import os
import re
from pathlib import Path

import numpy as np
import trimesh

from .errors import InputError

USD_SUFFIXES = (".usd", ".usda", ".usdc")


def is_usd_path(path) -> bool:
    return str(path).lower().endswith(USD_SUFFIXES)


def require_usd(what: str = "--export-mesh"):
    """The pxr modules, or an InputError that says how to install them."""
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, Vt  # noqa: F401
    except ImportError:
        raise InputError(f'{what}: writing USD needs usd-core: pip install "taichi-splat[usd]" '
                         "(or pip install usd-core), or give a folder for OBJ files") from None
    return Gf, Sdf, Usd, UsdGeom, Vt


def _prim_name(text: str) -> str:
    """A valid USD prim name (letters, digits, underscores; not starting with a digit)."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", text) or "object"
    return name if not name[0].isdigit() else "_" + name


class ObjSequenceWriter:
    """One OBJ per exported step in a folder."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.files = []

    def write(self, step: int, pieces) -> None:
        scene = trimesh.Scene()
        for pc in pieces:
            mesh = trimesh.Trimesh(pc.vertices, pc.faces, vertex_normals=pc.normals, process=False)
            scene.add_geometry(mesh, geom_name=f"{_prim_name(pc.name)}_piece_{pc.piece}")
        text = trimesh.exchange.obj.export_obj(scene, include_normals=True, include_texture=False, digits=9)
        path = self.folder / f"step_{step:06d}.obj"
        tmp = path.with_name(f".{path.name}.partial")
        tmp.write_text(text)
        os.replace(tmp, path)
        self.files.append(str(path))

    def close(self) -> list[str]:
        return self.files


class UsdStageWriter:
    """One USD stage of time-sampled meshes; complete only after close()."""

    def __init__(self, path, fps: float, meters_per_unit: float = 1.0):
        Gf, Sdf, Usd, UsdGeom, Vt = require_usd()
        self._pxr = Gf, Sdf, Usd, UsdGeom, Vt
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # The temporary name keeps the suffix: it chooses the format (.usda text, .usdc/.usd crate).
        self.tmp = self.path.with_name(f".{self.path.stem}.partial{self.path.suffix}")
        if self.tmp.exists():
            self.tmp.unlink()
        self.stage = Usd.Stage.CreateNew(str(self.tmp))
        UsdGeom.SetStageUpAxis(self.stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(self.stage, float(meters_per_unit))
        self.stage.SetTimeCodesPerSecond(float(fps))
        self.stage.SetFramesPerSecond(float(fps))
        world = UsdGeom.Xform.Define(self.stage, "/World")
        self.stage.SetDefaultPrim(world.GetPrim())
        self.meshes = {}     # (object, split, piece) -> UsdGeom.Mesh
        self.splits = {}     # object -> (split index, faces per piece) of the pieces now
        self.steps = []
        self.visible = {}    # mesh path -> visible at the last step

    def _split_of(self, pieces_of_object) -> int:
        o = pieces_of_object[0].object
        signature = tuple(tuple(pc.source_faces[:1]) + (len(pc.source_faces),) for pc in pieces_of_object)
        current = self.splits.get(o)
        if current is None:
            self.splits[o] = (0, signature)
        elif current[1] != signature:
            self.splits[o] = (current[0] + 1, signature)
        return self.splits[o][0]

    def write(self, step: int, pieces) -> None:
        Gf, Sdf, Usd, UsdGeom, Vt = self._pxr
        time = Usd.TimeCode(float(step))
        by_object = {}
        for pc in pieces:
            by_object.setdefault(pc.object, []).append(pc)
        shown = set()
        for o, group in by_object.items():
            split = self._split_of(group)
            for pc in group:
                key = (o, split, pc.piece)
                mesh = self.meshes.get(key)
                if mesh is None:
                    mesh = self._define(pc, split, step)
                    self.meshes[key] = mesh
                points = np.ascontiguousarray(pc.vertices, np.float32)
                mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points), time)
                mesh.GetNormalsAttr().Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(pc.normals, np.float32)), time)
                lo, hi = points.min(axis=0), points.max(axis=0)
                mesh.GetExtentAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]), time)
                shown.add(key)
        for key, mesh in self.meshes.items():
            vis = key in shown
            if self.visible.get(key) != vis:
                mesh.GetVisibilityAttr().Set(UsdGeom.Tokens.inherited if vis else UsdGeom.Tokens.invisible, time)
                self.visible[key] = vis
        self.steps.append(step)

    def _define(self, pc, split: int, step: int):
        Gf, Sdf, Usd, UsdGeom, Vt = self._pxr
        obj = f"/World/{_prim_name(pc.name)}_{pc.object}" if self._duplicate_name(pc) else f"/World/{_prim_name(pc.name)}"
        if not self.stage.GetPrimAtPath(obj):
            UsdGeom.Xform.Define(self.stage, obj)
        group = f"{obj}/split_{split}"
        if not self.stage.GetPrimAtPath(group):
            UsdGeom.Xform.Define(self.stage, group)
        mesh = UsdGeom.Mesh.Define(self.stage, f"{group}/piece_{pc.piece}")
        faces = np.ascontiguousarray(pc.faces, np.int32)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        mesh.CreateDoubleSidedAttr(False)
        mesh.CreatePointsAttr()
        mesh.CreateNormalsAttr()
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        mesh.CreateExtentAttr()
        mesh.CreateVisibilityAttr()
        if step > (self.steps[0] if self.steps else step):  # appears later (a split): hidden before it
            mesh.GetVisibilityAttr().Set(UsdGeom.Tokens.invisible, Usd.TimeCode(float(self.steps[0])))
        color = getattr(pc, "color", None)
        if color is not None:
            mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, color))]))
        return mesh

    def _duplicate_name(self, pc) -> bool:
        names = getattr(self, "_names", {})
        self._names = names
        other = names.setdefault(pc.name, pc.object)
        return other != pc.object

    def close(self) -> list[str]:
        if self.steps:
            self.stage.SetStartTimeCode(float(self.steps[0]))
            self.stage.SetEndTimeCode(float(self.steps[-1]))
        self.stage.GetRootLayer().Save()
        del self.stage
        os.replace(self.tmp, self.path)
        return [str(self.path)]

    def abort(self) -> None:
        self.stage = None
        if self.tmp.exists():
            self.tmp.unlink()


def mesh_writer_problem(out) -> str | None:
    """Why OUT cannot take the meshes (a mesh file name that is not USD), or None."""
    if not is_usd_path(out) and Path(out).suffix.lower() in (".obj", ".ply", ".stl", ".glb", ".gltf", ".abc", ".fbx"):
        return (f"--export-mesh {out}: give a .usd/.usda/.usdc file (one stage) or a folder "
                "(one OBJ per exported step)")
    return None


def mesh_writer(out, fps: float, meters_per_unit: float = 1.0):
    """A USD stage writer for OUT ending .usd/.usda/.usdc (scene lengths are metres:
    metersPerUnit 1), else an OBJ folder writer."""
    problem = mesh_writer_problem(out)
    if problem:
        raise InputError(problem)
    if is_usd_path(out):
        return UsdStageWriter(out, fps, meters_per_unit)
    return ObjSequenceWriter(out)
