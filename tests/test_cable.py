"""Physics of the hybrid taut/slack cable and of the elastic cable (quadload_jax.model.cable, .cable_events).

Scenario used throughout ("release"): the vehicle at (0, 0, 1) m, level, at rest, its rotors at the speed
whose thrust holds vehicle and load in hover ((m_q + m_L) g, m_q = 1 kg, m_L = 0.3 kg, L = 0.5 m); the load
released at rest at d = (0.25, 0, -0.3) m (|d| < L: slack).  The vehicle climbs at m_L g / m_q, the load
falls, the cable jerks tight at t ~ 0.144 s.  With a push (a triangular pulse of the downward force ``amp``
N on the vehicle over [0.2, 0.28] s) the tension turns negative (slack at ~0.222 s) and the cable jerks
tight again (~0.320 s).  tests/slack_reference.py integrates the same motion event by event.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.model import plant
from quadload_jax.model.cable import (CableState, cable_energy, elastic_step, make_cable_params, slack_cable_state,
                                sync_chart, taut_cable_state, tautening_impulse, vehicle_hit_ground)
from quadload_jax.model.cable_events import hybrid_step
from quadload_jax.model.integrators import rk4_step
from quadload_jax.model.params import make_params

from slack_reference import simulate

F64 = jnp.float64
T1, WD = 0.2, 0.04  # push pulse [T1, T1 + 2 WD], s: multiples of every dt used, so no step straddles a kink
LOAD0 = (0.25, 0.0, 0.7)
N_EV = 8


def setup(dtype=F64, load=LOAD0, load_vel=(0.0, 0.0, 0.0), vehicle=(0.0, 0.0, 1.0)):
    p = make_params(0.3, dtype=dtype)
    s0 = plant.hover_state(p, pos=vehicle, dtype=dtype)
    s0, c0 = slack_cable_state(s0, jnp.asarray(load, dtype), jnp.asarray(load_vel, dtype))
    return p, plant.hover_rotor_speeds(p), s0, c0


def push_z(t, amp):
    return -amp * jnp.maximum(0.0, 1.0 - jnp.abs((t - T1) / WD - 1.0))


def _external(t, amp, dtype):
    z3 = jnp.zeros(3, dtype)
    return lambda tl: plant.External(z3, z3.at[2].set(push_z(t + tl, amp)), z3)


@jax.jit
def run(p, s0, c0, w, dt, n, e, amp, mu):
    """n hybrid steps (n traced: one compilation for every dt).  Records the first N_EV events (time,
    kind 1 taut / 2 slack / 3 rebound, impulse), the state after the first jerk's step, the largest
    |d| / L - 1 and the lowest load z at step ends, the peak tension."""
    dtype = s0.vel.dtype

    def body(i, carry):
        s, c, rec = carry
        t = i * dt
        s1, c1, aux, ev = hybrid_step(p, s, c, lambda tl: w, dt, _external(t, amp, dtype), e, friction=mu)
        hit = ev.went_taut | ev.went_slack | (ev.impulse > 0)
        k = rec["count"]
        slot = jnp.minimum(k, N_EV - 1)
        kind = jnp.where(ev.went_taut, 1, jnp.where(ev.went_slack, 2, 3))
        put = lambda arr, v: jnp.where(hit, arr.at[slot].set(v), arr)  # noqa: E731
        post = (s1.pos, s1.vel, c1.load_pos, c1.load_vel, (i + 1) * dt)
        dist = jnp.linalg.norm(c1.load_pos - s1.pos)
        rec = dict(times=put(rec["times"], t + ev.event_time), kinds=put(rec["kinds"], kind),
                   J=put(rec["J"], ev.impulse), count=k + hit.astype(k.dtype),
                   post=jax.tree_util.tree_map(lambda a, b: jnp.where(hit & (k == 0), a, b), post, rec["post"]),
                   excess=jnp.maximum(rec["excess"], dist / p.cable_length - 1.0),
                   min_z=jnp.minimum(rec["min_z"], c1.load_pos[2]), peak=jnp.maximum(rec["peak"], ev.peak_tension))
        return s1, c1, rec

    z = jnp.zeros((), dtype)
    rec = dict(times=jnp.zeros(N_EV, dtype), kinds=jnp.zeros(N_EV, jnp.int32), J=jnp.zeros(N_EV, dtype),
               count=jnp.zeros((), jnp.int32), post=(s0.pos, s0.vel, c0.load_pos, c0.load_vel, z),
               excess=z - 1.0, min_z=z + jnp.inf, peak=z)
    return jax.lax.fori_loop(0, n, body, (s0, c0, rec))


def ref_release(restitution=0.0, amp=0.0, t_end=0.4):
    m_q, m_l, length, g, b = 1.0, 0.3, 0.5, 9.81, 3.13e-5
    w = math.sqrt((m_q + m_l) * g / (4 * b))
    thrust = 4 * b * w**2
    force = lambda t: thrust - amp * max(0.0, 1.0 - abs((t - T1) / WD - 1.0))  # noqa: E731
    x0 = np.array([0, 0, 1.0, 0, 0, 0, *LOAD0, 0, 0, 0])
    return simulate(m_q, m_l, length, g, force, x0, t_end, restitution=restitution,
                    breakpoints=(T1, T1 + WD, T1 + 2 * WD))


def state_error(s, c, y):
    got = np.concatenate([np.asarray(s.pos), np.asarray(s.vel), np.asarray(c.load_pos), np.asarray(c.load_vel)])
    return float(np.max(np.abs(got - y)))


def events_of(rec):
    k = min(int(rec["count"]), N_EV)
    kinds = {1: "taut", 2: "slack", 3: "rebound"}
    return [(float(rec["times"][i]), kinds[int(rec["kinds"][i])], float(rec["J"][i])) for i in range(k)]


# --------------------------------------------------------------------------------------------------------


@pytest.mark.x64
def test_taut_mode_is_todays_rigid_cable():
    """Hover with a swing (never slack): the hybrid step is the RK4 step of plant.vector_field (1e-9), the
    cable state mirrors the load, no event, peak tension the largest stage tension."""
    p = make_params(0.3, dtype=F64)
    s0 = plant.hover_state(p, swing_angle=0.3)._replace(cable_rate=jnp.array([0.0, 0.3], F64))
    w, dt, n = plant.hover_rotor_speeds(p), 1e-3, 300
    s, c, rec = run(p, s0, taut_cable_state(p, s0), w, dt, n, 0.0, 0.0, 0.5)
    ext = _external(0.0, 0.0, F64)(0.0)

    @jax.jit
    def plain(y):
        f = lambda t, y: plant.vector_field(p, y, w, ext)  # noqa: E731
        return jax.lax.fori_loop(0, n, lambda i, y: rk4_step(f, jnp.zeros((), F64), y, dt)[0], y)

    expected = plain(s0)
    for a, b in zip(jax.tree_util.tree_leaves(s), jax.tree_util.tree_leaves(expected)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)  # (measured: bit for bit)
    assert int(rec["count"]) == 0 and not bool(c.slack)
    np.testing.assert_allclose(c.load_pos, plant.load_position(p, s), atol=1e-15)
    np.testing.assert_allclose(c.load_vel, plant.load_velocity(p, s), atol=1e-15)
    assert 0.3 * 9.81 < float(rec["peak"]) < 10.0


def test_impulse_conserves_momentum_and_sets_the_rebound():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for e in (0.0, 0.3, 1.0):
            m_q, m_l = 1.3, 0.4
            v_q, v_l = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=3))
            n = jnp.asarray(rng.normal(size=3))
            n = n / jnp.linalg.norm(n)
            n = jnp.where(jnp.dot(n, v_l - v_q) > 0, n, -n)  # separating
            u = float(jnp.dot(n, v_l - v_q))
            vq1, vl1, j = tautening_impulse(m_q, m_l, v_q, v_l, n, e)
            np.testing.assert_allclose(m_q * vq1 + m_l * vl1, m_q * v_q + m_l * v_l, rtol=0, atol=1e-12)
            assert float(jnp.dot(n, vl1 - vq1)) == pytest.approx(-e * u, abs=1e-12)
            ke = lambda a, b: 0.5 * m_q * float(a @ a) + 0.5 * m_l * float(b @ b)  # noqa: E731
            mu = m_q * m_l / (m_q + m_l)
            assert ke(v_q, v_l) - ke(vq1, vl1) == pytest.approx(0.5 * (1 - e**2) * mu * u**2, abs=1e-12)
            assert float(j) == pytest.approx((1 + e) * mu * u, rel=1e-14)
            _, _, j0 = tautening_impulse(m_q, m_l, v_q, v_l, -n, e)  # approaching: no impulse
            assert float(j0) == 0.0


@pytest.mark.x64
def test_released_load_falls_until_the_cable_jerks_tight():
    """Hover thrust: free fall of the load (exact for RK4: constant accelerations), the jerk at the analytic
    time, plastic (e = 0): taut afterwards with no radial relative velocity; |d| <= L at every step end."""
    p, w, s0, c0 = setup()
    dt = 2e-3
    s, c, rec = run(p, s0, c0, w, dt, 80, 0.0, 0.0, 0.5)
    g, m_l = 9.81, 0.3
    rel_acc = g * (1 + m_l / 1.0)  # vehicle up at m_L g / m_q, load down at g
    t_jerk = math.sqrt(2 * (math.sqrt(0.5**2 - 0.25**2) - 0.3) / rel_acc)
    (t_ev, kind, j), = events_of(rec)
    assert kind == "taut" and abs(t_ev - t_jerk) < 1e-12, (t_ev, t_jerk)
    pos, vel, lp, lv, t_post = rec["post"]
    d = lp - pos
    assert abs(float(jnp.linalg.norm(d)) - 0.5) < 1e-12
    assert abs(float(jnp.dot(d, lv - vel))) < 1e-9  # no radial relative velocity after a plastic jerk
    mu = 1.0 * m_l / 1.3
    assert j == pytest.approx(mu * rel_acc * t_jerk * math.sqrt(0.5**2 - 0.25**2) / 0.5, rel=1e-12)
    assert float(rec["excess"]) <= 1e-12 and not bool(c.slack)


@pytest.mark.x64
def test_bouncing_jerk_with_rotors_off_conserves_energy_and_momentum():
    """Rotors off, the load thrown sideways at 1 m/s relative to the vehicle (both falling): e = 1 keeps the
    energy over the jerk (1e-6 relative) and the momentum changes by exactly -M g dt per step."""
    p, _, s0, c0 = setup(load=(0.2, 0.0, 0.9), load_vel=(1.0, 0.0, 0.0))
    w = jnp.zeros(4, F64)
    dt, n = 2e-3, 200
    s, c, rec = run(p, s0, c0, w, dt, n, 1.0, 0.0, 0.5)
    (t_ev, kind, j), *_ = events_of(rec)
    assert kind == "rebound" and j > 0.1 and 0 < t_ev < 0.4
    e0, e1 = float(cable_energy(p, s0, c0)), float(cable_energy(p, s, c))
    assert abs(e1 - e0) <= 1e-6 * abs(e0), (e0, e1)
    mom = lambda s, c: p.quad_mass * s.vel + p.load_mass * c.load_vel  # noqa: E731
    np.testing.assert_allclose(mom(s, c) - mom(s0, c0), [0, 0, -1.3 * 9.81 * dt * n], rtol=0, atol=1e-12)


@pytest.mark.x64
def test_agrees_with_event_driven_reference_and_converges():
    """Release + push (jerk tight, slack, jerk tight): event times and the velocities after the first jerk
    agree with the solve_ivp reference; the global error at 0.4 s falls as dt^p, p measured.

    Tolerances follow from RK4's fourth order (the events are located to ~1e-12 s): state errors within
    400 dt^4, event times within 20 dt^4 (dt in s; ~30x and ~10x the constants measured)."""
    p, w, s0, c0 = setup()
    ref = ref_release(amp=30.0)
    assert [k for _, k, _ in ref.events] == ["taut", "slack", "taut"]
    dts, errs = (4e-3, 2e-3, 1e-3, 5e-4), []
    for dt in dts:
        s, c, rec = run(p, s0, c0, w, dt, round(0.4 / dt), 0.0, 30.0, 0.5)
        got = events_of(rec)
        assert [k for _, k, _ in got] == ["taut", "slack", "taut"]
        for (tg, _, jg), (tr, _, jr) in zip(got, ref.events):
            assert abs(tg - tr) <= 20 * dt**4, (dt, tg, tr)
            assert abs(jg - jr) <= 400 * dt**4, (dt, jg, jr)
        pos, vel, lp, lv, t_post = rec["post"]
        y = ref.state_at(float(t_post))
        assert state_error(plant.State(pos, vel, 0, 0, 0, 0), CableState(0, lp, lv), y) <= 400 * dt**4
        errs.append(state_error(s, c, ref.state_at(0.4)))
        assert errs[-1] <= 400 * dt**4, (dt, errs[-1])
        assert float(rec["excess"]) <= 1e-6
    order = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    print(f"hybrid step vs reference: errors {errs}, global order {order:.2f}")
    assert order >= 3.5


@pytest.mark.x64
def test_rebounds_agree_with_reference():
    """e = 0.5: the load rebounds twice in 0.3 s, stays slack; times and impulses as in the reference."""
    p, w, s0, c0 = setup()
    ref = ref_release(restitution=0.5, t_end=0.3)
    dt = 1e-3
    s, c, rec = run(p, s0, c0, w, dt, 300, 0.5, 0.0, 0.5)
    got = events_of(rec)
    assert [k for _, k, _ in got] == [k for _, k, _ in ref.events] == ["rebound", "rebound"]
    for (tg, _, jg), (tr, _, jr) in zip(got, ref.events):
        assert abs(tg - tr) < 1e-9 and abs(jg - jr) < 1e-9
    assert bool(c.slack) and state_error(s, c, ref.state_at(0.3)) < 1e-9


def test_float32_release_and_jerk():
    """The users' precision: the same jerk within float32 rounding, |d| <= L (1e-6 L) at every step end."""
    p, w, s0, c0 = setup(dtype=jnp.float32)
    s, c, rec = run(p, s0, c0, w, 2e-3, 200, 0.0, 30.0, 0.5)
    ref = ref_release(amp=30.0)
    got = events_of(rec)
    assert [k for _, k, _ in got] == ["taut", "slack", "taut"]
    for (tg, _, _), (tr, _, _) in zip(got, ref.events):
        assert abs(tg - tr) < 1e-4
    assert float(rec["excess"]) <= 1e-6 and state_error(s, c, ref.state_at(0.4)) < 1e-3


