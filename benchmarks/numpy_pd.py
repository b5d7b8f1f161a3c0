"""A straightforward NumPy implementation of the PD closed loop, for benchmarks/bench_sweep.py.

The same loop as ``quadload_jax`` with the PD cascade (``make_pd()``: feed-forward, exact command rate):
the same plant equations (plant.py: closed-form cable tension, Euler's equations, ZYX angles), the same
rotor mixer with clipping (rotors.py), classical RK4 at 1 ms with the rotor speeds held over the step, the
measured acceleration from the velocity over the last step, a status bitmask, non-finite members frozen,
and the headline metrics folded in at every logged sample (every ``log_every`` steps).  A Python loop over
time steps, each step vectorised over the batch with NumPy arrays (B, ...): what one would write without
JAX.  The command rate that ``jax.jvp`` gives the JAX PD is written out by hand (chain rule of Eq. 13).

    from numpy_pd import simulate_pd
    out = simulate_pd(load_masses, duration=1.0)    # dict of (B,) arrays: e_max_m, phi_max_deg, ..., status
"""

from __future__ import annotations

import math

import numpy as np

# Table 1 and the defaults of quadload_jax.model.params / controllers.pd / mission.square_mission.
M_Q, INERTIA, ARM, B_THRUST, D_DRAG, G = 1.0, np.array([7.5e-3, 7.5e-3, 1.3e-2]), 0.25, 3.13e-5, 7.5e-7, 9.81
W_MAX = math.sqrt((1.0 + 0.6) * 9.81 / (4 * 3.13e-5))
KP_POS, KD_POS = np.array([10.0, 10.0, 20.0]), np.array([8.0, 8.0, 15.0])
KP_ATT, KD_ATT = np.array([50.0, 50.0, 20.0]), np.array([20.0, 20.0, 15.0])
TILT_LIMIT = math.radians(30.0)
START = np.array([0.0, 0.0, 1.5])
DIRECTIONS = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]])
EDGE, T_ACC, T_CRUISE = 1.0, 2.5, 10.0

STATUS_SLACK, STATUS_LOAD_ABOVE, STATUS_SATURATED, STATUS_NONFINITE, STATUS_TILT, STATUS_BELOW = 1, 2, 4, 8, 16, 32


def reference(t: float):
    """Square mission reference at time t (scalar): pos, vel, acc, d(vel)/dt (3,) each."""
    n = DIRECTIONS.shape[0]
    te = 2 * T_ACC + T_CRUISE
    v = EDGE / (T_ACC + T_CRUISE)
    a = v / T_ACC
    k = int(min(max(math.floor(t / te), 0), n - 1))
    tau = min(max(t - k * te, 0.0), te)
    t1, t2 = T_ACC, T_ACC + T_CRUISE
    if tau < t1:
        dist, speed, acc = 0.5 * a * tau**2, a * tau, a
    elif tau < t2:
        dist, speed, acc = 0.5 * a * T_ACC**2 + v * (tau - t1), v, 0.0
    else:
        u = tau - t2
        dist = 0.5 * a * T_ACC**2 + v * T_CRUISE + v * u - 0.5 * a * u**2
        speed, acc = max(v - a * u, 0.0), (-a if tau < te else 0.0)
    corner = START + EDGE * DIRECTIONS[:k].sum(axis=0)
    d = DIRECTIONS[k]
    # d(vel_ref)/dt as jax.jvp gives it in the rollout: mission.reference clips the edge time, whose derivative
    # is 1/2 where tau == 0 exactly.  In the rollout that happens only at t = 0: at 15, 30, 45 s XLA fuses
    # i * dt - k * te into an FMA, so tau is 3e-16 s, not 0 (float64).
    dvel = (0.5 if t == 0.0 else 1.0) * acc * d
    return corner + dist * d, speed * d, acc * d, dvel


def euler_rates(eul, w):
    phi, th = eul[:, 0], eul[:, 1]
    cf, sf, ct, tt = np.cos(phi), np.sin(phi), np.cos(th), np.tan(th)
    p, q, r = w[:, 0], w[:, 1], w[:, 2]
    return np.stack([p + sf * tt * q + cf * tt * r, cf * q - sf * r, (sf * q + cf * r) / ct], axis=1)


def inputs_from_speeds(speeds):
    f = B_THRUST * speeds**2
    c = D_DRAG / B_THRUST
    return np.stack([f.sum(axis=1), f[:, 2] - f[:, 0], f[:, 3] - f[:, 1],
                     c * (f[:, 0] - f[:, 1] + f[:, 2] - f[:, 3])], axis=1)


def mix(u, w_max):
    c = D_DRAG / B_THRUST
    q, y = u[:, 0] / 4.0, u[:, 3] / (4.0 * c)
    f = np.stack([q - u[:, 1] / 2 + y, q - u[:, 2] / 2 - y, q + u[:, 1] / 2 + y, q + u[:, 2] / 2 - y], axis=1)
    clipped = np.clip(f, 0.0, (B_THRUST * w_max**2)[:, None])
    saturated = np.any(clipped != f, axis=1)
    speeds = np.where(clipped > 0, np.sqrt(np.where(clipped > 0, clipped, 1.0) / B_THRUST), 0.0)
    return speeds, saturated


