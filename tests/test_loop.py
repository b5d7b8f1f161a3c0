"""The loop and its numerical devices: polynomial trig, its RK4 step against the generic RK4 of the vector field,
the closed-form rate of the attitude command against ``jax.jvp``, faults, vmap = loop, no transcendental trig in
the compiled program, gradients against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fd_checks import assert_kp_x_derivative_matches_central_difference

from quadload_jax.model import plant
from quadload_jax.simulation.batch import batch_params, hover_states, run_batch
from quadload_jax.controllers.common import Observation
from quadload_jax.controllers.laws import ScalarObservation
from quadload_jax.controllers.registry import get_controller
from quadload_jax.numerics import arcsin, sincos
from quadload_jax.model.dynamics import (Inputs, attitude_trig, plant_constants, plant_rk4_step, state_derivatives,
                                     to_scalars, from_scalars)
from quadload_jax.model.integrators import rk4_step
from quadload_jax.missions.square import square_mission
from quadload_jax.missions.spec import parse_mission
from quadload_jax.missions.library import mission_reference
from quadload_jax.model.params import make_params
from quadload_jax.simulation.rollout import SimConfig, simulate

f64 = jnp.float64


def _tree(x, dtype):
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dtype) if hasattr(v, "dtype") or isinstance(v, float)
                                  else v, x)


def _random_state(rng, scale=1.0):
    return plant.State(
        pos=jnp.asarray(rng.normal(0, 1, 3) + [0, 0, 1.5], f64), vel=jnp.asarray(rng.normal(0, 0.5 * scale, 3), f64),
        euler=jnp.asarray(np.r_[rng.normal(0, 0.2 * scale, 2), rng.uniform(-4, 4)], f64),
        body_rates=jnp.asarray(rng.normal(0, 1.0 * scale, 3), f64),
        cable=jnp.asarray(rng.normal(0, 0.15, 2), f64), cable_rate=jnp.asarray(rng.normal(0, 0.3, 2), f64))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.x64
def test_sincos_is_accurate_and_differentiates_to_cos(dtype):
    x = np.concatenate([np.linspace(-1e4, 1e4, 200001), np.linspace(-7, 7, 100001), [0.0, -0.0]]).astype(dtype)
    s, c = jax.jit(sincos)(x)
    ref = x.astype(np.float64)
    tol = 1.0e-7 if dtype == np.float32 else 2.5e-16
    assert np.max(np.abs(np.asarray(s, np.float64) - np.sin(ref))) < tol
    assert np.max(np.abs(np.asarray(c, np.float64) - np.cos(ref))) < tol
    assert np.asarray(s)[-1] == 0.0 and np.asarray(c)[-1] == 1.0
    ds = jax.vmap(jax.grad(lambda v: sincos(v)[0]))(jnp.asarray(x[::97]))
    dc = jax.vmap(jax.grad(lambda v: sincos(v)[1]))(jnp.asarray(x[::97]))
    assert np.max(np.abs(np.asarray(ds, np.float64) - np.cos(ref[::97]))) < 10 * tol
    assert np.max(np.abs(np.asarray(dc, np.float64) + np.sin(ref[::97]))) < 10 * tol
    assert np.all(np.isnan(np.asarray(sincos(jnp.asarray([np.inf, np.nan], dtype))[0])))


def test_float32_arcsin_polynomial_is_accurate():
    x = np.linspace(-1, 1, 400001).astype(np.float32)
    a = np.asarray(jax.jit(arcsin)(x), np.float64)
    assert np.max(np.abs(a - np.arcsin(x.astype(np.float64)))) < 2e-7
    inner = jnp.asarray(x[2000:-2000:101])
    slope = np.asarray(jax.vmap(jax.grad(arcsin))(inner), np.float64)
    np.testing.assert_allclose(slope, 1.0 / np.sqrt(1.0 - np.asarray(inner, np.float64) ** 2), rtol=2e-6)
    assert np.isnan(float(arcsin(jnp.float32(1.01)))) and float(arcsin(jnp.float32(-0.0))) == 0.0


@pytest.mark.x64
def test_the_loops_rk4_step_equals_the_generic_rk4_of_the_vector_field():
    """The loop's RK4 step (``plant_rk4_step``: stage times, shared stage values) against ``integrators.rk4_step``
    of ``plant.vector_field`` on vectors (rotor inputs from speeds, the state stacked): 1e-12 in float64."""
    rng = np.random.default_rng(0)
    p = _tree(make_params(load_mass=0.27), f64)
    k = plant_constants(p)
    for _ in range(20):
        st = _random_state(rng)
        w = jnp.asarray(rng.uniform(300, 700, 4), f64)
        ref_d, ref_aux = plant.vector_field(p, st, w)
        u = Inputs(*[ref_aux.inputs[i] for i in range(4)])
        y = to_scalars(st)
        dy, aux = state_derivatives(k, y, u, attitude_trig(y))
        np.testing.assert_allclose(np.concatenate([np.ravel(a) for a in from_scalars(dy)]),
                                   np.concatenate([np.ravel(a) for a in ref_d]), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(float(aux.cable_tension), float(ref_aux.cable_tension), rtol=1e-12)
        np.testing.assert_allclose(float(aux.zeta_sq), float(ref_aux.zeta_sq), rtol=1e-14)
        y1, _ = plant_rk4_step(k, y, u, 1e-3)
        ref1, _ = rk4_step(lambda t, s: plant.vector_field(p, s, w), 0.0, st, 1e-3)
        np.testing.assert_allclose(np.concatenate([np.ravel(a) for a in from_scalars(y1)]),
                                   np.concatenate([np.ravel(a) for a in ref1]), rtol=1e-12, atol=1e-13)


MISSIONS = {"square": lambda: square_mission(dtype=f64),
            "circle-heading": lambda: parse_mission("circle:radius=1.2,period=9,yaw=heading", dtype=f64)}


@pytest.mark.x64
@pytest.mark.parametrize("name", ["pd", "smc", "smc-sat", "smc-tanh"])
@pytest.mark.parametrize("mission_name", sorted(MISSIONS))
def test_the_closed_form_rate_of_the_attitude_command_equals_its_jvp(name, mission_name):
    """The laws' closed-form rate of the Eq. 13 command (desired roll and pitch rates) equals ``jax.jvp`` of the
    command along the measured motion (velocity, acceleration, Euler rates, time), on random observations in
    float64; and the vector interface (``apply``) gives the law's command and filter state."""
    rng = np.random.default_rng(2)
    mission = MISSIONS[mission_name]()
    ctrl, gains = get_controller(name, dtype=f64)
    p = _tree(make_params(), f64)
    ref_fn = lambda tt: mission_reference(mission, tt)  # noqa: E731
    flat = ctrl.law
    checked = 0
    for t in (0.7, 3.3, 6.1, 14.2):
        st = _random_state(rng, scale=0.5)
        accel = jnp.asarray(rng.normal(0, 1.0, 3), f64)
        t = jnp.asarray(t, f64)
        c0 = ctrl.init(gains, p, Observation(st, accel), ref_fn, t)
        if name != "pd":  # a filter state away from the command's rate
            c0 = c0 + jnp.asarray(rng.normal(0, 0.1, 3), f64)

        def desired(pos, vel, euler, tt):
            s = st._replace(pos=pos, vel=vel, euler=euler)
            y = to_scalars(s)
            r, dr = jax.jvp(ref_fn, (tt,), (jnp.ones_like(tt),))
            fobs = ScalarObservation(y, tuple(accel[i] for i in range(3)), attitude_trig(y))
            _, _, info = flat.apply(gains, p, flat.init(gains, p, c0), fobs, r, dr, 1e-3)
            return jnp.stack(info["desired_euler"]), jnp.stack(info["desired_euler_rate"])

        rates = plant.euler_rates(st.euler, st.body_rates)
        (euler_d, closed_form), (jvp_rate, _) = jax.jvp(desired, (st.pos, st.vel, st.euler, t),
                                                        (st.vel, accel, rates, jnp.ones_like(t)))
        np.testing.assert_allclose(np.asarray(closed_form), np.asarray(jvp_rate), rtol=1e-8, atol=1e-10)
        checked += int(np.max(np.abs(np.asarray(closed_form[:2]))) > 1e-6)
        cmd, c1, info = ctrl.apply(gains, p, c0, Observation(st, accel), ref_fn, t, 1e-3)
        np.testing.assert_array_equal(np.asarray(info["desired_euler"]), np.asarray(euler_d))
        if name != "pd":
            assert np.shape(c1) == (3,) and np.all(np.isfinite(np.asarray(c1)))
    assert checked >= 2  # the rates are not trivially zero (clipped) at most instants