@jax.jit
def run_elastic(p, s0, c0, w, dt, n, k, damping, mu):
    """n elastic steps (n traced), the ground on: the final (state, cstate) and the peak tension."""

    def body(i, carry):
        s, c, peak = carry
        s, c, aux = elastic_step(p, s, c, lambda tl: w, dt, k, damping, friction=mu)
        return s, c, jnp.maximum(peak, aux.cable_tension)

    return jax.lax.fori_loop(0, n, body, (s0, c0, jnp.zeros((), s0.vel.dtype)))


@pytest.mark.x64
def test_elastic_cable_tends_to_the_hybrid_one_as_it_stiffens():
    """(a) a taut swing (damping ratio 0.1) against the rigid cable; (b) the release with an undamped cable
    against the hybrid one with e = 1 (an undamped unilateral spring is perfectly elastic).  The error at the
    end falls monotonically over k = 1e3, 1e4, 1e5 N/m (dt = 1e-4 s: sqrt(k / mu) dt <= 0.07)."""
    p = make_params(0.3, dtype=F64)
    mu = 0.3 / 1.3
    w = plant.hover_rotor_speeds(p)
    swing = plant.hover_state(p, swing_angle=0.4)._replace(cable_rate=jnp.array([0.0, 0.5], F64))
    _, w, s_rel, c_rel = setup()
    cases = [(swing, taut_cable_state(p, swing), 0.0, 0.1, 0.25), (s_rel, c_rel, 1.0, 0.0, 0.2)]
    for s0, c0, e, zeta, t_end in cases:
        s_h, c_h, _ = run(p, s0, c0, w, 5e-4, round(t_end / 5e-4), e, 0.0, 0.5)
        errs = []
        for k in (1e3, 1e4, 1e5):
            s, c, peak = run_elastic(p, s0, c0, w, 1e-4, round(t_end / 1e-4), k, 2 * zeta * math.sqrt(k * mu), 0.5)
            errs.append(max(float(jnp.max(jnp.abs(s.pos - s_h.pos))),
                            float(jnp.max(jnp.abs(c.load_pos - c_h.load_pos)))))
        print(f"elastic vs hybrid (e = {e}): position errors {errs} m for k = 1e3, 1e4, 1e5 N/m")
        assert errs[0] > errs[1] > errs[2] and errs[2] < 0.1 * errs[0], errs


