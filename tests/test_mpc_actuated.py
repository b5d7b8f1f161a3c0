"""The actuator-aware MPC (``mpc-actuated``): its sampled and condensed model against stepping the model, its
QP against an exact solver, its first command against a NumPy restatement, the gradient of a short closed loop
against central differences, and a small realistic batch without a fatal run.

QP suboptimality tolerance: on a QP whose bounds bind (the horizontal acceleration bound reached from 3 m off
the reference: 9 of the 12 inputs at the bound), K = 60 accelerated projected-gradient iterations from a zero
start are held to a relative objective gap (J - J*)/|J*| below 1e-8 and a projected-gradient residual below
1e-6 of max|f| (measured in float64: 1.6e-16 and 6.3e-12, kappa 29 after the Jacobi scaling); where no bound
binds the solve is the exact minimiser (gap ~1e-16).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from quadload_jax.controllers import actuated_model as am
from quadload_jax.controllers import kalman, qp
from quadload_jax.controllers.common import Observation
from quadload_jax.controllers.mpc_actuated import make_mpc_actuated, mpc_actuated_gains
from quadload_jax.missions.square import reference, square_mission
from quadload_jax.model import plant
from quadload_jax.model.params import make_params
from quadload_jax.simulation.records import PlantModel
from quadload_jax.simulation.rollout import SimConfig, rollout

from qp_reference import solve_box_qp

DT, N = 0.04, 12


def _np_model(kp, kd, tau, dt):
    """The per-axis models (A_c, B_c) in NumPy, sampled by scipy's expm."""
    out = []
    for axis in range(3):
        a = np.zeros((6, 6))
        b = np.zeros(6)
        a[0, 1] = a[1, 2] = a[1, 3] = 1.0
        if axis < 2:  # tilt, its rate, the delivered angular acceleration (acceleration units)
            a[3, 4] = a[4, 5] = 1.0
            a[5, 3:] = -kp / tau, -(kd + tau * kp) / tau, -(1.0 + tau * kd) / tau
            b[5] = kp / tau
        else:
            a[3, 3] = a[4, 4] = a[5, 5] = -1.0 / tau
            b[3] = 1.0 / tau
        gen = np.zeros((7, 7))
        gen[:6, :6], gen[:6, 6] = a, b
        e = scipy.linalg.expm(gen * dt)
        out.append((e[:6, :6], e[:6, 6]))
    return out