def _batch(dtype, masses, mission=None):
    p0 = _tree(make_params(), dtype)
    pb = batch_params(p0, load_mass=jnp.asarray(masses, dtype))
    m = square_mission(dtype=dtype) if mission is None else mission
    return pb, m, hover_states(pb, m)


MASSES = [0.001, 0.1, 0.3, 0.5, 0.9, 1.5]  # the last two beyond the thrust limit: saturating runs


@pytest.mark.x64
def test_the_loop_flags_faults_and_freezes_a_diverged_member_without_touching_the_others():
    """A diverging member (an enormous load and tilt limit) among normal ones: flagged, frozen at its last
    finite state, and the others' runs are those they have alone."""
    ctrl, gains = get_controller("pd", dtype=f64)
    gains = gains._replace(tilt_limit=jnp.asarray(1.5, f64))
    pb, m, s0 = _batch(f64, [0.2, 3.0, 40.0])
    s0 = s0._replace(cable_rate=s0.cable_rate.at[2].set(jnp.asarray([6.0, 0.0], f64)))
    cfg = SimConfig(duration=3.0)
    out = run_batch(pb, gains, m, s0, ctrl, cfg, keep_log=True)
    st = np.asarray(out.status)
    assert st[0] & plant.STATUS_FATAL == 0 and st[2] & plant.STATUS_FATAL
    for leaf in (out.log.quad_pos, out.log.euler, out.log.cable):
        assert np.all(np.isfinite(np.asarray(leaf)))  # frozen at its last finite state
    alone = simulate(jax.tree_util.tree_map(lambda x: x[0], pb), gains, m, jax.tree_util.tree_map(lambda x: x[0], s0),
                     ctrl, cfg)
    np.testing.assert_allclose(np.asarray(out.log.quad_pos[0]), np.asarray(alone.log.quad_pos), rtol=0, atol=1e-12)
    assert int(alone.status) == st[0]


