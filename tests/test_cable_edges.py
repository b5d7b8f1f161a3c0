"""Edge cases of the cables that can go slack: the end of a bounce sequence (hybrid cable), the elastic
cable's hanging start, the swing metrics of a released load.

* A bounce sequence ends (the jerk taken plastic) where the rebound e u is at most a dt, a the separation's
  free acceleration along the cable (``cable.bounce_ends``): the ending removes at most mu (a dt)^2 / 2 J;
  an e = 1 pickup ends carried, its chatter of jerks logged as their mean pull.
* The elastic cable's hanging load starts at its static stretch m_L g / k: no start-up ring.
* The swing metrics count only the samples before a release.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.controllers.pd import make_pd, pd_gains
from quadload_jax.controllers.registry import with_load_estimate
from quadload_jax.missions.load_handling import parse_scenario, scenario_metrics, scenario_setup
from quadload_jax.missions.square import mission_duration
from quadload_jax.model import plant
from quadload_jax.model.cable import cable_energy, make_cable_params, slack_cable_state
from quadload_jax.model.cable_events import hybrid_step
from quadload_jax.model.params import make_params
from quadload_jax.simulation.metrics import compute_metrics, episodes
from quadload_jax.simulation.rollout import PlantModel, SimConfig, simulate

G = 9.81
F64 = jnp.float64


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


# ----------------------------------------------------------------------------------------------------------
# the end of a bounce sequence


@functools.partial(jax.jit, static_argnames="n")
def _drop(p, s0, c0, w, dt, e, n):
    """n hybrid steps at constant rotor speeds w (no ground): per step the impulse, whether it tautened
    the cable, the mode after it and the energy less the thrust's work, cable_energy - F z_q (J)."""
    thrust = p.thrust_coeff * jnp.sum(w**2)

    def body(carry, _):
        s, c = carry
        s1, c1, _, ev = hybrid_step(p, s, c, lambda tl: w, dt, None, e)
        return (s1, c1), (ev.impulse, ev.went_taut, c1.slack, cable_energy(p, s1, c1) - thrust * s1.pos[2])

    (s, c), rec = jax.lax.scan(body, (s0, c0), None, length=n)
    return s, c, rec, cable_energy(p, s0, c0) - thrust * s0.pos[2]


@pytest.mark.x64
def test_a_bounce_sequence_ends_removing_at_most_half_mu_a_dt_squared():
    """The load dropped on the cable below a level vehicle whose thrust F = m_q g / 2 (both fall; the
    separation's acceleration a = F / m_q = g / 2).  With e = 1/2 the rebounds halve, so a cut-off at
    g dt (= 2 a dt) would end the sequence on a rebound in (a dt, 2 a dt].  The energy less the thrust's
    work changes only at the jerks: the rebounds remove (1 - e^2) mu u^2 / 2 each, the ending, plastic,
    mu u^2 / 2 -- that is mu (e u)^2 / 2 more than a rebound, within mu (a dt)^2 / 2."""
    p = make_params(0.3, dtype=F64)
    m_q, mu, e, dt = 1.0, 0.3 / 1.3, 0.5, 1e-3
    w = plant.hover_rotor_speeds(p) * np.sqrt(0.5 * m_q / 1.3)  # thrust m_q g / 2
    s0 = plant.hover_state(p, pos=(0.0, 0.0, 10.0), dtype=F64)
    s0, c0 = slack_cable_state(s0, jnp.array([0.0, 0.0, 9.6], F64), jnp.zeros(3, F64))  # 0.1 m of slack
    s, c, (imp, taut, slack, energy), e0 = _drop(p, s0, c0, w, dt, e, 1000)
    imp, taut, slack, energy = map(np.asarray, (imp, taut, slack, energy))
    a = 0.5 * G  # F / m_q
    jerks = np.flatnonzero(imp > 0)
    assert np.count_nonzero(taut) == 1 and taut[jerks[-1]], "one sequence, ended by its last jerk"
    assert jerks.size >= 5 and not slack[-1] and not np.any(slack[jerks[-1]:])  # carried from then on
    u_rebounds = imp[jerks[:-1]] / ((1 + e) * mu)
    u_end = imp[jerks[-1]] / mu  # the plastic ending: J = mu u
    np.testing.assert_allclose(u_rebounds[1:] / u_rebounds[:-1], e, rtol=1e-6)  # each rebound e times the last
    assert e * u_end <= a * dt < e * u_rebounds[-1]  # ended at the first rebound within a dt
    loss = float(e0) - energy
    np.testing.assert_allclose(np.diff(loss)[imp[1:] == 0], 0.0, atol=1e-10)  # no loss but at the jerks
    removed = loss[-1] - np.sum(0.5 * (1 - e**2) * mu * np.append(u_rebounds, u_end) ** 2)
    assert removed == pytest.approx(0.5 * mu * (e * u_end) ** 2, rel=1e-6, abs=1e-12)
    assert 0.0 < removed <= 0.5 * mu * (a * dt) ** 2


def _scenario(spec, cable="hybrid", duration=None, gains=None, **cable_kw):
    p = make_params(0.3)
    cp = make_cable_params(**cable_kw)
    mis, s0, c0, rel = scenario_setup(parse_scenario(spec), p, stiffness=cp.stiffness if cable == "elastic" else None)
    duration = duration or mission_duration(mis)
    cfg = SimConfig(dt=1e-3, duration=duration, log_every=10, model=PlantModel(cable=cable, ground=True))
    res = simulate(p, pd_gains() if gains is None else gains, mis, s0, make_pd(), cfg,
                   episodes=episodes(mis, duration), init_cable=c0, release_time=rel, cable_params=cp)
    return mis, rel, _np(res)


