"""Actuation: the attitude-priority mixer (``rotors.mix_priority``, ``rotors.mix_with``) and the rotor speed
dynamics (``rotors.motor_speed``).

The mixer's properties are checked on a few thousand random commands (many near and beyond the rotor
limits) in the float32 default with float32 tolerances, against a NumPy float64 statement of the rule and,
on a subset, against a lexicographic linear program (scipy).  The motor model's precision checks (agreement
with a numerical ODE solution, gradients against finite differences) run in float64 (``x64``)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linprog

from quadload_jax.model.params import make_params
from quadload_jax.model.rotors import (
    MIXERS,
    inputs_to_rotor_forces,
    mix,
    mix_priority,
    mix_with,
    motor_speed,
    rotor_forces_to_inputs,
)

SIGNS = np.array([1.0, -1.0, 1.0, -1.0])  # s_i: the yaw part's sign on rotor i


def f_max_of(params):
    return float(params.thrust_coeff) * float(params.rotor_speed_max) ** 2


def yaw_ratio(params):
    return float(params.drag_coeff) / float(params.thrust_coeff)  # c = d/b, m


def random_commands(params, n, seed):
    """(n, 4) float32 commands: a quarter well inside the limits, a quarter just inside/outside them, a quarter
    with roll/pitch feasible and yaw often not, the rest far beyond (U1 from below zero to above 4 F_max,
    roll/pitch pairs up to 2 F_max, yaw up to 1.5x its limit)."""
    rng = np.random.RandomState(seed)
    fm, c = f_max_of(params), yaw_ratio(params)
    k = n // 4
    # well inside: hover-like
    inside = np.stack(
        [rng.uniform(1.0, 3.0, k) * 4, rng.uniform(-0.5, 0.5, k), rng.uniform(-0.5, 0.5, k),
         rng.uniform(-0.3, 0.3, k) * 4 * c],
        axis=-1,
    )
    # near the boundary: a feasible command pushed outwards or inwards by up to 3 %
    q = rng.uniform(0.0, fm, k)
    room = np.minimum(q, fm - q)
    u2, u3 = rng.uniform(-1, 1, (2, k)) * 2 * room
    y_room = np.maximum(room - (np.abs(u2) + np.abs(u3)) / 4, 0.0) / 2 * rng.uniform(0.0, 2.0, k)
    y = np.sign(rng.uniform(-1, 1, k)) * y_room
    near = np.stack([4 * q, u2, u3, 4 * c * y], axis=-1) * rng.uniform(0.97, 1.03, (k, 1))
    # roll/pitch within reach, yaw often not
    yaw = np.stack(
        [rng.uniform(0.0, 4.0, k) * fm, rng.uniform(-0.8, 0.8, k) * fm, rng.uniform(-0.8, 0.8, k) * fm,
         rng.uniform(-1.0, 1.0, k) * 4 * c * fm],
        axis=-1,
    )
    # far beyond
    m = n - 3 * k
    far = np.stack(
        [rng.uniform(-0.3, 1.3, m) * 4 * fm, rng.uniform(-2, 2, m) * fm, rng.uniform(-2, 2, m) * fm,
         rng.uniform(-1.5, 1.5, m) * 2 * c * fm],
        axis=-1,
    )
    return np.concatenate([inside, near, yaw, far]).astype(np.float32)


def expected_rule(params, cmd):
    """The priority rule in NumPy float64 (written from its statement, not from the module): the delivered
    (U2, U3), yaw part y', collective q' for commands (n, 4), and the float margins of each decision."""
    cmd = np.asarray(cmd, np.float64)
    fm, c = f_max_of(params), yaw_ratio(params)
    u1, u2, u3, u4 = cmd.T
    y = u4 / (4 * c)
    two_h = np.maximum(np.abs(u2), np.abs(u3))
    scale = np.where(two_h > fm, fm / np.where(two_h > 0, two_h, 1.0), 1.0)
    u2p, u3p = u2 * scale, u3 * scale
    a, b = np.abs(u2p) / 2, np.abs(u3p) / 2
    y_max = np.where(two_h > fm, 0.0, np.maximum(fm - a - b, 0.0) / 2)
    yp = np.sign(y) * np.minimum(np.abs(y), y_max)
    offsets = np.stack([-u2p / 2 + yp, -u3p / 2 - yp, u2p / 2 + yp, u3p / 2 - yp], axis=-1)
    qp = np.where(two_h > fm, fm / 2, np.clip(u1 / 4, -offsets.min(-1), fm - offsets.max(-1)))
    return dict(
        u2=u2p, u3=u3p, y=yp, q=qp, rp_ok=two_h <= fm, yaw_ok=(two_h <= fm) & (a + b + 2 * np.abs(y) <= fm),
        rp_margin=np.abs(two_h - fm), yaw_margin=np.abs(a + b + 2 * np.abs(y) - fm),
        thrust_ok=(u1 / 4 >= -offsets.min(-1)) & (u1 / 4 <= fm - offsets.max(-1)),
        thrust_margin=np.minimum(np.abs(u1 / 4 + offsets.min(-1)), np.abs(fm - offsets.max(-1) - u1 / 4)),
    )


def delivered(params, speeds):
    """(U1, U2, U3, y = U4/(4c)) the rotor speeds (n, 4) produce, float64 (Eq. 6 written out again)."""
    f = float(params.thrust_coeff) * np.asarray(speeds, np.float64) ** 2
    return f.sum(-1), f[:, 2] - f[:, 0], f[:, 3] - f[:, 1], (f[:, 0] - f[:, 1] + f[:, 2] - f[:, 3]) / 4


@pytest.fixture(scope="module")
def limited():
    params = make_params()
    cmd = random_commands(params, 4500, seed=0)
    speeds, thrust_up, torque_up = jax.jit(mix_priority)(params, jnp.asarray(cmd))
    return params, cmd, np.asarray(speeds), np.asarray(thrust_up), np.asarray(torque_up)


def test_offset_spread_formula():
    """The spread of r_i + s_i y is max(2 max(a, b), a + b + 2|y|): the yaw feasibility condition."""
    rng = np.random.RandomState(3)
    u2, u3, y = rng.normal(size=(3, 10000)) * rng.choice([0.0, 1.0, 5.0], (3, 10000))
    off = np.stack([-u2 / 2, -u3 / 2, u2 / 2, u3 / 2], axis=-1) + SIGNS * y[:, None]
    a, b = np.abs(u2) / 2, np.abs(u3) / 2
    spread = np.maximum(2 * np.maximum(a, b), a + b + 2 * np.abs(y))
    np.testing.assert_allclose(off.max(-1) - off.min(-1), spread, atol=1e-12)


def test_priority_rule_properties(limited):
    params, cmd, speeds, thrust_up, torque_up = limited
    fm, c = f_max_of(params), yaw_ratio(params)
    exp = expected_rule(params, cmd)
    u1, u2, u3, y = delivered(params, speeds)
    tol = 2e-5 * fm * 4  # float32 on forces of a few N
    # a good share of the commands is infeasible in each way (the test can fail)
    assert (~exp["rp_ok"]).mean() > 0.15 and (exp["rp_ok"] & ~exp["yaw_ok"]).mean() > 0.1
    assert (exp["yaw_ok"] & ~exp["thrust_ok"]).mean() > 0.1 and (exp["thrust_ok"] & exp["yaw_ok"]).mean() > 0.3
    # rotors within [0, w_max] always, no NaN
    assert np.all(np.isfinite(speeds)) and np.all(speeds >= 0)
    assert np.all(speeds <= np.float32(params.rotor_speed_max))
    # roll/pitch delivered whenever 2h <= F_max; otherwise scaled (direction kept) to 2h = F_max, no yaw
    np.testing.assert_allclose(u2, exp["u2"], atol=tol)
    np.testing.assert_allclose(u3, exp["u3"], atol=tol)
    ok = exp["rp_ok"]
    np.testing.assert_allclose(u2[ok], cmd[ok, 1], atol=tol)
    np.testing.assert_allclose(u3[ok], cmd[ok, 2], atol=tol)
    cut = ~ok
    np.testing.assert_allclose(np.maximum(np.abs(u2[cut]), np.abs(u3[cut])), fm, atol=tol)
    # yaw: exact when a + b + 2|y| <= F_max, else the largest that fits (same sign)
    np.testing.assert_allclose(y, exp["y"], atol=tol)
    yok = exp["yaw_ok"]
    np.testing.assert_allclose(y[yok], cmd[yok, 3] / (4 * c), atol=tol)
    # collective: U1 exact when feasible, else the nearest feasible; total thrust in [0, 4 F_max]
    np.testing.assert_allclose(u1, 4 * exp["q"], atol=4 * tol)
    fok = exp["thrust_ok"] & yok
    np.testing.assert_allclose(u1[fok], cmd[fok, 0], atol=4 * tol)
    assert np.all(u1 >= -tol) and np.all(u1 <= 4 * fm + 4 * tol)
    # the flags, away from float ties at the boundaries
    moved = np.abs(exp["q"] - cmd[:, 0].astype(np.float64) / 4)
    clear = (exp["rp_margin"] > 1e-4) & (exp["yaw_margin"] > 1e-4) & ((moved == 0) | (moved > 1e-4))
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(torque_up[clear], ~yok[clear])
    np.testing.assert_array_equal(thrust_up[clear], (moved > 0)[clear])


def test_priority_equals_mix_where_mix_does_not_saturate(limited):
    params, cmd, speeds, thrust_up, torque_up = limited
    w_clip, saturated = jax.jit(mix)(params, jnp.asarray(cmd))
    w_clip, saturated = np.asarray(w_clip), np.asarray(saturated)
    free = ~saturated
    assert free.mean() > 0.3 and saturated.mean() > 0.3
    # Bit-for-bit when evaluated alike: both jitted with the parameters as arguments (as in the plant), or
    # both op by op.  (XLA's fusion, e.g. contracting q - u2/2 into an FMA, depends on the whole program: a
    # jitted mix with the parameters baked in as constants can differ from an op-by-op one by an ulp.)
    np.testing.assert_array_equal(speeds[free], w_clip[free])
    assert not thrust_up[free].any() and not torque_up[free].any()
    w_eager = np.asarray(mix_priority(params, jnp.asarray(cmd[free]))[0])
    np.testing.assert_array_equal(w_eager, np.asarray(mix(params, jnp.asarray(cmd[free]))[0]))
    batched = np.asarray(jax.jit(jax.vmap(mix_priority, (None, 0)))(params, jnp.asarray(cmd))[0])
    batched_clip = np.asarray(jax.jit(jax.vmap(mix, (None, 0)))(params, jnp.asarray(cmd))[0])
    np.testing.assert_array_equal(batched[free], batched_clip[free])
    # where mix clips a rotor clearly, the priority mixer gives something up
    forces = np.asarray(inputs_to_rotor_forces(params, jnp.asarray(cmd)))
    beyond = np.maximum(-forces, forces - f_max_of(params)).max(-1) > 1e-4
    assert beyond.mean() > 0.3
    assert np.all((thrust_up | torque_up)[beyond])


def _lp(c, a_ub, b_ub, bounds):
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
    assert res.status == 0, res.message
    return res.x


def test_priority_is_lexicographically_optimal(limited):
    """On a subset, an LP per stage: the largest roll/pitch scale s that fits (any q, y), then (roll/pitch
    exact) the yaw nearest the command, then the collective nearest the command.  The mixer must match."""
    params, cmd, speeds, _, _ = limited
    fm, c = f_max_of(params), yaw_ratio(params)
    u1d, u2d, u3d, yd = delivered(params, speeds)
    rng = np.random.RandomState(1)
    forces = np.asarray(inputs_to_rotor_forces(params, cmd))
    sat = np.nonzero((forces < 0).any(-1) | (forces > fm).any(-1))[0]
    tol = 1e-4 * fm
    for i in rng.choice(sat, 150, replace=False):
        u1, u2, u3, u4 = np.asarray(cmd[i], np.float64)
        r = np.array([-u2 / 2, -u3 / 2, u2 / 2, u3 / 2])
        # stage 1: max s over (s, q, y) with 0 <= q + s r_i + s_i y <= F_max
        rows = np.stack([r, np.ones(4), SIGNS], axis=-1)
        s = _lp([-1, 0, 0], np.concatenate([rows, -rows]), np.concatenate([np.full(4, fm), np.zeros(4)]),
                [(0, 1), (None, None), (None, None)])[0]
        np.testing.assert_allclose([u2d[i], u3d[i]], [s * u2, s * u3], atol=tol)
        y_cmd = u4 / (4 * c)
        if s < 1 - 1e-6:
            y_best = 0.0  # the rule: no yaw while roll/pitch are cut
        else:
            # stage 2: min |y - y_cmd| over (q, y, t)
            rows = np.stack([np.ones(4), SIGNS, np.zeros(4)], axis=-1)
            a_ub = np.concatenate([rows, -rows, [[0, 1, -1], [0, -1, -1]]])
            b_ub = np.concatenate([fm - r, r, [y_cmd, -y_cmd]])
            y_best = _lp([0, 0, 1], a_ub, b_ub, [(None, None)] * 3)[1]
        np.testing.assert_allclose(yd[i], y_best, atol=tol)
        # stage 3: min |q - U1/4| over (q, t) with roll/pitch and yaw as delivered
        off = s * r + SIGNS * y_best
        rows = np.stack([np.ones(4), np.zeros(4)], axis=-1)
        a_ub = np.concatenate([rows, -rows, [[1, -1], [-1, -1]]])
        b_ub = np.concatenate([fm - off + 1e-6, off + 1e-6, [u1 / 4, -u1 / 4]])  # slack: LP tolerances
        q_best = _lp([0, 1], a_ub, b_ub, [(None, None)] * 2)[0]
        np.testing.assert_allclose(u1d[i], 4 * q_best, atol=4 * tol)


def test_priority_without_thrust_limit():
    """w_max = inf: roll, pitch and yaw always delivered, U1 raised only where a rotor would push down."""
    params = make_params(rotor_speed_max=math.inf)
    ref = make_params()
    cmd = random_commands(ref, 3000, seed=2) * np.float32([1, 3, 3, 3])  # larger torques than any limit
    speeds, thrust_up, torque_up = jax.jit(mix_priority)(params, jnp.asarray(cmd))
    speeds = np.asarray(speeds)
    assert np.all(np.isfinite(speeds)) and np.all(speeds >= 0)
    assert not np.asarray(torque_up).any()
    u1, u2, u3, y = delivered(params, speeds)
    c = yaw_ratio(params)
    scale = np.abs(cmd).max(-1)
    tol = 1e-5 * scale  # float32, relative to each command's size
    assert np.all(np.abs(u2 - cmd[:, 1]) <= tol) and np.all(np.abs(u3 - cmd[:, 2]) <= tol)
    assert np.all(np.abs(y - cmd[:, 3] / (4 * c)) <= tol / c)
    cmd64 = cmd.astype(np.float64)
    off = np.stack([-cmd64[:, 1] / 2, -cmd64[:, 2] / 2, cmd64[:, 1] / 2, cmd64[:, 2] / 2], -1)
    off = off + SIGNS * (cmd64[:, 3:] / (4 * c))
    q = np.maximum(cmd64[:, 0] / 4, -off.min(-1))
    assert np.all(np.abs(u1 - 4 * q) <= 4 * tol / c)
    raised = cmd64[:, 0] / 4 < -off.min(-1) - 1e-4
    assert raised.mean() > 0.2
    np.testing.assert_array_equal(np.asarray(thrust_up)[raised], True)
    w_clip, saturated = jax.jit(mix)(params, jnp.asarray(cmd))  # compiled alike (see the test above)
    free = ~np.asarray(saturated)
    assert free.mean() > 0.2
    np.testing.assert_array_equal(speeds[free], np.asarray(w_clip)[free])


@pytest.mark.parametrize("limit", [None, math.inf])
def test_priority_gradients_finite(limit):
    params = make_params(rotor_speed_max=limit)
    cmd = random_commands(make_params(), 600, seed=4)
    special = np.float32([[0, 0, 0, 0], [15, 0, 0, 0], [-1, 0, 0, 0], [4, 9, 9, 0], [30, 0, 0, 0.2], [8, 0, 4, 0]])
    cmd = jnp.asarray(np.concatenate([cmd, special]))

    def outputs(u):
        w, _, _ = mix_priority(params, u)
        return jnp.concatenate([w, rotor_forces_to_inputs(params, params.thrust_coeff * w**2)])

    jac = jax.jit(jax.vmap(jax.jacobian(outputs)))(cmd)
    assert np.all(np.isfinite(np.asarray(jac)))
    assert np.abs(np.asarray(jac)).max() > 0  # gradients flow
    # parameters too (w_max = inf included)
    g = jax.jit(jax.grad(lambda p: mix_priority(p, cmd)[0].sum()))(params)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g))


def test_mix_with():
    params = make_params()
    cmd = jnp.asarray(random_commands(params, 300, seed=5))
    assert MIXERS == ("clip", "priority")
    mixer = jax.jit(mix_with, static_argnums=0)
    w, sat, tu, qu = mixer("clip", params, cmd)
    w_ref, sat_ref = jax.jit(mix)(params, cmd)
    np.testing.assert_array_equal(w, w_ref)
    np.testing.assert_array_equal(sat, sat_ref)
    assert not np.asarray(tu).any() and not np.asarray(qu).any()
    w, sat, tu, qu = mixer("priority", params, cmd)
    w_ref, tu_ref, qu_ref = jax.jit(mix_priority)(params, cmd)
    np.testing.assert_array_equal(w, w_ref)
    np.testing.assert_array_equal(tu, tu_ref)
    np.testing.assert_array_equal(qu, qu_ref)
    forces = params.thrust_coeff * w_ref**2
    f_max = params.thrust_coeff * params.rotor_speed_max**2
    at_limit = np.asarray(jnp.any((w_ref == 0) | (w_ref == params.rotor_speed_max), axis=-1))
    np.testing.assert_array_equal(sat, at_limit | np.asarray(tu_ref) | np.asarray(qu_ref))
    assert np.asarray(sat_ref)[~np.asarray(sat)].sum() == 0  # whatever mix clips, priority reports
    assert float(jnp.max(forces)) <= float(f_max) * (1 + 1e-6)
    with pytest.raises(ValueError, match="clip, priority"):
        mix_with("airmode", params, cmd)


# ---------------------------------------------------------------------------------------------- motors

W0 = np.float32([0.0, 350.0, 200.0, 120.0])
MOTOR = jax.jit(motor_speed)


def _weighted_speed(w0, wc, tau, rate, t, weights):
    return jnp.sum(weights * motor_speed(w0, wc, tau, rate, t))


MOTOR_GRAD = jax.jit(jax.grad(_weighted_speed, argnums=(0, 1, 2, 3, 4)))
WC = np.float32([300.0, 10.0, 200.0, 340.0])


def test_step_response_time_constant():
    tau = 0.03
    t = np.linspace(0.0, 0.1, 100001, dtype=np.float32)  # 1 us grid
    w = np.asarray(MOTOR(jnp.asarray(W0), jnp.asarray(WC), tau, jnp.inf, jnp.asarray(t)))
    assert w.shape == (t.size, 4)
    for i in (0, 1, 3):  # rotor 2 gets no step
        frac = (w[:, i] - W0[i]) / (WC[i] - W0[i])
        t63 = t[np.argmax(frac >= 0.632)]
        assert abs(t63 - tau) < 0.01 * tau
        assert np.all(np.diff(frac) >= -1e-6) and frac.max() <= 1.0  # monotone, never overshoots
    np.testing.assert_array_equal(w[:, 2], 200.0)
    np.testing.assert_array_equal(w[0], W0)  # elapsed 0 gives w0 exactly


COMPOSITION_CASES = [(0.03, math.inf), (0.03, 2000.0), (0.0, 2000.0), (0.01, 500.0), (0.0, math.inf)]


@pytest.mark.parametrize("tau, rate", COMPOSITION_CASES)
def test_composition(tau, rate):
    """motor_speed(motor_speed(w0, c, t1), c, t2) == motor_speed(w0, c, t1 + t2): stepping is exact."""
    rng = np.random.RandomState(6)
    n = 2000
    w0 = rng.uniform(0, 400, (n, 4)).astype(np.float32)
    wc = rng.uniform(0, 400, (n, 4)).astype(np.float32)
    t1, t2 = rng.uniform(0, 0.3, (2, n)).astype(np.float32)
    taus = np.full(n, tau, np.float32)  # batched leaves
    rates = np.full(n, rate, np.float32)
    once = MOTOR(w0, wc, taus, rates, t1 + t2)
    twice = MOTOR(MOTOR(w0, wc, taus, rates, t1), wc, taus, rates, t2)
    np.testing.assert_allclose(np.asarray(twice), np.asarray(once), atol=1e-3, rtol=1e-5)
    lo, hi = np.minimum(w0, wc), np.maximum(w0, wc)
    once = np.asarray(once)
    assert np.all(once >= lo) and np.all(once <= hi)  # between start and command: no overshoot


@pytest.mark.x64
def test_matches_ode_and_rate_limit():
    """Against an RK4 solution of dw/dt = clip((c - w)/tau, -R, R) (fine steps), and |dw/dt| <= R."""
    tau, rate = 0.03, 2000.0
    w0, wc = W0.astype(np.float64), WC.astype(np.float64)
    dt, n = 1e-5, 30000
    t = np.arange(n + 1) * dt
    closed = np.asarray(MOTOR(jnp.asarray(w0), jnp.asarray(wc), tau, rate, jnp.asarray(t)))

    def f(w):
        return np.clip((wc - w) / tau, -rate, rate)

    w, ode = w0.copy(), [w0.copy()]
    for _ in range(n):
        k1 = f(w)
        k2 = f(w + dt / 2 * k1)
        k3 = f(w + dt / 2 * k2)
        k4 = f(w + dt * k3)
        w = w + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        ode.append(w)
    np.testing.assert_allclose(closed, np.array(ode), atol=1e-6)
    slope = np.diff(closed, axis=0) / dt
    assert np.abs(slope).max() <= rate * (1 + 1e-9)
    assert np.abs(slope).max() >= rate * (1 - 1e-6)  # active: steps of 300, 340, 220 rad/s > R tau = 60
    # the ramp lasts (|e| - R tau)/R, then the exponential
    k = int(round((300.0 - rate * tau) / rate / dt))
    np.testing.assert_allclose(closed[k, 0], wc[0] - rate * tau, atol=1e-6)
    np.testing.assert_allclose(closed[k + 3000, 0], wc[0] - rate * tau * np.exp(-3000 * dt / tau), atol=1e-6)


def test_special_cases():
    w0, wc = jnp.asarray(W0), jnp.asarray(WC)
    np.testing.assert_array_equal(motor_speed(w0, wc, 0.0, jnp.inf, 0.0), WC)  # instant rotors, op by op
    np.testing.assert_array_equal(motor_speed(w0, wc, 0.03, 1000.0, 0.0), W0)  # nothing happens at t = 0
    for t in (0.0, 1e-4, 0.05, 10.0):
        np.testing.assert_array_equal(MOTOR(w0, wc, 0.0, jnp.inf, t), WC)  # instant rotors
    # elapsed 0 with a lag or only a rate limit: w0 exactly
    np.testing.assert_array_equal(MOTOR(w0, wc, 0.03, jnp.inf, 0.0), W0)
    np.testing.assert_array_equal(MOTOR(w0, wc, 0.03, 1000.0, 0.0), W0)
    np.testing.assert_array_equal(MOTOR(w0, wc, 0.0, 1000.0, 0.0), W0)
    rng = np.random.RandomState(7)
    w0r, wcr = rng.uniform(0, 400, (2, 1000, 4)).astype(np.float32)
    for tau, rate in ((0.03, math.inf), (0.03, 1000.0), (0.0, 1000.0)):
        np.testing.assert_array_equal(MOTOR(w0r, wcr, tau, rate, 0.0), w0r)
    np.testing.assert_array_equal(MOTOR(w0r, wcr, 0.0, math.inf, 0.0), wcr)
    # tau = 0, finite rate: a pure ramp, w_cmd exactly once reached
    for t in (0.01, 0.1, 0.2, 0.5):
        w = np.asarray(MOTOR(w0, wc, 0.0, 1000.0, t))
        ramp = W0 + np.sign(WC - W0) * np.minimum(1000.0 * t, np.abs(WC - W0))
        np.testing.assert_allclose(w, ramp, atol=1e-4)
    np.testing.assert_array_equal(MOTOR(w0, wc, 0.0, 1000.0, 0.35), WC)


GRAD_POINTS = [(0.0, math.inf, 0.02), (0.03, math.inf, 0.02), (0.0, 2000.0, 0.02), (0.03, 2000.0, 0.02),
               (0.03, 2000.0, 0.0), (0.0, math.inf, 0.0), (0.0, 2000.0, 0.5), (0.03, 2000.0, 0.3)]


@pytest.mark.parametrize("tau, rate, t", GRAD_POINTS)
def test_motor_gradients_finite(tau, rate, t):
    w0 = jnp.asarray(np.float32([0.0, 350.0, 200.0, 200.0]))  # rotor 2 at its command, 3 a small step
    wc = jnp.asarray(np.float32([300.0, 10.0, 200.0, 201.0]))
    weights = jnp.asarray([1.0, -2.0, 0.5, 3.0])
    grads = MOTOR_GRAD(w0, wc, jnp.float32(tau), jnp.float32(rate), jnp.float32(t), weights)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    if tau == 0 and math.isinf(rate):
        np.testing.assert_array_equal(grads[1], weights)  # instant: w = w_cmd
        np.testing.assert_array_equal(grads[0], 0.0)


@pytest.mark.x64
@pytest.mark.parametrize("t", [0.05, 0.2])  # in the ramp (rotors 0, 1), after it
def test_motor_gradients_match_finite_differences(t):
    w0 = np.array([0.0, 350.0, 200.0, 150.0])
    wc = np.array([300.0, 10.0, 210.0, 140.0])
    weights = np.array([1.0, -2.0, 0.5, 3.0])
    x0 = np.concatenate([w0, wc, [0.03, 2000.0, t]])

    @jax.jit
    def f(x):
        return jnp.sum(weights * motor_speed(x[:4], x[4:8], x[8], x[9], x[10]))

    grad = np.asarray(jax.grad(f)(jnp.asarray(x0)))
    steps = np.concatenate([np.full(8, 1e-4), [1e-8, 1e-3, 1e-8]])
    fd = np.array([(float(f(x0 + h * e)) - float(f(x0 - h * e))) / (2 * h) for h, e in zip(steps, np.eye(11))])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7)
    assert np.abs(grad[8:10]).min() > 1e-6  # tau and the rate both matter here
