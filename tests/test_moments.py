"""Material.moments: the cluster-rotated disk moments (default), the per-splat
variant, off; the old booleans; bad values refused; bench.moments on a tiny scene."""
import numpy as np
import pytest

from taichi_splat import geometry, scene
from taichi_splat.contact import Environment
from taichi_splat.errors import InputError
from taichi_splat.model import Body, Material
from taichi_splat.solver import Simulation

VARIANTS = (False, "off", True, "cluster", "splat")


def test_moment_variants_on_a_gentle_case():
    """Five copies of one blob, far apart in one simulation (one compile), dropped
    0.05 onto the ground and left to settle for 1 s: the booleans are the names they
    stand for, and the per-splat variant runs and stays close to the default (the
    moments differ only where a splat's frame is not its cluster's rotation), yet is
    not the same."""
    mesh, _ = geometry.load_mesh("blob", size=0.3)
    splats = geometry.sample_splats(mesh, count=1200, seed=1)  # (seed 3: one copy settles a contact a substep apart)
    lift = -splats.positions[:, 1].min() + 0.05
    first = Body.from_splats(splats, 15, area=mesh.area)
    bodies = []
    for i, moments in enumerate(VARIANTS):
        m = np.eye(4)
        m[:3, 3] = (3.0 * i, lift, 0.0)
        placed = splats.transformed(m)
        placed.cluster_ids = first.clustering.assignment
        bodies.append(Body(placed, first.clustering, area=mesh.area,
                           material=Material(mode="quadratic", moments=moments, damping=20.0)))
    sim = Simulation(bodies, Environment(ground=0.0, piece_collisions=False), dt=1 / 30, substeps=4)
    assert sim.model.object_moments == [0, 0, 1, 1, 2] and sim.model.splat_moments
    sim.step(30)
    x = sim.positions().astype(np.float64)
    assert np.all(np.isfinite(x))
    n = len(splats)
    per = {v: x[i * n:(i + 1) * n] - [3.0 * i, 0.0, 0.0] for i, v in enumerate(VARIANTS)}
    size = float(np.ptp(splats.positions, axis=0).max())
    gap = lambda a, b: float(np.linalg.norm(per[a] - per[b], axis=1).max()) / size  # noqa: E731
    # copies sit at other x, so float32 rounds them differently: equal to ~1e-5 of the size
    assert gap(False, "off") < 1e-4 and gap(True, "cluster") < 1e-4
    # the per-splat variant runs, differs and stays close (it turns the rolling blob
    # a little less: each splat's frame is a substep behind its cluster's rotation).
    # How much it differs depends on the roll: 3.4e-3 of the size with 1358 splats,
    # 5.6e-4 with the 1378 that the view test's insertions give (#23); the equal pairs
    # above differ by 4e-6 (float32 rounding), so 2e-4 tells a variant that runs apart.
    assert 2e-4 < gap("splat", "cluster") < 0.02
    # it rests on the ground where the default does
    assert abs(per["splat"][:, 1].min() - per["cluster"][:, 1].min()) < 0.01 * size


@pytest.mark.parametrize("bad", ["bogus", "per-splat", 1, None, 0.5])
def test_bad_moments_are_refused(bad):
    with pytest.raises(InputError, match=r"objects\[0\]\.material\.moments: .* allowed: cluster, splat, off"):
        Simulation([Body.from_arrays(np.random.default_rng(0).random((20, 3)), clusters=2,
                                     material=Material(moments=bad))])
    data = {"objects": [{"shape": "sphere", "count": 100, "material": {"moments": bad}}]}
    if bad is None:
        return  # TOML has no null
    with pytest.raises(InputError, match=r"objects\[0\]\.material\.moments = .* allowed: cluster, splat, off, true, false"):
        scene.parse_scene(data, "<test>")


@pytest.mark.parametrize("value", ["cluster", "splat", "off", True, False])
def test_scene_accepts_moment_names_and_booleans(value):
    data = {"objects": [{"shape": "sphere", "count": 100, "material": {"moments": value}}]}
    config = scene.parse_scene(data, "<test>")
    assert config["objects"][0]["material"]["moments"] == value
    assert Material(moments=value).moments_mode() == {True: "cluster", False: "off"}.get(value, value)


def test_default_is_cluster():
    assert Material().moments == "cluster" and Material().moments_mode() == "cluster"


def test_moments_bench_on_a_tiny_scene(tmp_path):
    from taichi_splat.bench import moments
    path = tmp_path / "tiny.toml"
    path.write_text('[render]\nfps = 30\n[[objects]]\nshape = "sphere"\nsize = 0.2\ncount = 400\n'
                    'above_ground = 0.05\n[objects.material]\nmode = "linear"\n'
                    '[[objects]]\nshape = "sphere"\nsize = 0.2\ncount = 400\nposition = [1.0, 0.0, 0.0]\n'
                    'primitive = "points"\nabove_ground = 0.05\n')
    r = moments.scene_difference(path, times=(0.3, 0.6))
    assert r["scene"] == "tiny" and r["objects"] == 2 and r["moment_objects"] == 1
    assert [x["time"] for x in r["rows"]] == [0.3, 0.6]
    assert all(x["finite"] and 0.0 <= x["shape_rel"] <= x["max_rel"] + 1e-9 < 0.05 and x["object"] for x in r["rows"])
    assert "| tiny |" in moments.differences_markdown([r])
