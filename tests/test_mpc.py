"""MPC (Sec. 3.3): condensed prediction, QP solver, Kalman predictor, closed loop, vmap, gradients.

The MPC solves each per-axis QP exactly where no bound binds and by K accelerated projected-gradient
iterations where one does (``qp.solve_box``; K chosen on QPs captured in closed loop,
``benchmarks/bench_mpc.py``); the relative suboptimality (J - J*)/|J*| of the solves on QPs captured from
the square mission (``mpc_capture.capture_qps``, with the warm start the controller really uses) against the exact
solution (tests/qp_reference.py) is held to the bounds documented in docs/model.md, 'Controllers' by
``test_captured_mission_qps_suboptimality`` (run with -s to see the quantiles).  QP, conditioning and gradient checks run in float64 (``x64``); the closed loops run
in the float32 default.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.controllers import gains_io
from quadload_jax.model import plant
from quadload_jax.controllers import kalman, mpc, qp
from quadload_jax.controllers.common import Observation
from quadload_jax.missions.square import reference, square_mission
from quadload_jax.model.params import make_params
from quadload_jax.simulation.rollout import SimConfig, rollout, simulate
from quadload_jax.model.rotors import mix

from mpc_capture import capture_qps
from qp_reference import random_box_qp, solve_box_qp

F64 = jnp.float64
PIECE = SimConfig(duration=20.0)
ATOL = 1e-4  # m: batched against single runs in float32 (the QPs amplify rounding to ~2e-5 m over 20 s)

#: Relative suboptimality of the MPC's solves on the mission's QPs at 0.3 kg in float64 (docs/model.md,
#: 'Controllers'): no bound binds there, so the solver returns the exact minimiser (measured <= 8.2e-16;
#: the K = 60 iterations alone had 99th percentiles of 6.4e-5 / 1.0e-4): 90th percentile and maximum.
SUBOPT_P99 = {"trans": 1e-12, "rot": 1e-12}
SUBOPT_MAX = {"trans": 1e-11, "rot": 1e-11}


# ----------------------------------------------------------------------------------------------------
# Helpers




def _errors(res):
    e = np.asarray(res.log.quad_pos - res.log.ref_pos)
    return e, np.hypot(e[..., 0], e[..., 1])


# ----------------------------------------------------------------------------------------------------
# Condensed prediction (Eqs. 19-21)


def test_per_axis_condensed_matrices_are_blocks_of_eq20():
    dt, n = 0.05, 6
    a6, b6, c6 = kalman.translational_model(dt, 9.81)
    # Eq. 14 with our signs: +g dT (theta -> v_x), -g dT (phi -> v_y), dT (G -> v_z)
    assert b6[1, 0] == pytest.approx(9.81 * dt) and b6[3, 1] == pytest.approx(-9.81 * dt)
    assert b6[5, 2] == pytest.approx(dt) and np.count_nonzero(b6) == 3
    lam6, gam6 = mpc.condense(a6, b6, c6, n)
    a1, b1, c1 = kalman.axis_model(dt)
    lam1, gam1 = mpc.condense(a1, b1, c1, n)
    for j, gain in enumerate((9.81, -9.81, 1.0)):
        np.testing.assert_allclose(lam6[j::3, 2 * j:2 * j + 2], lam1, atol=1e-14)
        np.testing.assert_allclose(gam6[j::3, j::3], gain * gam1, atol=1e-14)
    # Prediction check against direct simulation of Eq. 18
    rng = np.random.default_rng(0)
    x = rng.standard_normal(6)
    u = rng.standard_normal((n, 3))
    ys, xx = [], x.copy()
    for i in range(n):
        ys.append(c6 @ xx)
        xx = a6 @ xx + b6 @ u[i]
    np.testing.assert_allclose(lam6 @ x + gam6 @ u.ravel(), np.concatenate(ys), atol=1e-12)
    assert np.all(gam6[:3] == 0)  # y(k+1|k) does not depend on U


@pytest.mark.x64
def test_qp_objective_is_eq21():
    """0.5 U'HU + f'U differs from Eq. 21 (simulated) by a U-independent constant."""
    ax = mpc.axis_constants(0.05, 25, True, "euler", 1e-4, 1e-4, 10.0)
    g = mpc.mpc_gains(dtype=F64)
    p = make_params(0.3, dtype=F64)
    b = mpc.trans_gains(p)
    h = mpc.axis_hessians(ax, g.y_trans, g.s_trans, b)
    rng = np.random.default_rng(1)
    xhat = jnp.asarray(rng.standard_normal((3, 3)))
    ref = jnp.asarray(rng.standard_normal((3, 25)))
    u_prev = jnp.asarray(rng.standard_normal(3)) * 0.01
    f = mpc.axis_linear_terms(ax, g.y_trans, g.s_trans, b, xhat, ref, u_prev)
    plans = [jnp.asarray(rng.standard_normal((3, 25))) * 0.05 for _ in range(3)]
    diffs = []
    for plan in plans:
        j21 = mpc.axis_costs(ax, g.y_trans, g.s_trans, b, xhat, ref, u_prev, plan)
        jqp = jax.vmap(qp.objective)(h, f, plan)
        diffs.append(np.asarray(j21 - jqp))
    np.testing.assert_allclose(diffs[0], diffs[1], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(diffs[0], diffs[2], rtol=1e-9, atol=1e-9)


@pytest.mark.x64
def test_preconditioning_reduces_kappa():
    p = make_params(0.3, dtype=F64)
    g = mpc.mpc_gains(dtype=F64)
    out = {}
    for name, ax, y, s, b in (
        ("trans", mpc.axis_constants(0.05, 25, True, "euler", 1e-4, 1e-4, 10.0), g.y_trans, g.s_trans,
         mpc.trans_gains(p)),
        ("rot", mpc.axis_constants(0.01, 25, False, "euler", 1e-4, 1e-4), g.y_rot, g.s_rot, mpc.rot_gains(p)),
    ):
        h = mpc.axis_hessians(ax, y, s, b)
        raw = np.asarray(qp.condition_number(h))
        scaled = np.asarray(jax.vmap(qp.prepare)(h).kappa)
        # one stacked 75-variable QP (the paper's form) without any scaling
        full = np.asarray(qp.condition_number(jax.scipy.linalg.block_diag(*h)))
        out[name] = (full, raw, scaled)
        assert np.all(scaled < 400) and np.all(scaled < raw)
    # badly chosen weights: dT = 0.05, Y = 300, S = 1 on the tilt axis: kappa ~ 3e4 unscaled
    ax = mpc.axis_constants(0.05, 25, False, "euler", 1e-4, 1e-4)
    h = mpc.axis_hessians(ax, jnp.array([300.0]), jnp.array([1.0]), jnp.array([9.81]))
    assert float(qp.condition_number(h)[0]) == pytest.approx(3.0e4, rel=0.05)
    print("kappa (stacked unscaled, per-axis unscaled, per-axis Jacobi):", out)


# ----------------------------------------------------------------------------------------------------
# QP solver


_solve_jit = jax.jit(lambda h, f, lo, hi, iters: qp.solve(qp.prepare(h, precondition=False), f, lo, hi,
                                                          iters=iters), static_argnums=4)


@pytest.mark.x64
def test_qp_converges_to_exact_on_random_problems():
    """3000 iterations reach the exact optimum; K = 60 (the MPC's default) from a cold start obeys the
    method's convergence bound J_K - J* <= (1 - 1/sqrt(kappa))^K (J_0 - J* + mu/2 |u_0 - u*|^2) on every
    problem, from kappa = 10 to 1000 (unscaled here, so kappa is the problem's own)."""
    rng = np.random.default_rng(2)
    worst = 0.0
    subopt = []
    for n, kappa in ((10, 10.0), (25, 100.0), (25, 1000.0), (75, 300.0)):
        for _ in range(3):
            h, f, lo, hi = random_box_qp(rng, n, kappa)
            ex = solve_box_qp(h, f, lo, hi)
            assert ex.kkt < 1e-10
            args = tuple(jnp.asarray(x) for x in (h, f, lo, hi))
            # the library's KKT measure: zero at the reference's optimum, not at a point off it
            assert float(qp.projected_gradient_residual(*args, jnp.asarray(ex.u))) < 1e-9
            assert float(qp.projected_gradient_residual(*args, jnp.clip(jnp.asarray(ex.u) + 1e-3, *args[2:]))) > 1e-6
            u = np.asarray(_solve_jit(*args, 3000))
            assert float(qp.projected_gradient_residual(*args, jnp.asarray(u))) < 1e-6
            worst = max(worst, (qp.objective(h, f, u) - ex.obj) / abs(ex.obj))
            assert np.all(u >= lo) and np.all(u <= hi)
            k = mpc.DEFAULT_ITERS
            u_k = np.asarray(_solve_jit(*args, k))
            u0 = np.clip(np.zeros(n), lo, hi)
            mu = float(np.linalg.eigvalsh(h)[0])
            bound = (1 - 1 / math.sqrt(kappa)) ** k * (
                qp.objective(h, f, u0) - ex.obj + 0.5 * mu * np.sum((u0 - ex.u) ** 2))
            gap = qp.objective(h, f, u_k) - ex.obj
            assert -1e-12 * abs(ex.obj) <= gap <= bound, (n, kappa, gap, bound)
            subopt.append((n, kappa, gap / abs(ex.obj), gap / bound))
    assert worst < 1e-10
    print("random QPs, K=60 cold start (n, kappa, rel. subopt, gap/bound):",
          [(n, k, f"{s:.1e}", f"{r:.1e}") for n, k, s, r in subopt])


@pytest.mark.x64
def test_qp_jit_vmap_and_gradient():
    rng = np.random.default_rng(3)
    probs = [random_box_qp(rng, 12, 20.0) for _ in range(3)]
    h = jnp.asarray(np.stack([p[0] for p in probs]))
    f = jnp.asarray(np.stack([p[1] for p in probs]))
    lo = jnp.asarray(np.stack([p[2] for p in probs]))
    hi = jnp.asarray(np.stack([p[3] for p in probs]))
    qs = jax.vmap(qp.prepare)(h)
    batched = jax.jit(jax.vmap(lambda q, f, lo, hi: qp.solve(q, f, lo, hi, iters=400)))(qs, f, lo, hi)
    for i in range(3):
        qi = qp.prepare(h[i])
        ui = qp.solve(qi, f[i], lo[i], hi[i], iters=400)
        np.testing.assert_allclose(batched[i], ui, rtol=1e-10, atol=1e-12)
        ex = solve_box_qp(*probs[i])
        np.testing.assert_allclose(ui, ex.u, atol=1e-8)
    # Gradient by unrolling = implicit derivative on the active set: du_F/df_F = -H_FF^-1
    q0 = qp.prepare(h[0])
    ex = solve_box_qp(*probs[0])
    free = (ex.u > probs[0][2] + 1e-6) & (ex.u < probs[0][3] - 1e-6)
    w = jnp.asarray(rng.standard_normal(12))
    grad = jax.grad(lambda ff: w @ qp.solve(q0, ff, lo[0], hi[0], iters=600))(f[0])
    hf = probs[0][0][np.ix_(free, free)]
    expect = np.zeros(12)
    expect[free] = -np.linalg.solve(hf, np.asarray(w)[free])
    np.testing.assert_allclose(np.asarray(grad), expect, atol=1e-6)


@pytest.mark.x64
def test_prepare_inverse_and_its_derivative_are_exact():
    """``inverse_scaled`` (eigen-decomposition + one Newton-Schulz step, no LU) is Hs^-1 to rounding and its
    derivative is the inverse's, -X dHs X (against central differences)."""
    rng = np.random.default_rng(7)
    h, _, _, _ = random_box_qp(rng, 25, 300.0)
    d = rng.standard_normal((25, 25))
    d = jnp.asarray(d + d.T)
    q = qp.prepare(jnp.asarray(h))
    np.testing.assert_allclose(np.asarray(q.inverse_scaled @ q.hessian_scaled), np.eye(25), atol=1e-12)
    probe = jnp.asarray(rng.standard_normal((25, 25)))
    fn = lambda e: jnp.sum(probe * qp.prepare(jnp.asarray(h) + e * d).inverse_scaled)  # noqa: E731
    grad = jax.grad(fn)(0.0)
    eps = 1e-6
    np.testing.assert_allclose(float(grad), float((fn(eps) - fn(-eps)) / (2 * eps)), rtol=1e-6)


def test_jacobi_eigh_is_ascending_and_orthonormal_without_a_sort():
    """``jacobi_eigh`` sorts its eigenvalues without a sort (``ascending_order``: XLA's CPU runtime cannot
    serialize a compiled sort, and the sweeps keep their programs on disk): the same order as NumPy's stable
    argsort, ties included, and a = v diag(w) v' with v orthonormal; the lowered program holds no sort."""
    rng = np.random.default_rng(3)
    for t in range(300):
        w = rng.integers(0, 5, size=12).astype(np.float32) if t % 2 else rng.standard_normal(12).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(qp.ascending_order(jnp.asarray(w))), np.argsort(w, kind="stable"))
    a = rng.standard_normal((8, 8)).astype(np.float32)
    a = jnp.asarray(a + a.T)
    w, v = qp.jacobi_eigh(a)
    assert np.all(np.diff(np.asarray(w)) >= 0)
    np.testing.assert_allclose(np.asarray(w), np.linalg.eigvalsh(np.asarray(a)), atol=1e-4)
    np.testing.assert_allclose(np.asarray(v @ jnp.diag(w) @ v.T), np.asarray(a), atol=1e-4)
    np.testing.assert_allclose(np.asarray(v.T @ v), np.eye(8), atol=1e-5)
    assert "stablehlo.sort" not in jax.jit(qp.jacobi_eigh).lower(a).as_text()


def test_jacobi_rotations_update_a_batch_of_matrices_in_place():
    """A batch of per-member Hessians (per-member MPC weights) is decomposed rotation by rotation, with the
    batch as the minor axis (nested vmaps fold into one stack) and each matrix's numbers those of its own
    decomposition; each rotation must update the carried matrices in place.  Guarded on the compiled program: the rotations'
    loop body copies no whole (B, n, n) matrix (it copied both at every rotation, 3x slower, when a column
    was read after the rows were written).  Depends on XLA's copy insertion, as test_numerics.py's guard does."""
    import re

    rng = np.random.default_rng(5)
    a = rng.standard_normal((20, 25, 25)).astype(np.float32)
    a = jnp.asarray(a + np.swapaxes(a, 1, 2))
    w, v = jax.jit(jax.vmap(jax.vmap(qp.jacobi_eigh)))(a.reshape(4, 5, 25, 25))  # 20 >= MINOR_BATCH_MIN
    one = jax.jit(qp.jacobi_eigh)
    for i in range(20):  # the batch-minor layout: each matrix's numbers are its own decomposition's
        wi, vi = one(a[i])
        np.testing.assert_array_equal(np.asarray(w.reshape(20, 25)[i]), np.asarray(wi))
        np.testing.assert_array_equal(np.asarray(v.reshape(20, 25, 25)[i]), np.asarray(vi))
    hlo = jax.jit(jax.vmap(qp.jacobi_eigh)).lower(jnp.ones((64, 25, 25), jnp.float32)).compile().as_text()
    bodies = re.findall(r"while\(%[^)]*\), condition=%[\w.]+, body=%([\w.]+)", hlo)
    assert bodies
    assert any(("%" + b + " (arg_tuple") in hlo and "f32[25,25,64]" in hlo[hlo.index("%" + b + " ("):][:300]
               for b in bodies), "the rotations do not carry the matrices with the batch minor"
    for body in bodies:
        start = hlo.index("%" + body + " (")
        text = hlo[start:hlo.index("\n}\n", start)]
        shapes = [re.search(r"f32\[([\d,]+)\]", ln) for ln in text.splitlines() if " copy(" in ln]
        whole = [m.group(1) for m in shapes if m and math.prod(int(d) for d in m.group(1).split(",")) == 64 * 625]
        assert not whole, whole  # a copy of all 64 matrices (in whichever layout)


@pytest.mark.x64
def test_solve_box_is_exact_where_no_bound_binds_and_iterates_where_one_does():
    """Inside the box the unconstrained minimiser -H^-1 f is returned (exact, better than K iterations); with a
    binding bound the K iterations, the same arithmetic as ``solve``.  In a named batch each member gets its own
    branch's result whatever the others need, and the iterations are skipped when no member needs them."""
    rng = np.random.default_rng(8)
    h, f, _, _ = random_box_qp(rng, 25, 200.0)
    q = qp.prepare(jnp.asarray(h))
    u_star = -np.linalg.solve(h, f)
    wide = (jnp.full(25, -10.0 * np.abs(u_star).max()), jnp.full(25, 10.0 * np.abs(u_star).max()))
    tight = (jnp.full(25, -0.5 * np.abs(u_star).max()), jnp.full(25, 0.5 * np.abs(u_star).max()))
    f = jnp.asarray(f)
    u_free = qp.solve_box(q, f, *wide, iters=5)
    np.testing.assert_allclose(np.asarray(u_free), u_star, rtol=1e-10, atol=1e-12)
    assert not np.allclose(np.asarray(qp.solve(q, f, *wide, iters=5)), u_star, atol=1e-6)  # 5 iterations are not
    u_bound = qp.solve_box(q, f, *tight, iters=60)
    np.testing.assert_array_equal(np.asarray(u_bound), np.asarray(qp.solve(q, f, *tight, iters=60)))
    # a named batch: one member unconstrained, one bound
    lo = jnp.stack([wide[0], tight[0]])
    hi = jnp.stack([wide[1], tight[1]])
    batched = jax.jit(jax.vmap(lambda lo, hi: qp.solve_box(q, f, lo, hi, iters=60, batch_axis="runs"),
                               axis_name="runs"))
    out = np.asarray(batched(lo, hi))
    np.testing.assert_allclose(out[0], np.asarray(u_free), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(out[1], np.asarray(u_bound), rtol=1e-12, atol=1e-14)
    both_free = np.asarray(batched(jnp.stack([wide[0]] * 2), jnp.stack([wide[1]] * 2)))
    np.testing.assert_allclose(both_free, np.stack([u_free] * 2), rtol=1e-12, atol=1e-14)
    hlo = batched.lower(lo, hi).as_text()
    assert "stablehlo.case" in hlo or "stablehlo.if" in hlo  # a real branch, not a select of both
    # the unconstrained branch differentiates exactly: d(w'u)/df = -H^-1 w
    w = jnp.asarray(rng.standard_normal(25))
    g = jax.grad(lambda ff: w @ qp.solve_box(q, ff, *wide, iters=5))(f)
    np.testing.assert_allclose(np.asarray(g), -np.linalg.solve(h, np.asarray(w)), rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_mpc_member_result_does_not_depend_on_the_batch():
    """A light-load member's MPC run is the same beside a member whose altitude QP binds (0.6 kg: its QPs
    iterate) as beside another light one (the iterations skipped): the branch is each member's own."""
    from quadload_jax.simulation.batch import batch_params, hover_states, run_batch

    ctrl, gains = mpc.make_mpc(), mpc.mpc_gains()
    m = square_mission()
    cfg = SimConfig(duration=3.0)
    out = []
    for masses in ([0.05, 0.6], [0.05, 0.2]):
        pb = batch_params(make_params(), load_mass=jnp.asarray(masses, jnp.float32))
        res = run_batch(pb, gains, m, hover_states(pb, m), ctrl, cfg, keep_log=True)
        out.append(np.asarray(res.log.quad_pos[0]))
    np.testing.assert_allclose(out[0], out[1], rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def captured():
    """QPs from 10 s of the square mission at 0.3 kg (the controller's own warm starts), in float64: a module
    fixture is built before the per-test ``x64`` marker applies, so it turns float64 on itself."""
    with jax.enable_x64(True):
        p = make_params(0.3, dtype=F64)
        ctrl = mpc.make_mpc(debug_info=True)
        g = mpc.mpc_gains(dtype=F64)
        m = square_mission(dtype=F64)
        infos, cs = capture_qps(p, g, m, plant.hover_state(p), ctrl, n_ctrl=1000)
    assert infos["qp_trans_f"].dtype == jnp.float64
    return infos, cs


@pytest.mark.x64
def test_captured_mission_qps_suboptimality(captured):
    infos, cs = captured
    rng = np.random.default_rng(4)
    upd = np.flatnonzero(np.asarray(infos["qp_trans_updated"]))
    t_steps = rng.choice(upd, 20, replace=False)
    r_steps = rng.choice(len(upd) * 5, 20, replace=False)
    rel = {"trans": [], "rot": []}
    for kind, steps, qpd in (("trans", t_steps, cs.trans_qp), ("rot", r_steps, cs.rot_qp)):
        hs = np.asarray(qpd.hessian)
        for i in steps:
            for ax in range(3):
                f = np.asarray(infos[f"qp_{kind}_f"][i, ax])
                lo = np.asarray(infos[f"qp_{kind}_lo"][i, ax])
                hi = np.asarray(infos[f"qp_{kind}_hi"][i, ax])
                u = np.asarray(infos[f"qp_{kind}_u"][i, ax])
                ex = solve_box_qp(hs[ax], f, lo, hi)
                assert ex.kkt < 1e-9
                if abs(ex.obj) > 0:
                    rel[kind].append((qp.objective(hs[ax], f, u) - ex.obj) / abs(ex.obj))
    for kind, v in rel.items():
        v = np.asarray(v)
        assert np.all(v > -1e-9)
        q = np.quantile(v, [0.5, 0.9, 0.99, 1.0])
        print(f"{kind}: (J_K - J*)/|J*| median {q[0]:.1e}, 90% {q[1]:.1e}, 99% {q[2]:.1e}, max {q[3]:.1e}")
        assert q[1] <= SUBOPT_P99[kind] and q[3] <= SUBOPT_MAX[kind], (kind, q)


# ----------------------------------------------------------------------------------------------------
# Kalman predictor (Eq. 17)


@pytest.mark.parametrize("augmented", [False, True])
def test_dare_gain_and_blocks(augmented):
    dt = 0.05
    a6, b6, c6 = kalman.translational_model(dt)
    if augmented:
        a6, b6, c6 = kalman.augment_disturbance(a6, b6, c6, dt)
    full = kalman.predictor_gain(a6, c6)
    assert kalman.riccati_residual(full) < 1e-12
    # K = A P C' (C P C' + V)^-1 and the estimator is stable
    k = a6 @ full.P @ c6.T @ np.linalg.inv(c6 @ full.P @ c6.T + 1e-4 * np.eye(3))
    np.testing.assert_allclose(full.K, k, atol=1e-12)
    assert np.max(np.abs(np.linalg.eigvals(a6 - full.K @ c6))) < 1.0
    # the per-axis gain is the block of the full gain (W, V diagonal)
    a1, _, c1 = kalman.axis_model(dt, augmented)
    one = kalman.predictor_gain(a1, c1)
    assert kalman.riccati_residual(one) < 1e-12
    for j in range(3):
        rows = [2 * j, 2 * j + 1] + ([6 + j] if augmented else [])
        np.testing.assert_allclose(full.K[rows, j], one.K[:, 0], atol=1e-10)


def test_offset_free_estimator_converges_on_constant_disturbance():
    dt, d_true, gain = 0.05, -2.94, 1.0
    out = {}
    for aug in (False, True):
        a, b, c = kalman.axis_model(dt, aug)
        k = kalman.predictor_gain(a, c, np.array([1e-4, 1e-4, 10.0][: a.shape[0]])).K[:, 0]
        x = np.array([0.0, 0.0])  # true (p, v)
        xh = jnp.zeros((1, a.shape[0]))
        for i in range(400):
            u = 0.3 * math.sin(0.7 * i * dt) - d_true  # hover-like input plus excitation
            xh = kalman.predict_axes(a, b, c, k, xh, jnp.array([gain]), jnp.array([u]), jnp.array([x[0]]))
            x = np.array([x[0] + dt * x[1], x[1] + dt * (gain * u + d_true)])
        out[aug] = (np.asarray(xh[0]), x)
    xh, x = out[True]
    assert xh[2] == pytest.approx(d_true, abs=1e-3) and xh[0] == pytest.approx(x[0], abs=1e-4)
    assert xh[1] == pytest.approx(x[1], abs=1e-3)
    xh, x = out[False]
    assert abs(xh[0] - x[0]) > 0.05  # plain predictor: biased by the unmodelled acceleration


def test_prepared_predictor_gain_is_the_callbacks_and_leaves_no_callback_in_the_program():
    """``prepare_gains`` solves the offset-free predictor's gain on the host: ``init`` then gives the state it
    gives with the in-program callback, bit for bit, for shared and per-member covariances, and the lowered
    program holds no host callback (so the persistent compilation cache can keep it)."""
    ctrl = mpc.make_mpc()
    p = make_params(0.3)
    s0 = plant.hover_state(p)
    obs = Observation(s0, jnp.zeros(3))
    ref = lambda t: reference(square_mission(), t)  # noqa: E731

    def init(g):  # (the gain only: XLA drops the rest of the state)
        return ctrl.init(g, p, obs, ref, jnp.zeros(())).trans_gain

    base = mpc.mpc_gains()
    pair = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), base)  # two members' gains
    for g, scale in ((base, np.ones(3, np.float32)), (pair, np.array([[1, 1, 1], [0.3, 2, 7]], np.float32))):
        g = g._replace(disturbance_cov_scale=jnp.asarray(scale))
        ready = ctrl.prepare_gains(g)
        assert ready.trans_predictor_gain.shape == scale.shape + (3,)
        assert ctrl.prepare_gains(ready) is ready  # already solved: unchanged
        if scale.ndim == 1:  # a gains file holds the gains, not what is solved from them
            assert gains_io.gains_to_dict("mpc", ready) == gains_io.gains_to_dict("mpc", g)
        run = jax.jit(init if scale.ndim == 1 else jax.vmap(init))
        np.testing.assert_array_equal(np.asarray(run(ready)), np.asarray(run(g)))
        assert "callback" in run.lower(g).as_text() and "callback" not in run.lower(ready).as_text()
    # the plain estimator has nothing to solve
    g = mpc.mpc_gains()
    assert mpc.make_mpc(estimator="plain").prepare_gains(g) is g


# ----------------------------------------------------------------------------------------------------
# Closed loop


MASSES = (0.005, 0.3, 0.5)


@pytest.fixture(scope="module")
def piece_runs():
    """20 s of the square mission: offset-free at three masses (singly), plain at 0.3 kg."""
    m = square_mission()
    g = mpc.mpc_gains()
    ctrl = mpc.make_mpc()
    ps = [make_params(ml) for ml in MASSES]
    singles = [simulate(p, g, m, plant.hover_state(p), ctrl, PIECE) for p in ps]
    plain = simulate(ps[1], g, m, plant.hover_state(ps[1]), mpc.make_mpc(estimator="plain"), PIECE)
    return singles, plain


def _piece_batched():
    """The three masses of :func:`piece_runs` in one vmapped call."""
    m = square_mission()
    g = mpc.mpc_gains()
    ctrl = mpc.make_mpc()
    pb = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[make_params(ml) for ml in MASSES])
    s0 = jax.vmap(plant.hover_state)(pb)
    return jax.jit(jax.vmap(lambda p, s: rollout(p, g, m, s, ctrl, PIECE)))(pb, s0)


def test_offset_free_removes_altitude_offset_plain_does_not(piece_runs):
    singles, plain = piece_runs
    ez = {}
    for est, res in (("offset_free", singles[1]), ("plain", plain)):
        assert int(res.status) & plant.STATUS_FATAL == 0
        e, _ = _errors(res)
        ez[est] = np.abs(e[-200:, 2]).max()  # last 2 s
    assert ez["offset_free"] < 2e-3
    assert ez["plain"] > 0.1


def test_closed_loop_stable(piece_runs):
    singles, _ = piece_runs
    for res in singles:
        assert int(res.status) & plant.STATUS_FATAL == 0
        e, eh = _errors(res)
        assert eh.max() < 0.01
        assert np.abs(np.asarray(res.log.euler[:, :2])).max() < math.radians(6.0)


@pytest.mark.slow
def test_vmap_equals_loop(piece_runs):
    singles, _ = piece_runs
    batched = _piece_batched()
    for i, res in enumerate(singles):
        np.testing.assert_allclose(np.asarray(batched.log.quad_pos[i]), np.asarray(res.log.quad_pos),
                                   atol=ATOL)
        assert int(batched.status[i]) == int(res.status)


@pytest.mark.slow
def test_multirate_cond_stays_a_branch_under_vmap():
    """t is unbatched in the rollout, so the translational update's lax.cond is not turned into select."""
    m = square_mission()
    g = mpc.mpc_gains()
    ctrl = mpc.make_mpc()
    pb = jax.vmap(lambda ml: make_params(0.3)._replace(load_mass=ml))(jnp.array([0.1, 0.3]))
    s0 = jax.vmap(plant.hover_state)(pb)
    jaxpr = jax.make_jaxpr(jax.vmap(lambda p, s: rollout(p, g, m, s, ctrl, SimConfig(duration=0.1))))(pb, s0)
    assert "cond[" in str(jaxpr)  # a real conditional survives batching ...
    # ... whereas a batched t would turn it into a select of both branches (the counterfactual):
    p = make_params(0.3)
    ref_fn = lambda tt: reference(m, tt)  # noqa: E731
    obs = Observation(plant.hover_state(p), jnp.zeros(3))
    cs = ctrl.init(g, p, obs, ref_fn, 0.0)
    batched_t = jax.make_jaxpr(jax.vmap(lambda tt: ctrl.apply(g, p, cs, obs, ref_fn, tt, 0.01)[0]))(
        jnp.array([0.0, 0.01]))
    unbatched_t = jax.make_jaxpr(lambda tt: ctrl.apply(g, p, cs, obs, ref_fn, tt, 0.01)[0])(0.0)
    assert "cond[" not in str(batched_t) and "cond[" in str(unbatched_t)
    # and the held steps really skip the update: the tilt command changes only every dt_mpc (5 samples)
    batched = _piece_batched()
    th = np.asarray(batched.log.desired_euler[1, :300, 1])
    changes = np.flatnonzero(np.diff(th) != 0) + 1
    assert changes.size > 10 and np.all(changes % 5 == 0)


@pytest.mark.slow  # the default run checks the weights' gradient against differences (tests/test_tune_more.py)
@pytest.mark.x64
def test_gradient_wrt_weight_is_finite():
    """Reverse mode through the whole closed loop (scan, cond, K-iteration QPs, Kalman, RK4) is finite and
    equals the central difference of the same computed function (step and momentum are differentiable)."""
    p = make_params(0.3, dtype=F64)
    m = square_mission(dtype=F64)
    ctrl = mpc.make_mpc(K=20, K_att=20)
    cfg = SimConfig(duration=0.5, log_every=10)
    s0 = plant.hover_state(p)

    def cost(scale):
        g = mpc.mpc_gains(dtype=F64)
        g = g._replace(y_trans=g.y_trans * scale)
        res = rollout(p, g, m, s0, ctrl, cfg)
        return jnp.mean(jnp.sum((res.log.quad_pos - res.log.ref_pos) ** 2, axis=-1))

    vg = jax.jit(jax.value_and_grad(cost))
    val, grad = vg(jnp.asarray(1.0, F64))
    assert np.isfinite(float(val)) and np.isfinite(float(grad)) and float(grad) != 0.0
    eps = 1e-4
    fd = (vg(jnp.asarray(1.0 + eps, F64))[0] - vg(jnp.asarray(1.0 - eps, F64))[0]) / (2 * eps)
    assert float(grad) == pytest.approx(float(fd), rel=1e-4)


def test_bounds_are_realisable_and_validation():
    p = make_params(0.5)
    g = mpc.mpc_gains()
    rng = np.random.default_rng(5)
    for u1 in (3.0, 9.81, 14.7, 15.5):
        lo, hi = mpc.torque_bounds(g, p, jnp.asarray(u1))
        for _ in range(20):
            u = rng.uniform(np.asarray(lo), np.asarray(hi))
            _, sat = mix(p, jnp.concatenate([jnp.array([u1]), jnp.asarray(u)]))
            assert not bool(sat)
    lo, hi = mpc.trans_bounds(g, p, 25)
    assert float(hi[0, 0]) == pytest.approx(math.radians(6.0))
    assert float(hi[2, 0]) == pytest.approx(0.97 * 4 * 3.13e-5 * float(p.rotor_speed_max) ** 2 - 9.81, rel=1e-5)
    assert mpc.make_mpc() is mpc.make_mpc(dt_mpc=0.05, K=mpc.DEFAULT_ITERS, estimator="offset_free")
    assert mpc.make_mpc() is not mpc.make_mpc(estimator="plain")
    with pytest.raises(ValueError):
        mpc.make_mpc(estimator="nope")
    with pytest.raises(ValueError):
        mpc.make_mpc(dt_mpc=0.035)
    with pytest.raises(ValueError):
        simulate(p, g, square_mission(), plant.hover_state(p), mpc.make_mpc(),
                 SimConfig(duration=0.1, dt=2e-3, log_every=10))