def test_the_compiled_loop_has_no_transcendental_sine_or_cosine_at_any_batch_size():
    """The compiled loop computes the attitude's trig with polynomials (no XLA sine/cosine instruction), for
    a batch and for a single run alike: one implementation at every batch size."""
    ctrl, gains = get_controller("pd", dtype=jnp.float32)
    pb, m, s0 = _batch(jnp.float32, [0.1, 0.2])

    def text(**options):
        fn = jax.jit(lambda p, s: run_batch(p, gains, m, s, ctrl, SimConfig(duration=0.02, **options),
                                            keep_log=False).status)
        return fn.lower(pb, s0).compile().as_text()

    batch = text()
    assert " sine(" not in batch and " cosine(" not in batch
    single = simulate.lower(jax.tree_util.tree_map(lambda x: x[0], pb), gains, m,
                            jax.tree_util.tree_map(lambda x: x[0], s0), ctrl, SimConfig(duration=0.02),
                            keep_log=False).compile().as_text()
    # (the sine of the gains' tilt limit may remain, a loop invariant XLA leaves in the single run's loop: in
    # the flat law's kernel and its caller)
    assert single.count(" sine(") <= 2 and " cosine(" not in single


def test_the_loop_vmap_equals_a_python_loop_and_new_values_do_not_recompile():
    ctrl, gains = get_controller("pd", dtype=jnp.float32)
    cfg = SimConfig(duration=0.5)
    masses = [0.05, 0.25, 0.45]
    pb, m, s0 = _batch(jnp.float32, masses)
    batched = run_batch(pb, gains, m, s0, ctrl, cfg)
    for i in range(len(masses)):
        one = jax.tree_util.tree_map(lambda x: x[i], (pb, s0))
        res = simulate(one[0], gains, m, one[1], ctrl, cfg)
        np.testing.assert_allclose(np.asarray(res.log.quad_pos), np.asarray(batched.log.quad_pos[i]),
                                   rtol=2e-6, atol=1e-6)
        np.testing.assert_allclose(np.asarray(res.log.euler), np.asarray(batched.log.euler[i]), rtol=2e-6, atol=1e-7)
    n = simulate._cache_size()
    one = jax.tree_util.tree_map(lambda x: x[0], (pb, s0))
    simulate(one[0]._replace(load_mass=jnp.asarray(0.123, jnp.float32)), gains._replace(
        kp_pos=gains.kp_pos * 1.1), m, one[1], ctrl, cfg)
    assert simulate._cache_size() == n