@pytest.mark.slow
@pytest.mark.x64
def test_vmap_over_mixed_modes_equals_a_loop():
    """A batch with members taut (swinging), slack (falling), jerking tight, rebounding (e = 0.5) and pushed
    slack: vmap of the run equals the member-by-member run."""
    p, w, s_rel, c_rel = setup()
    swing = plant.hover_state(p, swing_angle=0.3)
    members = [(swing, taut_cable_state(p, swing), 0.0, 0.0),
               (s_rel, c_rel, 0.0, 0.0),
               (s_rel, c_rel, 0.5, 0.0),
               (s_rel, c_rel, 0.0, 30.0)]
    members += [(*slack_cable_state(plant.hover_state(p, pos=(0, 0, 1.0)), jnp.array([0.1, 0.1, 0.8]), jnp.zeros(3)),
                 1.0, 0.0)]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    s0, c0 = stack([m[0] for m in members]), stack([m[1] for m in members])
    e, amp = jnp.array([m[2] for m in members]), jnp.array([m[3] for m in members])
    dt, n = 2e-3, 125
    batched = jax.vmap(run, in_axes=(None, 0, 0, None, None, None, 0, 0, None))(p, s0, c0, w, dt, n, e, amp, 0.5)
    for i, (s_i, c_i, e_i, a_i) in enumerate(members):
        single = run(p, s_i, c_i, w, dt, n, e_i, a_i, 0.5)
        for a, b in zip(jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(batched)):
            np.testing.assert_allclose(a, b[i], rtol=1e-12, atol=1e-12)
    kinds = np.asarray(batched[2]["kinds"])
    assert set(np.unique(kinds[np.asarray(batched[2]["count"]) > 0])) >= {1, 2, 3}  # every kind of event
    assert np.asarray(batched[1].slack).tolist() != [bool(batched[1].slack[0])] * len(members)  # mixed modes


