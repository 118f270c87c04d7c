"""The material presets do what the README says: rubber bounces higher than the
default material, clay keeps a dent, rigid does not deform. Three balls dropped in
one simulation (one compile), 300 splats each."""
import numpy as np

from taichi_splat import runtime, scene
from taichi_splat.metrics import shape_error

PRESETS = [None, "rubber", "clay", "rigid"]


def test_presets_bounce_dent_and_stay_rigid_as_documented():
    runtime.ensure_init()
    objects = [{"shape": "sphere", "size": 0.2, "count": 300, "position": [1.0 * i, 0.0, 0.0], "above_ground": 0.4,
                **({"material": {"preset": p}} if p else {})} for i, p in enumerate(PRESETS)]
    built = scene.build(scene.parse_scene({"render": {"fps": 60.0}, "objects": objects}))
    sim = built.sim
    rest, ids = sim.model.host_rest_position, sim.model.host_object
    lows, errs = [], []
    for _ in range(50):  # 0.83 s: the fall takes ~0.29 s, the first bounce's peak ~0.15 s later
        sim.step(1)
        x = sim.positions()
        lows.append([x[ids == o, 1].min() for o in range(len(PRESETS))])
        errs.append([shape_error(rest[ids == o], x[ids == o])["rms"] for o in range(len(PRESETS))])
    lows, errs = np.array(lows), np.array(errs)
    first = int(np.argmax(lows[:, 0] < 0.01))            # the default ball's first touch
    bounce = lows[first:].max(0)                         # highest lift-off after the first touch
    print("bounce", dict(zip(map(str, PRESETS), bounce.round(4))), "final error",
          dict(zip(map(str, PRESETS), errs[-1].round(4))), "max error", errs.max(0).round(4))
    default, rubber, clay, rigid = range(4)
    # Measured (2026-12-18): lift-off default 0.059, rubber 0.179 (3x), clay 0.0004; rms
    # shape error at the end default 0.06 %, clay 0.91 % (15x: its dent), and at most
    # during the impact default 3.0 %, rigid 0.03 %.
    assert bounce[rubber] > 2 * bounce[default] and bounce[rubber] > 0.1, bounce
    assert bounce[clay] < 0.2 * bounce[default], bounce                              # clay does not bounce
    assert errs[-1, clay] > 5 * errs[-1, default] and errs[-1, clay] > 0.005, errs[-1]  # clay kept its dent
    assert errs[:, rigid].max() < 0.1 * errs[:, default].max(), errs.max(0)          # rigid never deformed