@pytest.mark.x64
def test_condensed_prediction_equals_stepping_the_model():
    kp, kd, tau = 400.0, 36.0, 0.03
    m = jax.jit(lambda *a: am.axes_model(*a, DT, N))(jnp.float64(kp), jnp.float64(kd), jnp.float64(tau))
    rng = np.random.default_rng(1)
    for j, (a, b) in enumerate(_np_model(kp, kd, tau, DT)):
        np.testing.assert_allclose(np.asarray(m.a[j]), a, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(np.asarray(m.b[j]), b, rtol=1e-11, atol=1e-13)
        x0, u = rng.standard_normal(6), rng.standard_normal(N)
        x, ps, vs = x0.copy(), [], []
        for i in range(N):
            x = a @ x + b * u[i]
            ps.append(x[0])
            vs.append(x[1])
        np.testing.assert_allclose(np.asarray(m.lam_p[j] @ x0 + m.gam_p[j] @ u), ps, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(m.lam_v[j] @ x0 + m.gam_v[j] @ u), vs, rtol=1e-10, atol=1e-12)
    # the achieved vertical acceleration follows a step command with the rotors' lag; without the lag the
    # horizontal one follows the attitude PD's kp / (s^2 + kd s + kp)
    assert float(m.b[2, 3]) == pytest.approx(1.0 - math.exp(-DT / tau), rel=1e-12)
    m0 = jax.jit(lambda *a: am.axes_model(*a, DT, N))(jnp.float64(kp), jnp.float64(kd), jnp.float64(0.0))
    w = math.sqrt(kp - kd**2 / 4)
    step = 1.0 - math.exp(-kd / 2 * DT) * (math.cos(w * DT) + kd / 2 / w * math.sin(w * DT))
    assert float(m0.b[0, 3]) == pytest.approx(step, rel=0.05)  # (the model's floor tau = 1 ms delays it ~1 ms)


@pytest.mark.x64
def test_qp_suboptimality_against_exact_solver():
    g = mpc_actuated_gains(dtype=jnp.float64)

    @jax.jit
    def data(x):
        m = am.axes_model(g.kp_att[0], g.kd_att[0], jnp.float64(0.03), DT, N)
        h = am.hessians(m, g.y_pos, g.y_vel, g.s_move)
        return h, am.linear_terms(m, g.y_pos, g.y_vel, g.s_move, x, jnp.zeros((3, N)), jnp.zeros((3, N)), jnp.zeros(3))

    h, f = data(jnp.zeros((3, 6)).at[:, 0].set(jnp.array([-3.0, 0.5, 0.02])))  # far from a reference at 0: x binds
    lo = jnp.broadcast_to(jnp.array([-5.66, -5.66, -7.8])[:, None], (3, N))
    hi = -lo
    solve = jax.jit(lambda h, f, lo, hi: qp.solve_box(qp.prepare(h), f, lo, hi, jnp.zeros(N), 60))
    for j in range(3):
        u = solve(h[j], f[j], lo[j], hi[j])
        ref = solve_box_qp(np.asarray(h[j]), np.asarray(f[j]), np.asarray(lo[j]), np.asarray(hi[j]))
        assert ref.kkt < 1e-9
        gap = (float(qp.objective(h[j], f[j], u)) - ref.obj) / abs(ref.obj)
        assert gap < 1e-8, (j, gap)
        assert float(qp.projected_gradient_residual(h[j], f[j], lo[j], hi[j], u)) < 1e-6 * float(jnp.max(jnp.abs(f[j])))
    assert np.any(np.isclose(np.asarray(solve(h[0], f[0], lo[0], hi[0])), 5.66))  # the bound binds on x


@pytest.mark.x64
def test_first_command_against_numpy():
    p = make_params(0.3, motor_tau=0.03)
    mis = square_mission()
    g = mpc_actuated_gains(dtype=jnp.float64)
    ctrl = make_mpc_actuated(dt_mpc=DT, horizon=N)
    g = ctrl.prepare_gains(g)
    s0 = plant.hover_state(p, mis.start)
    offset = np.array([2e-3, -1e-3, 1e-3])
    euler = np.array([0.02, -0.03, 0.01])
    st = s0._replace(pos=s0.pos + offset, euler=jnp.asarray(euler))
    obs = Observation(st, jnp.zeros(3))
    ref_fn = lambda t: reference(mis, t)  # noqa: E731
    alpha0 = np.array([0.5, -0.2, 0.1])

    @jax.jit
    def first(g, p, obs):
        cs = ctrl.init(g, p, Observation(s0, jnp.zeros(3)), ref_fn, 0.0)._replace(alpha_hat=jnp.asarray(alpha0))
        return ctrl.apply(g, p, cs, obs, ref_fn, 0.0, 1e-3)[:2]

    u, cs1 = first(g, p, obs)

    # NumPy: the filter, the unconstrained QP (no bound binds here), Eq. 13 at yaw 0 and the attitude law
    k3 = np.asarray(g.predictor_gain)
    mgain = np.linalg.solve(kalman.axis_model(DT, True, "zoh")[0], k3.T).T
    x = np.zeros((3, 6))
    x[:, 0] = np.asarray(s0.pos)
    x[:, :3] += (offset)[:, None] * mgain
    ref_t = np.array([np.asarray(reference(mis, DT * i).pos) for i in range(1, N + 1)]).T
    ref_v = np.array([np.asarray(reference(mis, DT * i).vel) for i in range(1, N + 1)]).T
    a_cmd = []
    yp, yv, sm = (np.asarray(v) for v in (g.y_pos, g.y_vel, g.s_move))
    d = np.eye(N) - np.eye(N, k=-1)
    for j, (a, b) in enumerate(_np_model(400.0, 36.0, 0.03, DT)):
        pw = [np.linalg.matrix_power(a, i) for i in range(N + 1)]
        lam = np.array([pw[i + 1] for i in range(N)])
        gam = np.zeros((N, N, 6))
        for i in range(N):
            for k in range(i + 1):
                gam[i, k] = pw[i - k] @ b
        hh = yp[j] * gam[:, :, 0].T @ gam[:, :, 0] + yv[j] * gam[:, :, 1].T @ gam[:, :, 1] + sm[j] * d.T @ d
        ff = (yp[j] * gam[:, :, 0].T @ (lam[:, 0] @ x[j] - ref_t[j])
              + yv[j] * gam[:, :, 1].T @ (lam[:, 1] @ x[j] - ref_v[j]))
        a_cmd.append(np.linalg.solve(hh, -ff)[0])
    a_cmd = np.array(a_cmd)
    np.testing.assert_allclose(np.asarray(cs1.u_now), a_cmd, rtol=1e-8, atol=1e-10)
    mq, gr = 1.0, 9.81
    u1 = mq * (gr + a_cmd[2]) / (math.cos(euler[0]) * math.cos(euler[1]))
    phi_d = math.asin(-mq * a_cmd[1] / u1)
    theta_d = math.asin(mq * a_cmd[0] / (u1 * math.cos(phi_d)))
    e = np.array([phi_d, theta_d, 0.0]) - euler
    kp, kd, tau = np.array([400.0, 400.0, 20.0]), np.array([36.0, 36.0, 15.0]), 0.03
    alpha_c = kp * e + tau * (-kd * alpha0)  # the rates are zero: de = 0
    torques = np.array([7.5e-3 / 0.25, 7.5e-3 / 0.25, 1.3e-2]) * alpha_c
    np.testing.assert_allclose(np.asarray(u), np.concatenate([[u1], torques]), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.asarray(cs1.alpha_hat), alpha_c + (alpha0 - alpha_c) * math.exp(-1e-3 / tau),
                               rtol=1e-10)


# CI time (~80 s, mostly the float64 compile of the loop and its gradient): slow
@pytest.mark.x64
@pytest.mark.slow
def test_closed_loop_gradient_matches_central_differences():
    p = make_params(0.3, motor_tau=0.03)
    mis = square_mission()
    ctrl = make_mpc_actuated()
    cfg = SimConfig(dt=1e-3, duration=0.4, log_every=40, model=PlantModel(motors=True))
    g0 = ctrl.prepare_gains(mpc_actuated_gains(dtype=jnp.float64))
    s0 = plant.hover_state(p, mis.start)

    def loss(scale):
        g = g0._replace(s_move=g0.s_move * scale)
        res = rollout(p, g, mis, s0, ctrl, cfg)
        return jnp.sum((res.final_state.pos - mis.start) ** 2) + jnp.sum(res.final_state.vel ** 2)

    grad = float(jax.jit(jax.grad(loss))(1.0))
    f = jax.jit(loss)
    h = 1e-5
    fd = (float(f(1.0 + h)) - float(f(1.0 - h))) / (2 * h)
    assert np.isfinite(grad) and abs(grad) > 0
    assert grad == pytest.approx(fd, rel=1e-5, abs=1e-12)


def test_realistic_batch_has_no_fatal_run():
    from quadload_jax.presets import build, preset
    from quadload_jax.simulation.batch import batch_params, hover_states, run_batch

    # the realistic actuation, drag, motion capture, IMU and estimator at the masses' ends; the rigid cable (a
    # slack cable is then fatal) keeps the compile within the file's time (the hybrid cable and the ground:
    # `quadload sweep --plant realistic`, the module docstring's measurements)
    model, kwargs, env = build(preset("realistic")._replace(cable="rigid", ground=False), 1e-3)
    p = make_params(0.3, **kwargs)
    mis = square_mission()
    ctrl = make_mpc_actuated()
    cfg = SimConfig(dt=1e-3, duration=1.5, log_every=50, model=model)
    masses = np.array([0.05, 0.5])
    pb = batch_params(p, load_mass=masses)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2))
    out = run_batch(pb, ctrl.prepare_gains(mpc_actuated_gains()), mis, hover_states(pb, mis), ctrl, cfg,
                    environment=env, key=keys, batch_key=True)
    status = np.asarray(out.status)
    assert np.all(status & plant.STATUS_FATAL == 0), status
    e = np.asarray(out.log.quad_pos - out.log.ref_pos)
    assert np.max(np.hypot(e[..., 0], e[..., 1])) < 5e-3  # the PD's square error (4.4-5.0 mm) or better


def test_attitude_prediction_over_the_latency_integrates_the_accelerations():
    from quadload_jax.controllers.mpc_actuated import predict_attitude

    dt, n = 1e-3, 20
    alpha = np.random.default_rng(3).standard_normal((3, n))
    euler0, rates0 = np.array([0.01, -0.02, 0.3]), np.array([0.1, 0.2, -0.05])
    e, r = euler0.copy(), rates0.copy()
    for j in range(n):  # each step at constant acceleration: exact
        e = e + dt * r + 0.5 * dt * dt * alpha[:, j]
        r = r + dt * alpha[:, j]
    pe, pr = predict_attitude(jnp.asarray(euler0, jnp.float32), jnp.asarray(rates0, jnp.float32),
                              jnp.asarray(alpha, jnp.float32), dt)
    np.testing.assert_allclose(np.asarray(pr), r, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pe), e, rtol=1e-5, atol=1e-6)