def _hybrid_final(p, s0, c0, w, dt, n, e, amp):
    def body(carry, i):
        s, c = carry
        s, c, _, _ = hybrid_step(p, s, c, lambda tl: w, dt, _external(i * dt, amp, s0.vel.dtype), e)
        return (s, c), None

    (s, c), _ = jax.lax.scan(body, (s0, c0), jnp.arange(n))
    return s, c


def _step_value_and_grad(s0, c0):
    """jit(x, m_l, e, t -> (value, events), grads): d(state after one hybrid step starting at time t)/d(load
    offset x along world x, load mass, restitution), through whatever event the step holds (push pulse of
    30 N); rotors at the nominal hover speed.  The start (s0, c0) is a constant of the program, so only its
    mode's branch is compiled."""
    w = plant.hover_rotor_speeds(make_params(0.3, dtype=F64))

    def loss(x, m_l, e, t):
        p = make_params(0.3, dtype=F64)._replace(load_mass=m_l)
        if bool(c0.slack):
            c = c0._replace(load_pos=c0.load_pos.at[0].add(x))
            s = sync_chart(s0, c.load_pos, c.load_vel)
        else:
            s = s0._replace(cable=s0.cable.at[0].add(x))
            c = taut_cable_state(p, s)
        s1, c1, _, ev = hybrid_step(p, s, c, lambda tl: w, 4e-3, _external(t, 30.0, F64), e)
        return jnp.sum(c1.load_pos) + jnp.sum(s1.vel) + jnp.sum(c1.load_vel), ev

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))


