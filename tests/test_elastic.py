"""Physical materials (issue #22): a held beam bends like a solid, its stiffness
from the material in physical units, the same at any resolution and cluster size."""
import numpy as np
import pytest

from taichi_splat.bench import beam
from taichi_splat.errors import InputError
from taichi_splat.model import Material

pytestmark = pytest.mark.slow

E = beam.reference_modulus()


SECONDS, DAMPING = 1.5, 10.0  # settled by then (the tip's mean over the last 0.5 s)
# The sag tests keep 4 substeps (auto_substeps off: the sag does not depend on them,
# and they run 4x faster); the frequency test takes the substeps the solver picks.
STATIC = dict(seconds=SECONDS, damping=DAMPING, auto_substeps=False)


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    return beam.simulate_beam(1.2, count=4000, folder=tmp_path_factory.mktemp("beam"), **STATIC)


def tip_ratio(run, length=1.2):
    return beam.settled_tip(run, 0.5) / beam.formula_tip(length, E)


def test_clamped_beam_sags_as_euler_bernoulli_with_a_beam_curve(base_run):
    ratio = tip_ratio(base_run)
    assert 0.8 <= ratio <= 1.2, ratio
    curve, line = beam.profile_residual(base_run)
    assert curve <= 0.05 and curve < line, (curve, line)
    # The splats next to the pin barely move (no hinge): first bin of the free length.
    assert base_run["profile"][0] <= 0.03 * base_run["profile"][-1]


def test_beam_matches_a_linear_fem_solution(base_run):
    pytest.importorskip("skfem")
    fem = beam.fem_tip(1.2, E, 0.3, cells=3)
    assert abs(beam.settled_tip(base_run, 0.5) / fem - 1.0) <= 0.2


@pytest.mark.parametrize("kw", [dict(count=2000), dict(count=16000), dict(splats_per_cluster=20, mode="quadratic"),
                                dict(splats_per_cluster=200)])
def test_stiffness_does_not_depend_on_the_discretisation(kw, base_run, tmp_path):
    run = beam.simulate_beam(1.2, folder=tmp_path, **STATIC, **{"count": 4000, **kw})
    ratio, base = tip_ratio(run), tip_ratio(base_run)
    assert 0.8 <= ratio <= 1.2, (kw, ratio)
    assert abs(ratio / base - 1.0) <= 0.1, (kw, ratio, base)


def test_twice_as_long_sags_sixteen_times_as_much(base_run, tmp_path):
    run = beam.simulate_beam(2.4, count=4000, folder=tmp_path, youngs=E * 16.0, **STATIC)  # 16x stiffer: the same small sag, where the formula holds
    ratio = (beam.settled_tip(run, 0.5) * 16.0) / beam.settled_tip(base_run, 0.5)
    assert abs(ratio / 16.0 - 1.0) <= 0.25, ratio


def test_first_bending_frequency_matches_the_beam_formula(tmp_path):
    """Released straight with light damping, the tip swings about its sag at the
    cantilever's first frequency; the solver raised the substeps for it (at the 4
    given, the two local/global iterations leave it at 0.52x: elastic.KAPPA_FIT)."""
    run = beam.simulate_beam(1.2, count=2000, folder=tmp_path, seconds=2.0, damping=0.5)
    assert run["substeps"] > 4
    ratio = beam.frequency(run) / beam.formula_frequency(1.2, E)
    assert 0.8 <= ratio <= 1.2, (ratio, run["substeps"])


def test_substeps_are_raised_for_stiff_materials_only():
    from taichi_splat.elastic import KAPPA, Elastic
    from types import SimpleNamespace
    fake = SimpleNamespace(objects=[0], host_sample_object=np.zeros(2, int),
                           host_sample_rest=np.array([[0.0, 0.0, 0.0], [1.2, 0.0, 0.0]]),
                           model=SimpleNamespace(bodies=[SimpleNamespace(material=Material(
                               youngs_modulus=E, density=1000.0))]))
    fake.stiffness_kappa = lambda h: Elastic.stiffness_kappa(fake, h)
    raised = Elastic.substeps_for(fake, 1 / 60, 4)
    assert raised > 4 and Elastic.stiffness_kappa(fake, 1 / 60 / raised) <= KAPPA
    fake.model.bodies[0].material = Material.preset("liver")
    assert Elastic.substeps_for(fake, 1 / 60, 4) == 4


