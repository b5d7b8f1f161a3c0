"""Surrogates: bias bounds of the smooth blocks, exactness at zero temperature against the true metrics
(on real closed-loop logs and on hand-made signals), convergence as the temperature goes to zero, finite
gradients.

Every check here is a precision bound (exact to 1e-8 at zero temperature, bias bounds to 1e-12), so the
module runs in float64."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.simulation import metrics as M
from quadload_jax.model import plant
from quadload_jax.tune import surrogates as S
from quadload_jax.missions.square import square_mission
from quadload_jax.model.params import make_params
from quadload_jax.controllers.registry import get_controller
from quadload_jax.simulation.rollout import Log, SimConfig, simulate

pytestmark = pytest.mark.x64

TOL = 1e-9  # exactness of the zero-temperature surrogates (float64)
DURATION = 17.5  # one edge plus 2.5 s: two pitch episodes, six relative-tilt windows
CFG = SimConfig(duration=DURATION)


def _run(name, **opts):
    p = make_params(0.3, dtype=jnp.float64)
    m = square_mission(dtype=jnp.float64)
    c, g = get_controller(name, dtype=jnp.float64, **opts)
    res = simulate(p, g, m, plant.hover_state(p, m.start, 0.0), c, CFG)
    return p, m, res.log


@pytest.fixture(scope="module")
def runs():
    # A module fixture is built before the per-test x64 marker applies: turn float64 on for it.
    with jax.enable_x64(True):
        out = {"pd": _run("pd"), "smc_sat": _run("smc", switching="sat"), "smc_sign": _run("smc", switching="sign")}
    assert all(log.quad_pos.dtype == jnp.float64 for _, _, log in out.values())
    return out


_surrogates = jax.jit(S.surrogate_metrics, static_argnames=("windows", "band_deg", "temps"))
_true_metrics = jax.jit(M.compute_metrics, static_argnames=("episodes", "band_deg"))
_paper_times = jax.jit(S._paper_times, static_argnames=("wins", "band", "dt", "t_a", "t_x"))
_last_exits = jax.jit(S._last_exit_times, static_argnames=("wins", "band", "dt", "t_a", "t_x"))
HARD = S.Temperatures(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def _windows(m, log):
    return S.windows_for(m, log.t.shape[0], CFG.dt, CFG.log_every, CFG.duration)


def _true(p, m, log):
    return _true_metrics(log, episodes=M.episodes(m, CFG.duration), cable_length=p.cable_length, gravity=p.gravity)


PAIRS = (("e_max", "e_max_m"), ("e_z_max", "e_max_z_m"), ("t_smax", "t_smax_s"),
         ("t_settle_rel", "t_settle_rel_s"), ("t_settle_exit", "t_settle_exit_s"))


# ---------------------------------------------------------------------------------------------------
# Smooth building blocks
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 7, 1000])
@pytest.mark.parametrize("temp", [1e-3, 0.1, 2.0])
def test_soft_max_bias_bounds(n, temp):
    x = jnp.asarray(np.random.default_rng(n).normal(size=n))
    hi, lo = float(jnp.max(x)), float(jnp.min(x))
    sm, smin = float(S.soft_max(x, temp)), float(S.soft_min(x, temp))
    assert hi - 1e-12 <= sm <= hi + temp * math.log(n) + 1e-12
    assert lo - temp * math.log(n) - 1e-12 <= smin <= lo + 1e-12
    assert float(S.soft_max(x, 0.0)) == hi
    # Equal values: the upper bound is attained.
    assert abs(float(S.soft_max(jnp.zeros(n), temp)) - temp * math.log(n)) < 1e-12


def test_cumulative_soft_extrema_match_brute_force():
    x = jnp.asarray(np.random.default_rng(1).normal(size=50))
    temp = 0.3
    pre = np.asarray(S.cum_soft_max(x, temp))
    suf = np.asarray(S.cum_soft_max(x, temp, reverse=True))
    pmin = np.asarray(S.cum_soft_min(x, temp))
    xn = np.asarray(x)
    lse = lambda v: temp * np.log(np.sum(np.exp(v / temp)))  # noqa: E731  (brute force, NumPy)
    for j in range(50):
        np.testing.assert_allclose(pre[j], lse(xn[: j + 1]), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(suf[j], lse(xn[j:]), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(pmin[j], -lse(-xn[: j + 1]), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(S.cum_soft_max(x, 0.0)), np.maximum.accumulate(np.asarray(x)))
    np.testing.assert_array_equal(np.asarray(S.cum_soft_min(x, 0.0, reverse=True)),
                                  np.minimum.accumulate(np.asarray(x)[::-1])[::-1])


def test_hinge_and_indicator():
    x = jnp.linspace(-1.0, 1.0, 41)
    for temp in (0.3, 0.01):
        h = np.asarray(S.hinge(x, temp))
        r = np.maximum(np.asarray(x), 0.0)
        assert np.all(h >= r - 1e-15) and np.all(h <= r + temp * math.log(2) + 1e-15)
    np.testing.assert_array_equal(np.asarray(S.indicator(x, 0.0)), (np.asarray(x) > 0).astype(float))
    assert float(S.indicator(jnp.asarray(0.05), 1e-4)) > 1 - 1e-12


# ---------------------------------------------------------------------------------------------------
# Exact at zero temperature; converging as T -> 0
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("run", ["pd", "smc_sat", "smc_sign"])
def test_zero_temperature_equals_true_metrics(runs, run):
    p, m, log = runs[run]
    true = _true(p, m, log)
    hard = _surrogates(log, windows=_windows(m, log), params=p, temps=HARD)
    for sur, name in PAIRS:
        assert abs(float(hard[sur]) - float(true[name])) <= 1e-8, (sur, float(hard[sur]), float(true[name]))
    # Not vacuous: these logs have settling times that are neither 0 nor censored everywhere.
    if run == "pd":
        assert 0.5 < float(true["t_smax_s"]) < 2.0 and 0 < float(true["t_settle_rel_s"])
    if run == "smc_sign":  # chattering: the relative tilt never settles
        assert float(true["t_settle_rel_s"]) > 2.0
    assert float(hard["tilt_penalty"]) == 0.0 and float(hard["saturation_penalty"]) == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("run", ["pd", "smc_sat", "smc_sign"])
def test_surrogates_approach_true_metrics_as_temperature_goes_to_zero(runs, run):
    p, m, log = runs[run]
    true = _true(p, m, log)
    w = _windows(m, log)
    n = log.t.shape[0]
    errs = {sur: [] for sur, _ in PAIRS}
    factors = (1.0, 0.1, 0.01, 1e-3, 1e-4)
    for f in factors:
        temps = S.Temperatures().scaled(f)
        soft = _surrogates(log, windows=w, params=p, temps=temps)
        for sur, name in PAIRS:
            errs[sur].append(abs(float(soft[sur]) - float(true[name])))
        # The documented bias bound of the soft e_max.
        d = float(soft["e_max"]) - float(true["e_max_m"])
        assert -1e-12 <= d <= temps.e_max_m * math.log(n) + 1e-9
    for sur, e in errs.items():
        assert e[-1] <= 1e-3, (sur, e)  # within a tenth of a log sample (10 ms) or 1 mm
        assert e[-1] <= e[0] + 1e-12, (sur, e)


# ---------------------------------------------------------------------------------------------------
# Hand-made signals against metrics.py's own window functions
# ---------------------------------------------------------------------------------------------------

DT = 0.01


def _paper_both(y, band=0.2, temps=(0.0, 0.0)):
    """(surrogate, metrics._paper_time) of one window covering the whole signal y (deg)."""
    t = jnp.arange(y.shape[0]) * DT
    t1 = float(y.shape[0] * DT)
    win = S.Window(0, y.shape[0], 0.0, t1)
    sur = float(_paper_times(jnp.asarray(y)[None], wins=((0, win),), band=band, dt=DT, t_a=temps[0],
                             t_x=temps[1])[0])
    ref = float(jax.jit(M._paper_time, static_argnums=(2, 3))(t, jnp.asarray(y), (0.0, t1), band))
    return sur, ref


def test_paper_time_hand_made_signals():
    n = 200
    cases = {
        "never leaves": (np.full(n, 0.1), 0.0),
        "censored": (np.full(n, 0.3), n * DT),
    }
    y = np.full(n, 0.1)
    y[20:60] = np.linspace(0.21, 0.3, 40)  # peak at 59
    y[60:90] = 0.25  # stays above after the peak until 89
    cases["re-entry after the peak"] = (y.copy(), 0.90)
    y2 = y.copy()
    y2[120:140] = 0.28  # a re-exit after re-entry does not count (first re-entry after the peak)
    cases["re-exit ignored"] = (y2, 0.90)
    y3 = np.full(n, 0.1)
    y3[10:30] = 0.25  # a first hump, back inside at 30 ...
    y3[50:70] = 0.35  # ... then the global peak at 50; back inside at 70
    cases["two humps"] = (y3, 0.70)
    for name, (sig, expected) in cases.items():
        sur, ref = _paper_both(sig)
        assert abs(ref - expected) < TOL, (name, ref, expected)  # the true implementation
        assert abs(sur - ref) < TOL, (name, sur, ref)  # the surrogate at T = 0
        soft, _ = _paper_both(sig, temps=(1e-5, 1e-6))
        assert abs(soft - ref) < 1e-6, (name, soft, ref)


def test_last_exit_hand_made_signals():
    n = 150
    t = jnp.arange(n) * DT
    y = np.full(n, 0.05)
    y[30:40] = 0.3
    y[70] = 0.25  # last outside sample at 70 -> settled at 0.71
    win = S.Window(0, n, 0.0, n * DT)
    for sig, expected in ((y, 0.71), (np.full(n, 0.05), 0.0), (np.full(n, 0.3), n * DT)):
        ref = float(jax.jit(M._last_exit_time, static_argnums=(2, 3))(t, jnp.asarray(sig), (0.0, n * DT), 0.2))
        sur = float(_last_exits(jnp.asarray(sig)[None], wins=((0, win),), band=0.2, dt=DT, t_a=0.0, t_x=0.0)[0])
        soft = float(_last_exits(jnp.asarray(sig)[None], wins=((0, win),), band=0.2, dt=DT, t_a=1e-5,
                                 t_x=1e-6)[0])
        assert abs(ref - expected) < TOL and abs(sur - ref) < TOL and abs(soft - ref) < 1e-6


# ---------------------------------------------------------------------------------------------------
# Penalties
# ---------------------------------------------------------------------------------------------------


def _log(n, **fields):
    shapes = dict(quad_pos=(3,), quad_vel=(3,), euler=(3,), body_rates=(3,), cable=(2,), cable_rate=(2,),
                  load_pos=(3,), load_vel=(3,), controls=(4,), controls_cmd=(4,), rotor_speeds=(4,), ref_pos=(3,),
                  ref_vel=(3,), ref_acc=(3,), desired_euler=(3,))
    full = {k: jnp.zeros((n,) + shapes.get(k, ())) for k in Log._fields}  # other fields: scalars per sample
    full.update({k: jnp.asarray(v) for k, v in fields.items()})
    return Log(**full)


def test_tilt_penalty_approaches_relu_squared():
    n = 100
    euler = np.zeros((n, 3))
    euler[:, 0] = np.radians(0.3)
    euler[40, 1] = -np.radians(7.5)
    log = _log(n, euler=euler)
    true = float(S.true_tilt_excess(log))
    assert abs(true - (1.5 / 6.0) ** 2) < 1e-9
    errs = [abs(float(S.tilt_penalty(log, temperature=T)) - true) for T in (0.1, 0.01, 1e-4)]
    assert errs[-1] < 1e-5 and errs[-1] < errs[0]
    calm = _log(n, euler=np.where(np.arange(n)[:, None] >= 0, np.radians(0.3), 0.0) * np.ones((n, 3)))
    assert float(S.tilt_penalty(calm)) < 1e-30 and float(S.true_tilt_excess(calm)) == 0.0


def test_saturation_penalty_approaches_true_excess(runs):
    p = make_params(0.3, dtype=jnp.float64)
    f_max = float(p.thrust_coeff * p.rotor_speed_max**2)
    n = 50
    cmd = np.zeros((n, 4))
    cmd[:, 0] = 4 * 3.0  # 3 N per rotor: inside
    cmd[10, 0] = 4 * (f_max + 0.2)  # every rotor 0.2 N above its limit
    cmd[20, 1] = 2 * 3.5  # roll pair: rotor 1 at -0.5 N, rotor 3 at 6.5 N
    log = _log(n, controls_cmd=cmd)
    forces = np.asarray(S.rotor_forces_cmd(log, p))
    over = max(forces.max() - f_max, 0.0)
    under = max(-forces.min(), 0.0)
    true = float(S.true_saturation_excess(log, p))
    assert abs(true - ((over / f_max) ** 2 + (under / f_max) ** 2)) < 1e-12 and over > 0 and under > 0
    assert abs(float(S.saturated_fraction(log, p)) - 2 / n) < 1e-12
    errs = [abs(float(S.saturation_penalty(log, p, T)) - true) for T in (0.1, 0.01, 1e-4)]
    assert errs[-1] < 1e-5 and errs[-1] < errs[0]
    # The real PD log: no commanded saturation, the smooth penalty is negligible.
    _, _, pd_log = runs["pd"]
    assert float(S.true_saturation_excess(pd_log, p)) == 0.0 and float(S.saturation_penalty(pd_log, p)) < 1e-20


def test_surrogate_gradients_are_finite(runs):
    p, m, log = runs["pd"]
    w = _windows(m, log)

    def total(euler, pos):
        lg = log._replace(euler=euler, quad_pos=pos)
        return sum(v for v in S.surrogate_metrics(lg, w, p).values())

    ge, gp = jax.jit(jax.grad(total, argnums=(0, 1)))(log.euler, log.quad_pos)
    assert np.all(np.isfinite(np.asarray(ge))) and np.all(np.isfinite(np.asarray(gp)))
    # The first sample has zero tracking error (sqrt(0) guarded) and the gradient is not all zero.
    assert float(jnp.abs(log.ref_pos[0] - log.quad_pos[0]).max()) == 0.0
    assert float(jnp.abs(ge).sum()) > 0 and float(jnp.abs(gp).sum()) > 0