@pytest.mark.x64
def test_the_loop_gradient_matches_finite_differences():
    """d(final position)/d(gains) through the loop (forward mode, float64) against central differences."""
    ctrl, gains = get_controller("pd", dtype=f64)
    pb, m, s0 = _batch(f64, [0.3])
    one = jax.tree_util.tree_map(lambda x: x[0], (pb, s0))
    cfg = SimConfig(duration=1.5)
    assert_kp_x_derivative_matches_central_difference(
        gains, lambda g: simulate(one[0], g, m, one[1], ctrl, cfg, keep_log=False).final_state)


@pytest.mark.slow  # (CI time, 38 s; the sweep's shared parameters meet direct rollouts by default in test_sweep*)
def test_parameters_shared_by_the_batch_give_the_same_runs_as_broadcast_ones():
    """batch_params(share=True) leaves what is not swept unbatched (one value instead of B copies): the same
    runs (vmap in_axes from params_axes)."""
    from quadload_jax.simulation.batch import params_axes
    from quadload_jax.simulation.metrics import episodes

    ctrl, gains = get_controller("pd", dtype=jnp.float32)
    p0 = make_params(dtype=jnp.float32)
    m = square_mission(dtype=jnp.float32)
    masses = jnp.asarray([0.05, 0.3, 0.7], jnp.float32)
    shared = batch_params(p0, share=True, load_mass=masses, cable_length=jnp.asarray([0.9, 1.0, 1.1], jnp.float32))
    full = batch_params(p0, load_mass=masses, cable_length=jnp.asarray([0.9, 1.0, 1.1], jnp.float32))
    axes = params_axes(shared)
    assert axes.load_mass == 0 and axes.cable_length == 0 and axes.inertia is None and axes.quad_mass is None
    assert all(a == 0 for a in params_axes(full))
    ep = episodes(m, 75.0)
    cfg = SimConfig(duration=3.0)
    a, b = (run_batch(p, gains, m, hover_states(p, m), ctrl, cfg, episodes=ep, keep_log=False)
            for p in (shared, full))
    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    for key in a.metrics:
        # float32 rounding: XLA compiles the shared leaves' arithmetic differently (a 4e-5 m lateral error
        # moves by 1e-6 m)
        np.testing.assert_allclose(np.asarray(a.metrics[key]), np.asarray(b.metrics[key]), rtol=1e-4, atol=1e-5,
                                   err_msg=key)
