"""The README's pictures of the shipped scenes, rendered by the pipeline.

    python -m taichi_splat.bench.gallery [--out renders/examples] [--tile 320x240]

Writes `gallery.png` (one frame of six shipped scenes, 3 x 2 tiles: the surgery
cut, the tear, the pile, the quadratic bend, the plastic dent, points vs
splats) and `surgery_tools.png` (the probe pressing in on the tray, and the
blade mid-cut with its swept area). Each frame is the scene as `taichi-splat
render` draws it (its camera, supersampling, tools), after simulating up to
that frame.
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["GALLERY", "render_frames", "main"]

# (scene, frame): a moment that shows what each scene is about
GALLERY = (("surgery", 89), ("stretch_tear", 60), ("pile", 60),
           ("quadratic_wobble", 24), ("plastic_press", 60), ("points_vs_splats", 45))
SURGERY_TOOLS = (("surgery", 28), ("surgery", 60))


def render_frames(scene_name: str, frames, resolution) -> list[np.ndarray]:
    """Frames (uint8 H x W x 3) of a shipped scene at the given frame numbers."""
    from .. import pipeline, scene

    built = scene.build(scene.load_scene_dict(scene.find_scene(scene_name)), resolution=resolution)
    renderer = pipeline.SceneRenderer(built, resolution=resolution)
    out, done = [], 0
    for f in sorted(frames):
        built.sim.step(f - done)
        done = f
        out.append(renderer.render())
    return out


def _tiles(images, columns: int) -> np.ndarray:
    rows = [np.concatenate(images[i:i + columns], axis=1) for i in range(0, len(images), columns)]
    return np.concatenate(rows, axis=0)


def _write(path: Path, image: np.ndarray) -> None:
    import imageio.v3 as iio

    tmp = path.with_name(path.stem + ".partial.png")
    iio.imwrite(tmp, image)
    tmp.replace(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m taichi_splat.bench.gallery", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="renders/examples", help="folder for gallery.png and surgery_tools.png")
    ap.add_argument("--tile", default="320x240", help="size of one tile, WxH")
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.tile.lower().split("x"))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tiles = []
    for k, (name, frame) in enumerate(GALLERY):
        tiles += render_frames(name, [frame], (w, h))
        print(f"[gallery] {k + 1}/{len(GALLERY)} {name} frame {frame} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    _write(out / "gallery.png", _tiles(tiles, 3))
    tools = render_frames("surgery", [f for _, f in SURGERY_TOOLS], (3 * w // 2, 3 * h // 2))
    _write(out / "surgery_tools.png", _tiles(tools, 2))
    print(f"[gallery] wrote {out / 'gallery.png'} and {out / 'surgery_tools.png'} in {time.perf_counter() - t0:.0f} s",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