def vector_field(y, speeds, m_l, length):
    """Derivative of the state tuple y = (pos, vel, eul, w, cab, cabr) and (tension, zeta_sq)."""
    pos, vel, eul, w, cab, cabr = y
    u = inputs_from_speeds(speeds)
    phi, th, psi = eul[:, 0], eul[:, 1], eul[:, 2]
    cf, sf, ct, st, cp, sp = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th), np.cos(psi), np.sin(psi)
    zb = np.stack([cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct], axis=1)
    thrust = u[:, :1] * zb
    r, s, dr, ds = cab[:, 0], cab[:, 1], cabr[:, 0], cabr[:, 1]
    zeta_sq = length**2 - r**2 - s**2
    zeta = np.sqrt(np.maximum(zeta_sq, 1e-12))
    d = np.stack([r, s, -zeta], axis=1)
    d_dot = np.stack([dr, ds, (r * dr + s * ds) / zeta], axis=1)
    total = M_Q + m_l
    tension = M_Q * m_l / (total * length) * (np.sum(d_dot**2, axis=1) - np.sum(thrust * d, axis=1) / M_Q)
    ez = np.array([0.0, 0.0, 1.0])
    quad_acc = (thrust + (tension / length)[:, None] * d) / M_Q - G * ez
    load_acc = -(tension / (length * m_l))[:, None] * d - G * ez
    rel = load_acc - quad_acc
    torque = np.stack([ARM * u[:, 1], ARM * u[:, 2], u[:, 3]], axis=1)
    w_dot = (torque - np.cross(w, INERTIA * w)) / INERTIA
    return (vel, quad_acc, euler_rates(eul, w), w_dot, cabr, rel[:, :2]), (tension, zeta_sq)


def pd_command(pos, vel, eul, w, accel, ref):
    """PD cascade: commanded (U1, U2, U3, U4) (B, 4), with the exact rate of the Eq. 13 attitude command."""
    rp, rv, ra, drv = ref
    m = M_Q  # the controller knows only m_q (load-mass estimate 0)
    a = KP_POS * (rp - pos) + KD_POS * (rv - vel) + ra
    da = KP_POS * (rv - vel) + KD_POS * (drv - accel)  # d/dt along the motion (d a_ref/dt = 0)
    rates = euler_rates(eul, w)
    phi, th = eul[:, 0], eul[:, 1]
    cf, sf, ct, st = np.cos(phi), np.sin(phi), np.cos(th), np.sin(th)
    cc = cf * ct
    u1_raw = m * (G + a[:, 2]) / cc
    floor = 0.1 * m * G
    u1 = np.maximum(u1_raw, floor)
    du1_raw = m * da[:, 2] / cc + m * (G + a[:, 2]) * (sf * ct * rates[:, 0] + cf * st * rates[:, 1]) / cc**2
    du1 = np.where(u1_raw > floor, du1_raw, np.where(u1_raw == floor, 0.5 * du1_raw, 0.0))
    smax = math.sin(TILT_LIMIT)
    x = -m * a[:, 1] / u1
    dx = -m * (da[:, 1] * u1 - a[:, 1] * du1) / u1**2
    xc = np.clip(x, -smax, smax)
    phi_d = np.arcsin(xc)
    dphi_d = np.where(np.abs(x) < smax, dx, 0.0) / np.sqrt(1.0 - xc**2)
    c, s = np.cos(phi_d), np.sin(phi_d)
    den = u1 * c
    yv = m * a[:, 0] / den
    dyv = m * (da[:, 0] * den - a[:, 0] * (du1 * c - u1 * s * dphi_d)) / den**2
    yc = np.clip(yv, -smax, smax)
    th_d = np.arcsin(yc)
    dth_d = np.where(np.abs(yv) < smax, dyv, 0.0) / np.sqrt(1.0 - yc**2)
    zeros = np.zeros_like(phi_d)
    e = np.stack([phi_d, th_d, zeros], axis=1) - eul
    de = np.stack([dphi_d, dth_d, zeros], axis=1) - rates
    scale = np.array([INERTIA[0] / ARM, INERTIA[1] / ARM, INERTIA[2]])
    u234 = scale * (KP_ATT * e + KD_ATT * de)
    return np.concatenate([u1[:, None], u234], axis=1)


