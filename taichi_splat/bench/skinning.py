"""The skinned source mesh measured (docs/meshes.md): distance of its vertices to
the deformed splat surface per skinning mode, over shipped scenes, and the
picture of skinned meshes after a cut and a tear.

    python -m taichi_splat.bench.skinning                     # the table
    python -m taichi_splat.bench.skinning --picture renders/examples/skinned_cut.png
"""
import argparse
import os
from pathlib import Path

import numpy as np

from .. import scene
from ..skinning import MODES, Skinning, splat_surface_distance

# (scene, frames): a drop, a press, a bend, a sag, a cut.
SCENES = [("plastic_press", 45), ("elastic_drop", 40), ("quadratic_wobble", 30), ("cantilever", 30), ("surgery", 75)]


def measure(name: str, frames: int, every: int = 5) -> dict:
    """Worst rms (over every `every`-th frame) and rest rms of the vertices'
    distance to the splats, in spacings, per mode."""
    built = scene.build(scene.load_scene_dict(scene.find_scene(name)))
    sim = built.sim
    skins = {mode: Skinning(sim, mode=mode) for mode in MODES}
    rms = lambda pieces: float(np.sqrt(np.mean(splat_surface_distance(sim, pieces) ** 2)))  # noqa: E731
    rest = rms(skins["splats"].pieces())
    worst = dict.fromkeys(MODES, 0.0)
    for frame in range(1, frames + 1):
        sim.step(1)
        if frame % every == 0 or frame == frames:
            for mode, skin in skins.items():
                worst[mode] = max(worst[mode], rms(skin.pieces()))
    return {"scene": name, "frames": frames, "rest": rest, **worst}


def picture(path, size=(320, 240)) -> None:
    """surgery after its cut and stretch_tear after its tear, each as splats and
    as the skinned mesh from the same simulation: a 2 x 2 grid."""
    import imageio.v3 as iio

    from ..pipeline import SceneRenderer
    rows = []
    for name, frame in (("surgery", 75), ("stretch_tear", 70)):
        built = scene.build(scene.load_scene_dict(scene.find_scene(name)), resolution=size)
        splats, mesh = SceneRenderer(built), SceneRenderer(built, draw="mesh")
        built.sim.step(frame)
        rows.append(np.concatenate([splats.render(), mesh.render()], axis=1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    iio.imwrite(tmp, np.concatenate(rows, axis=0))
    os.replace(tmp, path)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--picture", metavar="PNG", help="write the cut/tear picture instead of the table")
    args = p.parse_args(argv)
    if args.picture:
        picture(args.picture)
        print(args.picture)
        return
    print("| scene (frames) | rest | " + " | ".join(MODES) + " |")
    print("|---|---|" + "---|" * len(MODES))
    for name, frames in SCENES:
        r = measure(name, frames)
        print(f"| `{name}` ({frames}) | {r['rest']:.3f} | " + " | ".join(f"{r[m]:.3f}" for m in MODES) + " |",
              flush=True)


if __name__ == "__main__":
    main()