def _check_step_gradients(f, cases, m_l):
    for name, x, e, t, flag in cases:
        (val, ev), grads = f(x, m_l, e, t)
        assert all(np.isfinite(float(g)) for g in grads), (name, grads)
        assert flag is None or bool(getattr(ev, flag)), name
        if name == "rebound":
            assert float(ev.impulse) > 0 and not bool(ev.went_taut) and float(grads[2]) != 0.0
        if name != "none":
            hx = 1e-6
            fd = (float(f(x + hx, m_l, e, t)[0][0]) - float(f(x - hx, m_l, e, t)[0][0])) / (2 * hx)
            assert float(grads[0]) == pytest.approx(fd, rel=1e-5, abs=1e-7), (name, float(grads[0]), fd)


@pytest.mark.slow
@pytest.mark.x64
def test_gradients_through_a_jerk_and_a_rebound():
    """One slack step holding the jerk tight (e = 0: it ends taut) or a rebound (e = 0.5), or (the load
    0.1 m nearer the vehicle) nothing:
    finite reverse-mode gradients; d/dx (the event time moves with x) matches central differences."""
    p, w, s_rel, c_rel = setup()
    t_j = 0.144  # just before the jerk at 0.14443 s: the analytic free motion up to then
    a_q = 0.3 * 9.81 / 1.0
    s_j = s_rel._replace(pos=s_rel.pos.at[2].add(0.5 * a_q * t_j**2), vel=s_rel.vel.at[2].set(a_q * t_j))
    c_j = c_rel._replace(load_pos=c_rel.load_pos.at[2].add(-0.5 * 9.81 * t_j**2),
                         load_vel=jnp.array([0, 0, -9.81 * t_j]))
    f = _step_value_and_grad(sync_chart(s_j, c_j.load_pos, c_j.load_vel), c_j)
    cases = [("jerk", 0.0, 0.0, 0.0, "went_taut"), ("rebound", 0.0, 0.5, 0.0, None), ("none", -0.1, 0.0, 0.0, None)]
    _check_step_gradients(f, cases, p.load_mass)


