"""Wind field: deterministic parts (mean, steps, 1 - cosine gusts), the exact discrete Dryden turbulence
(stationary variance, autocorrelation, frame), reproducibility, the MIL-F-8785C low-altitude parameters,
the command-line parser, batching and gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from quadload_jax.model import wind as W
from quadload_jax.model.wind_spec import parse_wind

# ------------------------------------------------------------------------------------ deterministic field


def test_steps_and_gusts_at_chosen_times():
    w = W.make_wind(mean=(1.0, 0.0, 0.0), steps=[(2.0, (0.0, 1.0, 0.0)), (5.0, (0.5, 0.0, -0.2))],
                    gusts=[(10.0, 2.0, (3.0, 0.0, 0.0)), (20.0, 4.0, (0.0, 0.0, 1.5))])
    at = lambda t: np.asarray(W.wind_at(w, t))  # noqa: E731
    np.testing.assert_allclose(at(0.0), [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(at(1.999), [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(at(2.0), [1, 1, 0], atol=1e-6)  # a step acts from its time on
    np.testing.assert_allclose(at(7.0), [1.5, 1, -0.2], atol=1e-6)  # steps are permanent and add
    base = np.array([1.5, 1.0, -0.2])
    np.testing.assert_allclose(at(11.0), base + [3, 0, 0], atol=1e-5)  # gust peak A at t0 + D/2
    np.testing.assert_allclose(at(10.5), base + [1.5, 0, 0], atol=1e-5)  # half-way up: A/2
    np.testing.assert_allclose(at(22.0), base + [0, 0, 1.5], atol=1e-5)
    for t in (9.99, 10.0, 12.0, 12.01, 19.9, 24.0, 30.0):  # zero outside and at both ends
        np.testing.assert_allclose(at(t), base if t > 5 else [1, 1, 0], atol=1e-5)
    # traced time works and is differentiable (slope of the gust at t0 + D/4 is A pi / D)
    dv = jax.grad(lambda t: W.wind_at(w, t)[0])(10.5)
    np.testing.assert_allclose(float(dv), 3.0 * math.pi / 2.0, rtol=1e-5)


def test_calm_and_empty_shapes():
    w = W.calm()
    assert w.step_time.shape == (0,) and w.step_velocity.shape == (0, 3)
    assert w.gust_start.shape == (0,) and w.gust_velocity.shape == (0, 3)
    assert all(leaf.dtype == jnp.float32 for leaf in w)
    np.testing.assert_array_equal(np.asarray(W.wind_at(w, 3.0)), np.zeros(3))
    v = jax.jit(lambda k: _samples(w, k, 20, 0.01))(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(v), np.zeros((20, 3)))  # exactly zero turbulence


@pytest.mark.parametrize("kwargs, match", [
    (dict(mean=(1.0, float("nan"), 0.0)), "mean wind"),
    (dict(mean=(1.0, 0.0)), "mean wind"),
    (dict(steps=[(float("inf"), (1, 0, 0))]), "step 0 time"),
    (dict(steps=[(1.0,)]), "step 0 must be"),
    (dict(gusts=[(1.0, 0.0, (1, 0, 0))]), "gust 0 duration"),
    (dict(gusts=[(1.0, -1.0, (1, 0, 0))]), "gust 0 duration"),
    (dict(turbulence=dict(sigma=(-1, 0, 0), length=(1, 1, 1))), "sigma"),
    (dict(turbulence=dict(sigma=(1, 1, 1), length=(1, -1, 1))), "length"),
    (dict(turbulence=dict(sigma=(1, 1, 1), length=(1, 0, 1))), "length"),
    (dict(turbulence=dict(sigma=(1, 1, 1), length=(1, 1, 1), airspeed_min=0.0)), "airspeed_min"),
    (dict(turbulence=dict(sigma=(1, 1, 1))), "keys"),
    (dict(turbulence=dict(sigma=(1, 1, 1), length=(1, 1, 1), spam=1)), "keys"),
])
def test_make_wind_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match) as err:
        W.make_wind(**kwargs)
    assert "\n" not in str(err.value)


# ------------------------------------------------------------------------------------------- discretisation

P_CASCADE = np.array([[1.0, 0.5], [0.5, 0.5]])


@pytest.mark.parametrize("h", [1e-5, 1e-3, 0.01, 0.3, 0.5, 0.7, 2.0, 20.0, 1e4])
def test_cascade_step_preserves_stationary_covariance_float32(h):
    a, l11, l21, l22 = (float(v) for v in W.cascade_factors(jnp.asarray(h, jnp.float32)))
    phi = a * np.array([[1.0, 0.0], [h, 1.0]])
    lo = np.array([[l11, 0.0], [l21, l22]])
    np.testing.assert_allclose(phi @ P_CASCADE @ phi.T + lo @ lo.T, P_CASCADE, atol=2e-7)
    assert l22 > 0 and np.isfinite(l22)
    # the z2 innovation (l22^2 ~ h^3/6 for small h) stays accurate in float32: float64 series reference
    x = 2.0 * min(h, 50.0)
    if x < 1:
        lower = lambda n: np.exp(-x) * sum(x**k / math.factorial(k) for k in range(n, n + 30))  # noqa: E731
    else:
        lower = lambda n: 1 - np.exp(-x) * sum(x**k / math.factorial(k) for k in range(n))  # noqa: E731
    q11, q12, q22 = -np.expm1(-x), 0.5 * lower(2), 0.5 * lower(3)
    np.testing.assert_allclose([l11, l21, l22], [math.sqrt(q11), q12 / math.sqrt(q11),
                                                 math.sqrt((q11 * q22 - q12**2) / q11)], rtol=2e-6)


@pytest.mark.x64
@pytest.mark.parametrize("h", [1e-4, 0.05, 0.499, 0.5, 0.501, 1.0, 4.0])
def test_cascade_noise_equals_van_loan(h):
    """The closed-form discrete noise covariance is the exact integral (Van Loan's matrix exponential)."""
    a_c = np.array([[-1.0, 0.0], [1.0, -1.0]])
    bb = np.array([[2.0, 0.0], [0.0, 0.0]])
    m = scipy.linalg.expm(np.block([[-a_c, bb], [np.zeros((2, 2)), a_c.T]]) * h)
    phi_ref = m[2:, 2:].T
    q_ref = phi_ref @ m[:2, 2:]
    a, l11, l21, l22 = (float(v) for v in W.cascade_factors(jnp.asarray(h)))
    np.testing.assert_allclose(a * np.array([[1.0, 0.0], [h, 1.0]]), phi_ref, rtol=1e-12, atol=1e-14)
    lo = np.array([[l11, 0.0], [l21, l22]])
    np.testing.assert_allclose(lo @ lo.T, q_ref, rtol=1e-10, atol=1e-18)


def test_init_draws_the_stationary_distribution():
    """No start-up transient: the initial states have the stationary covariance (1; P; P), 4-sigma bounds."""
    n = 20_000
    wind = W.make_wind(mean=(5.0, 0.0, 0.0), turbulence=dict(sigma=SIGMA, length=LENGTH))  # T = 2, 0.8, 0.4 s
    s = jax.jit(jax.vmap(lambda k: W.turbulence_init(wind, k)))(jax.random.split(jax.random.PRNGKey(5), n))
    z = np.column_stack([np.asarray(s.u), np.asarray(s.v), np.asarray(s.w)]).astype(np.float64)
    expected = scipy.linalg.block_diag([[1.0]], P_CASCADE, P_CASCADE)
    cov = z.T @ z / n
    sd = np.sqrt((expected**2 + np.outer(np.diag(expected), np.diag(expected))) / n)  # Gaussian sampling sd
    assert np.all(np.abs(cov - expected) < 4 * sd), cov
    # one long step (h = dt/T = 0.5, 1.25, 2.5) keeps that covariance: the discrete noise is exact, not Euler's
    step = jax.jit(jax.vmap(lambda st, k: W.turbulence_step(wind, st, k, 1.0)))
    s1 = step(s, jax.random.split(jax.random.PRNGKey(6), n))
    z1 = np.column_stack([np.asarray(s1.u), np.asarray(s1.v), np.asarray(s1.w)]).astype(np.float64)
    assert np.all(np.abs(z1.T @ z1 / n - expected) < 4 * sd), z1.T @ z1 / n
    assert abs(np.mean(z1[:, 0] * z[:, 0]) - math.exp(-0.5)) < 4 / math.sqrt(n)  # lag-one correlation of u


# ----------------------------------------------------------------------------------- turbulence statistics

SIGMA = (2.0, 0.5, 1.0)
LENGTH = (10.0, 4.0, 2.0)
MEAN = (3.0, 4.0, 0.0)  # |mean| = 5 m/s -> T = (2, 0.8, 0.4) s; u along (0.6, 0.8, 0)
DT, N, RUNS = 0.01, 200_000, 4


def _samples(wind, key, n, dt):
    """(n, 3) world-frame turbulence velocities of one run (start drawn from the stationary law)."""
    k0, k1 = jax.random.split(key)

    def body(s, k):
        s = W.turbulence_step(wind, s, k, dt)
        return s, W.turbulence_velocity(wind, s)

    return jax.lax.scan(body, W.turbulence_init(wind, k0), jax.random.split(k1, n))[1]


@pytest.fixture(scope="module")
def long_run():
    wind = W.make_wind(mean=MEAN, turbulence=dict(sigma=SIGMA, length=LENGTH))
    keys = jax.random.split(jax.random.PRNGKey(42), RUNS)
    v = jax.jit(jax.vmap(lambda k: _samples(wind, k, N, DT)))(keys)
    frame = np.array([[0.6, 0.8, 0.0], [-0.8, 0.6, 0.0], [0.0, 0.0, 1.0]])  # rows: u, v, w directions
    return np.einsum("cj,rnj->rnc", frame, np.asarray(v, dtype=np.float64))  # (runs, n, channel)


def _rho(channel, lag_steps):
    t = np.array(LENGTH) / 5.0
    r = np.abs(lag_steps) * DT / t[channel]
    return np.exp(-r) if channel == 0 else np.exp(-r) * (1 - r / 2)


def _m2_sd(channel):
    """Standard deviation of the pooled mean of x^2 / sigma^2 for a Gaussian process with correlation rho."""
    k = np.arange(1, N)
    s = 1 + 2 * np.sum((1 - k / N) * _rho(channel, k) ** 2)
    return math.sqrt(2 * s / (RUNS * N))


def _bartlett_sd(channel, lag):
    """Bartlett's large-sample standard deviation of the autocorrelation estimate at ``lag`` steps."""
    m = np.arange(-40 * lag, 40 * lag + 1)
    r = lambda x: _rho(channel, x)  # noqa: E731
    s = np.sum(r(m) ** 2 + r(m + lag) * r(m - lag) - 4 * r(lag) * r(m) * r(m - lag) + 2 * r(lag) ** 2 * r(m) ** 2)
    return math.sqrt(s / (RUNS * N))


@pytest.mark.parametrize("channel", [0, 1, 2])
def test_stationary_variance_in_the_mean_wind_frame(long_run, channel):
    """Variance along the mean wind is sigma_u^2, across it sigma_v^2, vertical sigma_w^2 (4-sigma bounds
    from the correlation time), and the channels are uncorrelated."""
    x = long_run[:, :, channel]
    ratio = np.mean(x**2) / SIGMA[channel] ** 2
    bound = 4 * _m2_sd(channel)
    assert abs(ratio - 1) < bound, (channel, ratio, bound)
    other = long_run[:, :, (channel + 1) % 3]
    corr = np.mean(x * other) / (SIGMA[channel] * SIGMA[(channel + 1) % 3])
    assert abs(corr) < 4 * math.sqrt(_m2_sd(channel) * _m2_sd((channel + 1) % 3)), corr
    assert abs(np.mean(x)) < 4 * SIGMA[channel] * math.sqrt(_m2_sd(channel)), np.mean(x)


@pytest.mark.parametrize("channel, tau, expected", [
    (0, 2.0, math.exp(-1)),  # u: exp(-tau/T) at tau = T_u
    (1, 0.8, 0.5 * math.exp(-1)),  # v: exp(-r)(1 - r/2): e^-1 / 2 at tau = T_v
    (1, 1.6, 0.0),  # ... and its zero crossing at 2 T_v (a first-order filter would give e^-2 = 0.135)
    (2, 0.4, 0.5 * math.exp(-1)),
])
def test_autocorrelation(long_run, channel, tau, expected):
    lag = int(round(tau / DT))
    x = long_run[:, :, channel]
    r = np.sum(x[:, :-lag] * x[:, lag:]) / np.sum(x[:, :-lag] ** 2)
    bound = 4 * _bartlett_sd(channel, lag)
    assert abs(r - expected) < bound, (channel, tau, r, expected, bound)
    assert bound < 0.05


def test_frame_follows_the_mean_wind():
    turb = dict(sigma=(1.0, 2.0, 3.0), length=(5.0, 5.0, 5.0))
    s = W.TurbulenceState(u=jnp.asarray(1.0), v=jnp.asarray([1.0, 0.0]), w=jnp.asarray([1.0, 0.0]))
    g = math.sqrt(1.5)
    for mean, u_dir in [((3.0, 4.0, 0.0), (0.6, 0.8)), ((-2.0, 0.0, 1.0), (-1.0, 0.0)), ((0.0, 0.0, 2.0), (1.0, 0.0))]:
        w = W.make_wind(mean=mean, turbulence=turb)
        v = np.asarray(W.turbulence_velocity(w, s))
        ux, uy = u_dir
        expected = np.array([ux, uy, 0.0]) * 1.0 + np.array([-uy, ux, 0.0]) * 2.0 * g + np.array([0, 0, 3.0 * g])
        np.testing.assert_allclose(v, expected, atol=1e-6)


def test_same_key_bit_identical_different_keys_differ():
    wind = W.make_wind(mean=(2.0, 0.0, 0.0), turbulence=W.dryden_low_altitude(1.5, W.W20_LIGHT))
    run = jax.jit(lambda k: _samples(wind, k, 500, 0.01))
    a, b = run(jax.random.PRNGKey(7)), run(jax.random.PRNGKey(7))
    c = run(jax.random.PRNGKey(8))
    assert np.array_equal(np.asarray(a), np.asarray(b))
    assert not np.any(np.asarray(a) == np.asarray(c))


# --------------------------------------------------------------------------------------- Dryden parameters


@pytest.mark.parametrize("h_m, w20", [(1.5, W.W20_LIGHT), (30.0, W.W20_MODERATE), (150.0, W.W20_SEVERE), (0.0, 5.0)])
def test_dryden_low_altitude_by_hand(h_m, w20):
    h = max(h_m / 0.3048, 10.0)  # ft, clamped to 10 ft
    l_uv = h / (0.177 + 0.000823 * h) ** 1.2 * 0.3048
    s_w = 0.1 * w20
    s_uv = s_w / (0.177 + 0.000823 * h) ** 0.4
    p = W.dryden_low_altitude(h_m, w20)
    np.testing.assert_allclose(p["sigma"], [s_uv, s_uv, s_w], rtol=1e-12)
    np.testing.assert_allclose(p["length"], [l_uv, l_uv, h * 0.3048], rtol=1e-12)


def test_dryden_constants_and_known_values():
    np.testing.assert_allclose([W.W20_LIGHT, W.W20_MODERATE, W.W20_SEVERE], [7.7167, 15.4333, 23.15], atol=1e-4)
    p = W.dryden_low_altitude(1.5, W.W20_LIGHT)  # clamped to 10 ft: L_u = 75.6 ft, sigma_u = 1.52 sigma_w
    np.testing.assert_allclose(p["length"], [23.04, 23.04, 3.048], rtol=1e-3)
    np.testing.assert_allclose(p["sigma"][2], 0.77167, rtol=1e-4)
    np.testing.assert_allclose(p["sigma"][0] / p["sigma"][2], 0.18523 ** -0.4, rtol=1e-4)
    jp = W.dryden_low_altitude(jnp.asarray(1.5), jnp.asarray(W.W20_LIGHT))  # traceable
    np.testing.assert_allclose(np.asarray(jp["length"]), p["length"], rtol=1e-5)
    for bad in [(-1.0, 5.0), (400.0, 5.0), (1.5, -1.0), (float("nan"), 5.0)]:
        with pytest.raises(ValueError):
            W.dryden_low_altitude(*bad)


# ----------------------------------------------------------------------------------------------- parsing


def _assert_wind_equal(a, b):
    for name, x, y in zip(W.Wind._fields, a, b):
        assert np.shape(x) == np.shape(y), name
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, err_msg=name)