def test_a_closed_solid_weighs_density_times_volume(base_run):
    sim = base_run["sim"]
    total = sim.elastic.host_sample_mass.sum()
    assert abs(total / (1000.0 * 1.2 * 0.1 * 0.1) - 1.0) < 1e-6
    assert sim.elastic.n_interior > 0.3 * sim.model.n


def test_free_physical_object_conserves_momentum_and_keeps_its_shape():
    from taichi_splat import geometry
    from taichi_splat.contact import Environment
    from taichi_splat.metrics import shape_error
    from taichi_splat.model import Body
    from taichi_splat.solver import Simulation
    mesh = geometry.make_shape("sphere", 0.3)
    splats = geometry.with_interior(geometry.sample_splats(mesh, count=2000, seed=0), mesh, 0.5)
    body = Body.from_splats(splats, 25, material=Material(youngs_modulus=2e5, density=1000.0, damping=0.0),
                            velocity=(0.5, 0.0, 0.0))
    sim = Simulation([body], Environment(ground=None), gravity=(0.0, 0.0, 0.0))
    p0 = sim.momentum()
    sim.step(60)
    x = sim.positions()
    assert np.isfinite(x).all()
    assert np.linalg.norm(sim.momentum() - p0) <= 1e-3 * np.linalg.norm(p0)
    assert shape_error(sim.model.host_rest_position, x)["rms"] <= 0.01


def test_bad_physical_material_is_named():
    with pytest.raises(InputError, match="poisson_ratio"):
        Material(youngs_modulus=1e6, poisson_ratio=0.6).validate()
    with pytest.raises(InputError, match="youngs_modulus"):
        Material(youngs_modulus=-1.0).validate()


def test_physical_press_silicone_recovers_and_plasticine_keeps_its_dent():
    """Two 0.3 m spheres on the ground, each pressed by a probe to 2/3 of its height,
    held, lifted: the silicone preset returns to its shape, plasticine (yield stress
    40 kPa) keeps a dent at the top."""
    from taichi_splat import geometry
    from taichi_splat.contact import Environment, Probe
    from taichi_splat.metrics import shape_error
    from taichi_splat.model import Body
    from taichi_splat.solver import Simulation
    mesh = geometry.make_shape("sphere", 0.15)
    bodies, probes = [], []
    for o, preset in enumerate(("silicone", "plasticine")):
        splats = geometry.with_interior(geometry.sample_splats(mesh, count=1500, seed=0), mesh, 0.5)
        splats = splats.transformed(np.array([[1, 0, 0, o], [0, 1, 0, 0.15], [0, 0, 1, 0], [0, 0, 0, 1.0]]))
        bodies.append(Body.from_splats(splats, 20, material=Material.preset(preset)))
        # A broad probe (radius 0.5): a stiff ball under a small one squirts out sideways.
        probes.append(Probe(0.5, [(0.0, (o, 0.85, 0)), (0.5, (o, 0.7, 0)), (0.9, (o, 0.7, 0)), (1.3, (o, 1.2, 0))]))
    sim = Simulation(bodies, Environment(ground=0.0, probes=probes), dt=1 / 60, substeps=4, gravity=(0, 0, 0))
    rest, ids = sim.model.host_rest_position, sim.model.host_object
    sim.step(48)
    pressed = sim.positions()
    sim.step(102)
    x = sim.positions()
    assert np.isfinite(x).all()
    err = [shape_error(rest[ids == o], x[ids == o])["rms"] for o in range(2)]
    was = [shape_error(rest[ids == o], pressed[ids == o])["rms"] for o in range(2)]
    assert min(was) > 0.03, was           # both were pressed
    assert err[0] < 0.01, err             # silicone recovers
    assert err[1] > 0.03, err             # plasticine keeps a dent
    print("press shape error, pressed / after:", was, err)
    top = x[ids == 1, 1].max() - x[ids == 1, 1].min()
    assert top < 0.3 - 0.01               # the dent is at the top (0.287 here: 1.3 cm of the 10 cm press kept)
