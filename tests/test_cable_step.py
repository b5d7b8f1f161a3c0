"""The hybrid taut/slack cable and the ground in the loop (quadload_jax.model.cable_step): one step of every situation
against the vector-form event step, batches whose members start slack, go slack at the thrust limit, are
jerked taut and hit the ground against the same members alone (the event step runs only for the members that
need it), and derivatives through the events."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax import presets
from quadload_jax.model import plant
from quadload_jax.simulation.batch import batch_params, hover_states, run_batch
from quadload_jax.model.cable import cartesian_from_chart, slack_cable_state, taut_cable_state
from quadload_jax.model.cable_events import hybrid_step
from quadload_jax.controllers.registry import get_controller
from quadload_jax.model.environment import make_environment
from quadload_jax.model.cable_step import current_cable, hybrid_physics_step
from quadload_jax.model.dynamics import (ExternalScalars, Forces, plant_constants, plant_rk4_step, to_scalars,
                                     forces_to_inputs)
from quadload_jax.simulation.metrics import episodes
from quadload_jax.missions.square import square_mission
from quadload_jax.model.params import make_params
from quadload_jax.simulation.rollout import PlantModel, SimConfig, simulate
from quadload_jax.model.sensing import make_sensing

f64 = jnp.float64
REAL = presets.preset("realistic")
HYBRID = PlantModel(cable="hybrid", ground=True)
#: members: light and heavy loads (the heaviest cannot follow the square's climb: the cable goes slack at the
#: thrust limit and the vehicle comes down), and two that start slack (the load 0.1 m and 0.25 m above its
#: taut place: it falls and the cable jerks taut)
MASSES = [0.1, 0.35, 0.9, 1.6, 0.3, 0.3]
SLACK_DROP = {4: 0.1, 5: 0.25}


def _batch(dtype, realistic=False):
    p0 = make_params(dtype=dtype, **(presets.params_kwargs(REAL) if realistic else {}))
    pb = batch_params(p0, load_mass=jnp.asarray(MASSES, dtype))
    m = square_mission(dtype=dtype)
    s0 = hover_states(pb, m)
    cab = jax.vmap(taut_cable_state)(pb, s0)
    states, cables = [], []
    for i in range(len(MASSES)):
        si = jax.tree_util.tree_map(lambda x: x[i], s0)
        ci = jax.tree_util.tree_map(lambda x: x[i], cab)
        if i in SLACK_DROP:
            si, ci = slack_cable_state(si, ci.load_pos + jnp.array([0.02, 0.0, SLACK_DROP[i]], dtype),
                                       jnp.zeros(3, dtype))
        states.append(si)
        cables.append(ci)
    stack = lambda xs: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *xs)  # noqa: E731
    return pb, m, stack(states), stack(cables)


def _step_members(p):
    """Six one-step situations (float64): taut hover; taut with the load pushed up (the tension turns
    negative within the step); slack, the load falling freely; slack, the load 10 um inside the cable's
    length moving out at 1 m/s (tautens within the step); taut 0.1 mm above the ground, falling (the load
    lands); slack, the load sliding on the ground at 0.2 m/s (friction).  Returns (states, cables, load
    pushes), each stacked over the members."""
    length, g = float(p.cable_length), float(p.gravity)
    hover = plant.hover_state(p, (0.0, 0.0, 1.5), 0.1)
    states, cables, pushes = [], [], []
    for i in range(6):
        s = hover
        if i == 4:  # the load 0.1 mm above the ground
            s = s._replace(pos=jnp.array([0.0, 0.0, length * np.cos(0.1) + 1e-4], f64),
                           vel=jnp.array([0.0, 0.0, -1.0], f64))
        c = taut_cable_state(p, s)
        if i in (2, 3):
            n = jnp.array([0.6, 0.0, -0.8], f64)
            gap = 0.2 if i == 2 else 1e-5
            s, c = slack_cable_state(s, s.pos + (length - gap) * n, s.vel + (1.0 if i == 3 else 0.0) * n)
        if i == 5:
            s = s._replace(pos=jnp.array([0.0, 0.0, 0.7 * length], f64), vel=jnp.zeros(3, f64))
            s, c = slack_cable_state(s, jnp.array([0.3 * length, 0.0, 0.0], f64), jnp.array([0.2, 0.0, 0.0], f64))
        states.append(s)
        cables.append(c)
        pushes.append(jnp.array([0.0, 0.0, 3.0 * float(p.load_mass) * g if i == 1 else 0.0], f64))
    stack = lambda xs: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *xs)  # noqa: E731
    return stack(states), stack(cables), jnp.stack(pushes)


@pytest.mark.x64
def test_one_fast_hybrid_step_equals_the_reference_step():
    """hybrid_physics_step against cable_events.hybrid_step, one step of each situation in one batch (both
    branches, the reference only where an event needs it): state, cable, tension, peak and impulse to
    rounding; a batch without events takes the flat RK4 step itself, and its members' results are those
    they get beside members with events."""
    p = make_params(0.3, dtype=f64, **presets.params_kwargs(REAL))
    const = plant_constants(p)
    dt, fric = 1e-3, jnp.asarray(0.5, f64)
    f = float((p.quad_mass + p.load_mass) * p.gravity) / 4.0
    forces = Forces(*[jnp.asarray(f, f64)] * 4)
    inputs = forces_to_inputs(p, forces)
    speeds = jnp.sqrt(jnp.stack(list(forces)) / p.thrust_coeff)
    states, cables, pushes = _step_members(p)
    wind = jnp.array([1.0, -0.5, 0.0], f64)
    zero3 = jnp.zeros(3, f64)

    def fast(y, c, push):
        e = ExternalScalars(tuple(wind), tuple(zero3), tuple(push))
        return hybrid_physics_step(p, const, y, c, inputs, dt, speeds_at=lambda tl: speeds,
                                   external_at=lambda tl: plant.External(wind, zero3, push), ext=(e, e, e),
                                   restitution=0.0, friction=fric, batch_axis="b")

    def ref(s, c, push):  # (no batch axis: every branch for every member, selected; the same arithmetic)
        return hybrid_step(p, s, c, lambda tl: speeds, dt, lambda tl: plant.External(wind, zero3, push), 0.0, fric)

    ys = jax.vmap(to_scalars)(states)
    fast_b = jax.jit(jax.vmap(fast, axis_name="b"))
    out = fast_b(ys, cables, pushes)
    s1, c1, aux, ev = jax.jit(jax.vmap(ref))(states, cables, pushes)
    # the situations happen: stays taut, goes slack, stays slack, tautens (a jerk), lands, slides
    np.testing.assert_array_equal(np.asarray(c1.slack), [False, True, True, False, True, True])
    assert float(ev.impulse[3]) > 1e-3 and float(c1.load_pos[4, 2]) == 0.0 and float(c1.load_pos[5, 2]) == 0.0
    assert 0.0 < float(c1.load_vel[5, 0]) < 0.2  # friction
    close = lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)  # noqa
    close(jnp.stack(list(out.state), -1), jnp.stack(list(jax.vmap(to_scalars)(s1)), -1))
    cur = jax.vmap(lambda y, c: current_cable(p, y, c))(out.state, out.cable)
    np.testing.assert_array_equal(np.asarray(cur.slack), np.asarray(c1.slack))
    close(cur.load_pos, c1.load_pos)
    close(cur.load_vel, c1.load_vel)
    close(out.tension, aux.cable_tension)
    close(out.zeta_sq, aux.zeta_sq)
    close(out.peak_tension, ev.peak_tension)
    close(out.impulse, ev.impulse)
    assert bool(np.all(np.asarray(out.cable_finite)))
    # a batch without events (member 0 six times, the same program): the flat RK4 step, the same values as
    # beside the events above
    calm = jax.tree_util.tree_map(lambda x: jnp.stack([x[0]] * 6), (ys, cables, pushes))
    one = fast_b(*calm)
    e0 = ExternalScalars(tuple(wind), tuple(zero3), tuple(zero3))
    y_rk4, _ = plant_rk4_step(const, jax.tree_util.tree_map(lambda x: x[0], ys), inputs, dt, None, (e0, e0, e0))
    close(np.stack(list(one.state))[:, 0], np.stack(list(y_rk4)))
    np.testing.assert_array_equal(np.stack(list(one.state))[:, 0], np.stack(list(out.state))[:, 0])
    assert float(one.impulse[0]) == 0.0 and not bool(one.cable.slack[0])
    lp, _ = cartesian_from_chart(p, jax.tree_util.tree_map(lambda x: x[0], s1))
    close(lp, cur.load_pos[0])


def _alone_and_batched(name, model, realistic, duration, rtol):
    """The six members of :func:`_batch` in one batch (events in some members' steps only: the event step runs
    for those, selected per member) and each alone: the same logs, metrics and statuses."""
    ctrl, gains = get_controller(name, dtype=f64)
    pb, m, s0, c0 = _batch(f64, realistic)
    env = make_environment(sensing=make_sensing(dtype=f64, **REAL.noise), dtype=f64) if model.sensing else None
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(len(MASSES)))
    cfg = SimConfig(duration=duration, model=model)
    ep = episodes(m, 75.0)
    out = run_batch(pb, gains, m, s0, ctrl, cfg, episodes=ep, environment=env, key=keys, batch_key=True,
                    init_cable=c0)
    st = np.asarray(out.status)
    # the events are there: members that stayed taut, went slack, were jerked taut, hit the ground
    slack = (st & plant.STATUS_CABLE_SLACKENED) != 0
    assert slack[4] and slack[5]
    assert not slack[0] or (name == "mpc" and realistic)  # (the MPC slackens the light load of the realistic preset)
    assert np.any(st & plant.STATUS_HIT_GROUND)
    assert np.all(np.max(np.asarray(out.log.cable_impulse)[[4, 5]], axis=1) > 0.01)  # the tautening jerks
    assert np.all(np.asarray(out.log.cable_tension)[[4, 5], -1] > 0)  # taut again at the end
    for i in range(len(MASSES)):
        one = lambda tree: jax.tree_util.tree_map(lambda x: x[i], tree)  # noqa: E731
        alone = simulate(one(pb), gains, m, one(s0), ctrl, cfg, episodes=ep, environment=env, key=one(keys),
                         init_cable=one(c0))
        assert int(alone.status) == st[i], i
        for field in out.log._fields:
            a, b = getattr(alone.log, field), getattr(out.log, field)
            if b is not None:
                np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], rtol=rtol, atol=rtol,
                                           err_msg=f"{field}[{i}]")
        for key in out.metrics:
            np.testing.assert_allclose(float(alone.metrics[key]), float(out.metrics[key][i]), rtol=rtol, atol=rtol,
                                       err_msg=key)


@pytest.mark.x64
@pytest.mark.slow
def test_hybrid_cable_members_give_the_same_runs_alone_and_in_a_batch_with_events():
    """The paper's vehicle with the hybrid cable and the ground, PD, 1.5 s, slack starts, jerks, a cable going
    slack and a vehicle on the ground: each member alone equals its row of the batch."""
    _alone_and_batched("pd", HYBRID, False, 1.5, 1e-10)


@pytest.mark.x64
@pytest.mark.slow  # (CI time: the paper's vehicle with the hybrid cable above holds the event machinery)
@pytest.mark.parametrize("name", ["pd", "smc-sat", "mpc"])
def test_realistic_preset_members_give_the_same_runs_alone_and_in_a_batch(name):
    """The whole realistic preset (priority mixer, motors, drag, noise, latency, hybrid cable, ground), 2 s."""
    _alone_and_batched(name, presets.model_of(REAL, 1e-3), True, 2.0, 1e-10)


@pytest.mark.x64
@pytest.mark.slow  # (compile time; derivatives through the events: tests/test_cable.py)
def test_hybrid_derivative_through_the_jerk_matches_finite_differences():
    """d/d kp_z of the mean load height over 0.6 s with a slack start (the jerk inside): the loop's
    forward-mode derivative equals a central difference."""
    ctrl, gains = get_controller("pd", dtype=f64)
    pb, m, s0, c0 = _batch(f64)
    pick = lambda tree: jax.tree_util.tree_map(lambda x: x[4:6], tree)  # noqa: E731  (the slack starts)
    pb, s0, c0 = pick(pb), pick(s0), pick(c0)

    def objective(kz):
        g = gains._replace(kp_pos=gains.kp_pos.at[2].set(kz))
        res = run_batch(pb, g, m, s0, ctrl, SimConfig(duration=0.6, model=HYBRID), init_cable=c0)
        return jnp.mean(res.log.load_pos[..., 2])

    kz = gains.kp_pos[2]
    d = jax.jacfwd(objective)(kz)
    h = 1e-4 * kz
    fd = (objective(kz + h) - objective(kz - h)) / (2 * h)
    assert abs(float(d)) > 1e-6
    np.testing.assert_allclose(float(d), float(fd), rtol=1e-4)