def test_parse_wind_round_trips():
    _assert_wind_equal(parse_wind("calm"), W.calm())
    _assert_wind_equal(parse_wind("4.5"), W.make_wind(mean=(4.5, 0, 0)))
    _assert_wind_equal(parse_wind(" const:1,-2,0.5 "), W.make_wind(mean=(1, -2, 0.5)))
    light = W.dryden_low_altitude(1.5, W.W20_LIGHT)
    _assert_wind_equal(parse_wind("const:3,0,0+gust:20,2,2,0,0+dryden:light"),
                       W.make_wind(mean=(3, 0, 0), gusts=[(20, 2, (2, 0, 0))], turbulence=light))
    _assert_wind_equal(parse_wind("dryden:moderate"),  # mean W20 along +x when no mean term is given
                       W.make_wind(mean=(W.W20_MODERATE, 0, 0), turbulence=W.dryden_low_altitude(1.5, W.W20_MODERATE)))
    _assert_wind_equal(parse_wind("dryden:6+step:5,0,1,0+step:8,1,0,0"),
                       W.make_wind(mean=(6, 0, 0), steps=[(5, (0, 1, 0)), (8, (1, 0, 0))],
                                   turbulence=W.dryden_low_altitude(1.5, 6.0)))
    _assert_wind_equal(parse_wind("const:1e+1,0,0+dryden:severe"),  # exponents are not term separators
                       W.make_wind(mean=(10, 0, 0), turbulence=W.dryden_low_altitude(1.5, W.W20_SEVERE)))
    w = parse_wind("2+gust:1,2,0,0,1")
    np.testing.assert_allclose(np.asarray(W.wind_at(w, 2.0)), [2, 0, 1], atol=1e-6)