def test_a_pickup_with_restitution_one_ends_carried_with_positive_tension():
    """e = 1: the cable chatters (ever faster, ever smaller rebounds, every step ending slack) until a
    rebound falls within a dt; then the load hangs taut.  The logged tension is the chatter's mean pull
    (the interval's impulse / the interval), about m_L g, and m_L g once carried."""
    _, _, res = _scenario("pickup", restitution=1.0)
    log, m = res.log, scenario_metrics(res.log)
    jerks = np.flatnonzero(log.cable_impulse > 0)
    t_end = log.t[jerks[-1]]
    assert t_end < log.t[-1] - 1.0, "the sequence ends"
    carried = log.t > t_end + 0.1
    np.testing.assert_allclose(log.cable_tension[carried], 0.3 * G, rtol=0.02)
    np.testing.assert_allclose(log.cable_tension_peak[carried], 0.3 * G, rtol=0.02)
    np.testing.assert_allclose(log.quad_pos[-1, 2] - log.load_pos[-1, 2], 0.5, atol=1e-3)  # hanging taut
    assert float(m["load_height_end_m"]) > 0.7 and float(m["peak_tension_n"]) > 0.3 * G * 0.98
    assert float(m["slack_fraction"]) < 0.5
    chatter = (log.t > 5.0) & (log.t < t_end - 0.5)  # the load held by the jerks alone
    assert np.all(log.cable_impulse[chatter] > 0)
    dt_log = log.t[1] - log.t[0]
    np.testing.assert_allclose(log.cable_tension[chatter], log.cable_impulse[chatter] / dt_log, rtol=1e-5)
    assert np.mean(log.cable_tension[chatter]) == pytest.approx(0.3 * G, rel=0.03)


# ----------------------------------------------------------------------------------------------------------
# the elastic cable's hanging start


@pytest.mark.parametrize("spec", ["setdown", pytest.param("release:time=2", marks=pytest.mark.slow)])
def test_the_elastic_hanging_start_does_not_ring(spec):
    """At the static stretch the load hangs in equilibrium: with the controller knowing the load (its first
    command holds both) the tension stays at m_L g; with PD knowing only m_q (its first command m_q g) the
    tension swings between m_L g and below the rigid cable's, and the start sets no peak: at most
    1.01 m_L g in the first 0.1 s, peak_tension_n later and within 1 % of the hybrid cable's."""
    duration = 3.0 if spec.startswith("release") else None
    _, _, held = _scenario(spec, "elastic", duration, gains=with_load_estimate(pd_gains(), 0.3))
    first = held.log.t < 0.05
    np.testing.assert_allclose(held.log.cable_tension_peak[first], 0.3 * G, rtol=0.01)
    np.testing.assert_allclose(held.log.cable_tension[first], 0.3 * G, rtol=0.01)
    _, _, el = _scenario(spec, "elastic", duration)
    _, _, hy = _scenario(spec, "hybrid", duration)
    start = float(np.max(el.log.cable_tension_peak[el.log.t < 0.1]))
    peak_el, peak_hy = (float(scenario_metrics(r.log)["peak_tension_n"]) for r in (el, hy))
    assert start <= 0.3 * G * 1.01 and start < peak_el  # (an unstretched start rings to 1.44 m_L g)
    assert peak_el == pytest.approx(peak_hy, rel=0.01)


# ----------------------------------------------------------------------------------------------------------
# the swing metrics of a released load


def test_swing_metrics_count_only_the_attached_phase():
    """A release at 20 s of the square: the detached load falls and lies on the ground while the vehicle
    flies on.  The swing metrics (online, from the log, the scenario's peak swing) are those of the samples
    before the release."""
    mis, rel, res = _scenario("release:time=20", duration=23.0)
    log, m = res.log, res.metrics
    assert rel == 20.0 and float(log.load_pos[-1, 2]) == 0.0  # fell and landed
    eps = episodes(mis, 23.0)
    whole = compute_metrics(log, eps, 0.5)
    attached = compute_metrics(log, eps, 0.5, attached_until=rel)
    before = jax.tree_util.tree_map(lambda x: x[log.t < rel], log)
    assert float(whole["swing_max_deg"]) > 20.0  # the detached load's "cable" is no cable
    for key in ("swing_max_deg", "swing_rms_deg", "t_swing_settle_s"):
        assert float(m[key]) == pytest.approx(float(attached[key]), rel=1e-5, abs=1e-6), key
    assert float(m["swing_max_deg"]) == pytest.approx(float(compute_metrics(before, eps, 0.5)["swing_max_deg"]))
    assert float(m["swing_rms_deg"]) == pytest.approx(float(compute_metrics(before, eps, 0.5)["swing_rms_deg"]),
                                                      rel=1e-5)
    assert float(m["swing_max_deg"]) < 1.0 and float(m["t_swing_settle_s"]) < 5.0
    for key in ("e_max_m", "phi_max_deg", "t_smax_s"):  # the other metrics keep every sample
        assert float(m[key]) == pytest.approx(float(whole[key]), rel=1e-5, abs=1e-6), key
    sm = scenario_metrics(log, release_time=rel)
    assert float(sm["peak_swing_deg"]) < 1.0 < float(scenario_metrics(log)["peak_swing_deg"])