@pytest.mark.x64
def test_gradients_through_the_switch_to_slack():
    """One taut step in which the push ramps the tension through zero (it ends slack), or nothing: finite
    reverse-mode gradients; d/dx matches central differences."""
    p = make_params(0.3, dtype=F64)
    hang = plant.hover_state(p, pos=(0.0, 0.0, 1.0), swing_angle=0.2)
    f = _step_value_and_grad(hang, taut_cable_state(p, hang))
    _check_step_gradients(f, [("slack", 0.0, 0.0, 0.2156, "went_slack"), ("none", 0.0, 0.0, 0.0, None)], p.load_mass)


@pytest.mark.slow
@pytest.mark.x64
def test_gradients_through_a_rollout_with_events():
    """The release + push over 0.34 s (jerk, slack, jerk) by lax.scan: finite gradients, d/dx as central
    differences; vmapped over members in different modes, finite (slow: the reverse-mode programs compile
    in ~25 s and more on a CPU core)."""
    p, w, s0, c0 = setup()
    dt, n = 4e-3, 85

    def loss(x, m_l, amp, e):
        c = c0._replace(load_pos=c0.load_pos.at[0].add(x))
        s = s0._replace(cable=(c.load_pos - s0.pos)[:2])
        s1, c1 = _hybrid_final(p._replace(load_mass=m_l), s, c, w, dt, n, e, amp)
        return jnp.sum(c1.load_pos) + jnp.sum(s1.vel) + jnp.sum(c1.load_vel)

    f = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3)))
    val, grads = f(0.0, p.load_mass, 30.0, 0.0)
    assert all(np.isfinite(float(g)) for g in grads), grads
    fd = (f(1e-6, p.load_mass, 30.0, 0.0)[0] - f(-1e-6, p.load_mass, 30.0, 0.0)[0]) / 2e-6
    assert float(grads[0]) == pytest.approx(float(fd), rel=1e-4, abs=1e-6)
    # Batched (vmap: both modes' branches run and are selected): members in different modes, finite.
    xs, amps, es = jnp.array([0.0, -0.1, 0.02]), jnp.array([30.0, 0.0, 30.0]), jnp.array([0.0, 0.5, 0.0])
    gb = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 1, 2, 3)), in_axes=(0, None, 0, 0)))(xs, p.load_mass, amps, es)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in gb), gb
    np.testing.assert_allclose(gb[0][0], grads[0], rtol=1e-10)