@pytest.mark.parametrize("text, term", [
    ("", None), ("breeze", "breeze"), ("const:1,2", "const:1,2"), ("const:1,x,3", "const:1,x,3"),
    ("const:nan,0,0", "const:nan,0,0"), ("inf", "inf"), ("step:1,2,3", "step:1,2,3"),
    ("gust:1,0,1,1,1", "gust:1,0,1,1,1"), ("gust:1,-2,1,1,1", "gust:1,-2,1,1,1"), ("dryden:extreme", "dryden:extreme"),
    ("dryden:-3", "dryden:-3"), ("calm+3", "calm"), ("3+const:1,0,0", "const:1,0,0"),
    ("dryden:light+dryden:severe", "dryden:severe"), ("const:1,0,0+", ""),
])
def test_parse_wind_errors_name_the_term(text, term):
    with pytest.raises(ValueError) as err:
        parse_wind(text)
    msg = str(err.value)
    assert "\n" not in msg
    if term is not None:
        assert repr(term) in msg, msg


# -------------------------------------------------------------------------------------- batching, gradients


def test_with_mean_speed_and_vmap_equals_loop():
    base = W.make_wind(mean=(3.0, 4.0, 1.0), turbulence=dict(sigma=SIGMA, length=LENGTH))
    np.testing.assert_allclose(np.asarray(W.with_mean_speed(base, 10.0).mean), [6, 8, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(W.with_mean_speed(W.calm(), 2.0).mean), [2, 0, 0], atol=1e-6)
    with pytest.raises(ValueError):
        W.with_mean_speed(base, -1.0)
    speeds = [0.0, 0.5, 0.8, 2.0, 7.0]
    winds = jax.vmap(lambda s: W.with_mean_speed(base, s))(jnp.asarray(speeds))
    assert winds.mean.shape == (5, 3) and winds.turb_sigma.shape == (5, 3)
    key = jax.random.PRNGKey(3)
    run = lambda w: _samples(w, key, 300, 0.01)  # noqa: E731
    batched = np.asarray(jax.jit(jax.vmap(run))(winds))
    one_run = jax.jit(run)
    for i, s in enumerate(speeds):
        one = np.asarray(one_run(W.with_mean_speed(base, s)))
        np.testing.assert_allclose(batched[i], one, rtol=1e-5, atol=1e-6)
    # the airspeed floor makes speeds 0.5 and 0.8 (< airspeed_min = 1) the same turbulence process ...
    np.testing.assert_allclose(batched[1], batched[2], rtol=1e-5, atol=1e-6)
    assert not np.allclose(batched[3], batched[4])  # ... and faster speeds different ones
    # zero speed loses the direction: the frame falls back to +x, the same process rotated
    np.testing.assert_allclose(np.linalg.norm(batched[0][:, :2], axis=1), np.linalg.norm(batched[1][:, :2], axis=1),
                               rtol=1e-5, atol=1e-6)
    assert not np.allclose(batched[0], batched[1])


def _loss(wind, key):
    """A smooth function of 50 steps of the total wind (mean + steps + gusts + turbulence)."""

    def body(carry, k):
        s, t = carry
        s = W.turbulence_step(wind, s, k, 0.01)
        v = W.wind_velocity(wind, t, s)
        return (s, t + 0.01), v

    v = jax.lax.scan(body, (W.turbulence_init(wind, key), jnp.asarray(0.0)), jax.random.split(key, 50))[1]
    return jnp.sum(v**2 + v)


_GRAD = jax.jit(jax.grad(_loss))


@pytest.mark.parametrize("sigma, mean", [((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), (SIGMA, MEAN),
                                         ((1.0, 0.0, 2.0), (0.0, 0.0, 0.0))])
def test_gradients_finite(sigma, mean):
    """Every leaf's gradient is finite, also at zero sigma and zero mean wind; d/dsigma is the unit-variance
    state, nonzero even at sigma = 0."""
    wind = W.make_wind(mean=mean, steps=[(0.2, (0.0, 1.0, 0.0))], gusts=[(0.1, 0.3, (1.0, 0.0, 0.0))],
                       turbulence=dict(sigma=sigma, length=LENGTH))
    g = _GRAD(wind, jax.random.PRNGKey(0))
    for name, leaf in zip(W.Wind._fields, g):
        assert np.all(np.isfinite(np.asarray(leaf))), (name, leaf)
    assert np.all(np.asarray(g.turb_sigma) != 0)
    assert np.all(np.asarray(g.gust_velocity) != 0) and np.all(np.asarray(g.mean) != 0)
    on = np.asarray(sigma) > 0  # a scale length matters only where its channel has an intensity
    assert np.all(np.asarray(g.turb_length)[on] != 0) and np.all(np.asarray(g.turb_length)[~on] == 0)
