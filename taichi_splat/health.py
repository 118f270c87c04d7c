"""Numerical health guard: catch NaN/inf or exploding velocities before they spread.

Checked on the host after a frame (one reduction kernel, a few microseconds of
device time): on a bad object, either stop with a message that names the object
and the step, or reset that object to its rest state and go on.
"""
import numpy as np
import taichi as ti

POLICIES = ("stop", "reset")


class SimulationDiverged(FloatingPointError):
    """The state of an object became non-finite or its speed exceeded the limit."""


@ti.kernel
def _worst_speed_per_object(position: ti.template(), velocity: ti.template(), object_id: ti.template(),
                            worst: ti.template()):
    """Per object: the largest squared speed, or +inf when any position/velocity is non-finite."""
    for o in worst:
        worst[o] = 0.0
    for i in position:
        x, v = position[i], velocity[i]
        bad = 0
        for d in ti.static(range(3)):
            if not (ti.abs(x[d]) < 3.0e38 and ti.abs(v[d]) < 3.0e38):  # NaN fails every comparison
                bad = 1
        s = ti.select(bad == 1, ti.math.inf, v.norm_sqr())
        ti.atomic_max(worst[object_id[i]], s)


class HealthGuard:
    def __init__(self, sim, max_speed: float = 1.0e3, policy: str = "stop"):
        if policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
        self.sim, self.max_speed, self.policy = sim, float(max_speed), policy
        self.worst = ti.field(ti.f32, sim.model.n_objects)
        self.resets: list[tuple[int, int]] = []  # (step, object)
        self.top_speed = 0.0  # the largest splat speed any check has seen

    def check(self, step: int) -> list[int]:
        """Objects found bad at this step (after handling them by the policy)."""
        s, m = self.sim.state, self.sim.model
        _worst_speed_per_object(s.position, s.velocity, m.object_id, self.worst)
        worst = self.worst.to_numpy()
        if len(worst):
            self.top_speed = max(self.top_speed, float(np.sqrt(worst.max())))
        bad = [int(o) for o in np.flatnonzero(~(worst <= self.max_speed ** 2))]
        for o in bad:
            name = m.bodies[o].name
            what = "non-finite positions or velocities" if not np.isfinite(worst[o]) else \
                f"speed {np.sqrt(worst[o]):.3g} above the limit {self.max_speed:g}"
            if self.policy == "stop":
                raise SimulationDiverged(f"simulation diverged at step {step}: object {o} ({name}) has {what}; "
                                         "lower dt or alpha, add substeps, or set scene.on_divergence = \"reset\"")
            self.reset_object(o)
            self.resets.append((step, o))
        return bad

    def reset_object(self, o: int) -> None:
        """Put object o back at its rest state: positions, velocities, frames, plastic state."""
        s, m = self.sim.state, self.sim.model
        self.sim.form_frames()  # the other objects' frames, from the goals they were matched with
        lo, hi = int(m.splat_start[o]), int(m.splat_start[o + 1])
        c0, c1 = int(m.cluster_start[o]), int(m.cluster_start[o + 1])

        def put(field, rows, value):
            data = field.to_numpy()
            data[rows] = value
            field.from_numpy(data)

        put(s.position, slice(lo, hi), m.host_rest_position[lo:hi])
        put(s.velocity, slice(lo, hi), 0.0)
        put(s.rotation, slice(lo, hi), [1.0, 0.0, 0.0, 0.0])
        put(s.axis_u, slice(lo, hi), m.host_tangent_u[lo:hi] * m.host_radius[lo:hi, None])
        put(s.axis_v, slice(lo, hi), m.host_tangent_v[lo:hi] * m.host_radius[lo:hi, None])
        put(s.normal, slice(lo, hi), m.host_normal[lo:hi])
        put(s.plastic, slice(c0, c1), np.eye(3))
        put(s.cluster_rotation, slice(c0, c1), [1.0, 0.0, 0.0, 0.0])
        put(s.cm, slice(c0, c1), s.rest_cm.to_numpy()[c0:c1])