def simulate_pd(load_masses, duration: float = 1.0, dt: float = 1e-3, log_every: int = 10, cable_length=0.5,
                dtype=np.float64) -> dict:
    """Run the PD closed loop for every load mass (B members at once) from hover at the mission start.

    Returns:
      dict of (B,) arrays: e_max_m, e_max_z_m, phi_max_deg, theta_max_deg, swing_max_deg, status, and
      final_state (the state tuple).
    """
    m_l = np.asarray(load_masses, dtype=dtype)
    n = m_l.shape[0]
    length = np.full(n, cable_length, dtype=dtype)
    w_max = np.full(n, W_MAX, dtype=dtype)
    z3 = np.zeros((n, 3), dtype)
    y = (np.tile(START.astype(dtype), (n, 1)), z3.copy(), z3.copy(), z3.copy(), np.zeros((n, 2), dtype),
         np.zeros((n, 2), dtype))
    prev_vel = y[1].copy()
    status = np.zeros(n, np.int64)
    e_max = np.zeros(n, dtype)
    ez_max = np.zeros(n, dtype)
    tilt_max = np.zeros((n, 2), dtype)
    swing_max = np.zeros(n, dtype)
    deg = 180.0 / math.pi
    n_steps = int(round(duration / dt))
    for i in range(n_steps):
        t = i * dt
        pos, vel, eul, w, cab, cabr = y
        ref = reference(t)
        if i % log_every == 0:  # a logged sample: fold it into the metrics
            err = ref[0] - pos
            e_max = np.maximum(e_max, np.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2))
            ez_max = np.maximum(ez_max, np.abs(err[:, 2]))
            tilt_max = np.maximum(tilt_max, np.abs(eul[:, :2]) * deg)
            rs = np.sqrt(np.sum(cab**2, axis=1))
            swing_max = np.maximum(swing_max, np.arcsin(np.clip(rs / length, 0.0, 1.0)) * deg)
        accel = (vel - prev_vel) / dt
        u = pd_command(pos, vel, eul, w, accel, ref)
        speeds, sat = mix(u, w_max)
        status |= np.where(sat, STATUS_SATURATED, 0)
        # RK4 with the rotor speeds held over the step
        k1, (tension, zeta_sq) = vector_field(y, speeds, m_l, length)
        k2, _ = vector_field(tuple(a + 0.5 * dt * b for a, b in zip(y, k1)), speeds, m_l, length)
        k3, _ = vector_field(tuple(a + 0.5 * dt * b for a, b in zip(y, k2)), speeds, m_l, length)
        k4, _ = vector_field(tuple(a + dt * b for a, b in zip(y, k3)), speeds, m_l, length)
        new = tuple(a + (dt / 6.0) * (p + 2 * q + 2 * r + s) for a, p, q, r, s in zip(y, k1, k2, k3, k4))
        finite = np.all(np.isfinite(np.concatenate([x.reshape(n, -1) for x in new], axis=1)), axis=1)
        tilt = np.maximum(np.abs(eul[:, 0]), np.abs(eul[:, 1]))
        status |= np.where(tension < 0, STATUS_SLACK, 0) | np.where(zeta_sq <= 0, STATUS_LOAD_ABOVE, 0)
        status |= np.where(tilt > math.radians(6.0), STATUS_TILT, 0) | np.where(pos[:, 2] < 0, STATUS_BELOW, 0)
        status |= np.where(finite, 0, STATUS_NONFINITE)
        prev_vel = vel
        y = tuple(np.where(finite.reshape((n,) + (1,) * (a.ndim - 1)), b, a) for a, b in zip(y, new))
    return {"e_max_m": e_max, "e_max_z_m": ez_max, "phi_max_deg": tilt_max[:, 0], "theta_max_deg": tilt_max[:, 1],
            "swing_max_deg": swing_max, "status": status, "final_state": y}


def check_against_jax(duration: float = 16.0, n: int = 8) -> float:
    """Largest relative difference of the headline metrics from quadload_jax's PD (float64)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from quadload_jax.missions.square import square_mission
    from quadload_jax.model.params import make_params
    from quadload_jax.simulation.rollout import SimConfig
    from quadload_jax.simulation.batch import sweep_load_masses
    from quadload_jax.controllers.registry import get_controller

    masses = np.linspace(0.005, 0.5, n)
    ctrl, gains = get_controller("pd", dtype=jnp.float64)
    ref = sweep_load_masses(masses, ctrl, gains, make_params(0.3, dtype=jnp.float64),
                            square_mission(dtype=jnp.float64), SimConfig(duration=duration), keep_log=False)
    out = simulate_pd(masses, duration=duration)
    worst = 0.0
    for k in ("e_max_m", "e_max_z_m", "phi_max_deg", "theta_max_deg", "swing_max_deg"):
        a = np.asarray(ref.metrics[k])
        worst = max(worst, float(np.max(np.abs(a - out[k]) / np.abs(a))))
    assert np.array_equal(np.asarray(ref.status), out["status"])
    return worst


if __name__ == "__main__":
    import sys
    import time

    if "--check" in sys.argv:
        w = check_against_jax()
        print(f"NumPy vs quadload_jax PD (float64, 16 s, 8 masses): metrics agree to {w:.1e} relative, statuses equal")
        sys.exit(0)
    t0 = time.perf_counter()
    out = simulate_pd(np.linspace(0.005, 0.5, 64), duration=1.0)
    el = time.perf_counter() - t0
    print(f"64 members x 1 s: {el:.2f} s ({64 * 1000 / el:.3g} plant steps/s); e_max (mm) "
          f"{out['e_max_m'].min() * 1e3:.3f}..{out['e_max_m'].max() * 1e3:.3f}")