@pytest.mark.x64
def test_elastic_step_gradients_match_finite_differences():
    p, w, s0, c0 = setup(load=(0.3, 0.0, 0.55), load_vel=(0.0, 0.0, -1.0))

    def loss(k, m_l):
        def body(carry, _):
            s, c = carry
            s, c, _ = elastic_step(p._replace(load_mass=m_l), s, c, lambda tl: w, 2e-4, k, 3.0)
            return (s, c), None

        (s, c), _ = jax.lax.scan(body, (s0, c0), None, length=500)
        return jnp.sum(c.load_pos) + 0.1 * jnp.sum(s.vel)

    k0, m0 = 5e3, 0.3
    g = jax.jit(jax.grad(loss, argnums=(0, 1)))(k0, m0)
    lj = jax.jit(loss)
    fd_k = (lj(k0 * (1 + 1e-5), m0) - lj(k0 * (1 - 1e-5), m0)) / (2e-5 * k0)
    fd_m = (lj(k0, m0 + 1e-6) - lj(k0, m0 - 1e-6)) / 2e-6
    assert float(g[0]) == pytest.approx(float(fd_k), rel=1e-6) and float(g[1]) == pytest.approx(float(fd_m), rel=1e-6)
    assert abs(float(g[0])) > 1e-8 and abs(float(g[1])) > 1e-3


@pytest.mark.parametrize("kw", [dict(restitution=1.5), dict(restitution=-0.1), dict(stiffness=0.0),
                                dict(stiffness=-5.0), dict(damping=-1.0), dict(friction=-0.1),
                                dict(stiffness=float("nan")), dict(restitution=[0.0, 2.0])])
def test_bad_cable_params_are_refused(kw):
    with pytest.raises(ValueError) as info:
        make_cable_params(**kw)
    assert "\n" not in str(info.value) and next(iter(kw)) in str(info.value)


def test_good_cable_params_are_array_leaves():
    cp = make_cable_params(restitution=[0.0, 0.5], stiffness=2e4, friction=0.0)
    assert cp.restitution.shape == (2,) and float(cp.stiffness) == 2e4 and float(cp.damping) >= 0


@pytest.mark.x64
def test_dropped_load_stops_on_the_ground_and_stays():
    """The vehicle hovering alone at 0.4 m (thrust m_q g), the load 0.3 m below it released at 0.1 m: it
    lands (z >= 0 at every step end), rests, and stays at rest on the ground: hybrid and elastic cable."""
    p, _, s0, c0 = setup(vehicle=(0.0, 0.0, 0.4), load=(0.0, 0.0, 0.1))
    w = jnp.full(4, jnp.sqrt(9.81 / (4 * p.thrust_coeff)))
    s, c, rec = run(p, s0, c0, w, 1e-3, 1000, 0.0, 0.0, 0.5)
    assert float(rec["min_z"]) >= 0.0 and bool(c.slack) and int(rec["count"]) == 0
    assert float(c.load_pos[2]) == 0.0 and float(jnp.max(jnp.abs(c.load_vel))) == 0.0
    np.testing.assert_allclose(s.pos, [0, 0, 0.4], atol=1e-12)
    assert not bool(vehicle_hit_ground(s)) and bool(vehicle_hit_ground(s._replace(pos=jnp.array([0, 0, -0.01]))))
    s, c, _ = run_elastic(p, s0, c0, w, 1e-3, 1000, 1e4, 5.0, 0.5)
    assert float(c.load_pos[2]) == 0.0 and float(jnp.max(jnp.abs(c.load_vel))) == 0.0


@pytest.mark.x64
@pytest.mark.parametrize("mu", [0.5, 0.2])
def test_friction_stops_a_sliding_load_in_the_predicted_distance(mu):
    """A load sliding at 1 m/s on the ground (slack cable, the vehicle hovering above) stops after
    v^2 / (2 mu g): asked within a few dt of travel (dt = 2e-3 s: 2e-3 m); the contact's position correction
    for a constant deceleration makes it exact here (1e-9 m)."""
    p, _, s0, c0 = setup(vehicle=(0.0, 0.0, 0.3), load=(-0.1, 0.0, 0.0), load_vel=(1.0, 0.0, 0.0))
    w = jnp.full(4, jnp.sqrt(9.81 / (4 * p.thrust_coeff)))
    dt = 2e-3
    s, c, _ = run(p, s0, c0, w, dt, 300, 0.0, 0.0, mu)
    travelled = float(c.load_pos[0]) + 0.1
    assert abs(travelled - 1.0 / (2 * mu * 9.81)) < 1e-9, travelled
    assert float(jnp.max(jnp.abs(c.load_vel))) == 0.0 and float(c.load_pos[2]) == 0.0


def test_modules_stay_small():
    import quadload_jax.model.cable as a
    import quadload_jax.model.cable_events as b
    for mod in (a, b):
        assert len(open(mod.__file__).read().splitlines()) < 500
