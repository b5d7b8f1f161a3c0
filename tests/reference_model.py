"""Independent NumPy/SciPy reference model: quadrotor with a cable-suspended point load.

Used by the tests to check the JAX implementation; it deliberately shares no
code or formulation with ``quadload_jax`` (no jax import).

Conventions
-----------
* World frame: right-handed, z UP, gravity ``-g e_z``; SI units (m, s, kg, N, rad).
* Attitude: unit quaternion ``q = (w, x, y, z)`` mapping body to world,
  ``v_world = R(q) v_body``, propagated by ``qdot = 0.5 q (x) (0, Omega)`` with
  body rates ``Omega`` [rad/s] in the BODY frame (not Euler angles).
* Euler angles (I/O only): ZYX, ``R = Rz(psi) Ry(theta) Rx(phi)``; phi roll,
  theta pitch, psi yaw [rad].
* Load: point mass at Cartesian ``p_L`` [m, world], joined to the vehicle CoG
  ``p`` by a massless rigid cable of length L.  The holonomic constraint
  ``|p_L - p|^2 = L^2`` is enforced by a Lagrange multiplier ``lam`` [N/m],
  index-reduced to acceleration level and solved as a 7x7 KKT system with
  ``numpy.linalg.solve`` every RHS call.  Tension ``T = lam * L`` [N] (> 0 taut).

State vector (19,): p(3), v(3), q(4), Omega(3), p_L(3), v_L(3).
"""
import numpy as np
from scipy.integrate import solve_ivp


def default_params():
    """Default parameters (SI units).

    Keys: quad_mass [kg], inertia (3,) diag(Ix, Iy, Iz) [kg m^2] in body axes,
    arm_length [m], thrust_coeff b [N s^2], drag_coeff d [N m s^2],
    load_mass [kg], cable_length [m], gravity [m/s^2].
    """
    return dict(quad_mass=1.0, inertia=np.array([7.5e-3, 7.5e-3, 1.3e-2]),
                arm_length=0.25, thrust_coeff=3.13e-5, drag_coeff=7.5e-7,
                load_mass=0.3, cable_length=0.5, gravity=9.81)


def euler_zyx_to_quat(phi, theta, psi):
    """ZYX Euler angles [rad] -> unit quaternion (w, x, y, z), body-to-world."""
    cr, sr = np.cos(phi / 2), np.sin(phi / 2)
    cp, sp = np.cos(theta / 2), np.sin(theta / 2)
    cy, sy = np.cos(psi / 2), np.sin(psi / 2)
    return np.array([cr * cp * cy + sr * sp * sy,
                     sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy])


def quat_to_euler_zyx(q):
    """Quaternion(s) (..., 4) (w, x, y, z) -> ZYX Euler angles (..., 3) [phi, theta, psi] rad.

    The input is normalised first.  theta is in [-pi/2, pi/2].
    """
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    phi = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    theta = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    psi = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([phi, theta, psi], axis=-1)


def quat_to_rotmat(q):
    """Rotation matrix (3, 3) body->world of quaternion q = (w, x, y, z) (assumed unit)."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _rotor_inputs(params, w_rot):
    """Rotor speeds (4,) [rad/s] -> (U1 [N], body torque tau (3,) [N m])."""
    F = params['thrust_coeff'] * np.asarray(w_rot, float) ** 2
    Q = params['drag_coeff'] * np.asarray(w_rot, float) ** 2
    U1 = F.sum()
    U2, U3 = -F[0] + F[2], -F[1] + F[3]
    U4 = Q[0] - Q[1] + Q[2] - Q[3]
    l = params['arm_length']
    return U1, np.array([l * U2, l * U3, U4])


def _kkt_solve(params, p, v, R, U1, pL, vL):
    """Solve the 7x7 index-reduced KKT system.

    Unknowns [a_q (3), a_L (3), lam]:
      m_q a_q - lam r = R (0,0,U1) - m_q g e_z
      m_L a_L + lam r = -m_L g e_z
      r.(a_L - a_q)   = -|v_L - v|^2,   with r = p_L - p.
    Returns (a_q [m/s^2], a_L [m/s^2], lam [N/m]), all world frame.
    """
    mq, mL, g = params['quad_mass'], params['load_mass'], params['gravity']
    r, dv = pL - p, vL - v
    A = np.zeros((7, 7))
    A[0:3, 0:3] = mq * np.eye(3)
    A[3:6, 3:6] = mL * np.eye(3)
    A[0:3, 6], A[3:6, 6] = -r, r
    A[6, 0:3], A[6, 3:6] = -r, r
    ez = np.array([0.0, 0.0, 1.0])
    rhs = np.concatenate([R @ (U1 * ez) - mq * g * ez, -mL * g * ez, [-dv @ dv]])
    sol = np.linalg.solve(A, rhs)
    return sol[0:3], sol[3:6], sol[6]


def _rhs(t, s, params, rotor_speed_fn):
    """Time derivative of the 19-state vector (see module docstring).

    The quaternion is NOT normalised here (no stabilisation term either); its
    norm drift under DOP853 at tight tolerances is negligible, and outputs are
    normalised when converted to Euler angles.
    """
    p, v, q, Om, pL, vL = s[0:3], s[3:6], s[6:10], s[10:13], s[13:16], s[16:19]
    U1, tau = _rotor_inputs(params, rotor_speed_fn(t))
    aq, aL, _ = _kkt_solve(params, p, v, quat_to_rotmat(q), U1, pL, vL)
    w, qv = q[0], q[1:]
    qdot = 0.5 * np.concatenate([[-qv @ Om], w * Om + np.cross(qv, Om)])
    I = np.asarray(params['inertia'], float)
    Omdot = (-np.cross(Om, I * Om) + tau) / I
    return np.concatenate([v, aq, qdot, Omdot, vL, aL])


def simulate_reference(params, init, rotor_speed_fn, t_eval, rtol=1e-12, atol=1e-12):
    """Integrate the quadrotor + suspended load with solve_ivp(DOP853).

    params : dict as from default_params().
    init : dict with quad_pos (3,) [m], quad_vel (3,) [m/s] (world),
        euler (3,) [phi, theta, psi] rad (ZYX), body_rates (3,) [rad/s] (body),
        load_pos (3,) [m], load_vel (3,) [m/s] (world; must satisfy
        |p_L - p| = L and (p_L - p).(v_L - v) = 0).
    rotor_speed_fn : callable t [s] -> (4,) rotor speeds [rad/s].
    t_eval : (K,) output times [s], starting at 0.
    Quaternion handling: integrated un-normalised; normalised only when
    converted to Euler angles for output.  No constraint stabilisation.

    Returns dict of numpy arrays with leading axis K: t [s], quad_pos [m],
    quad_vel [m/s], euler [rad] (ZYX), body_rates [rad/s], load_pos [m],
    load_vel [m/s], cable_tension [N] (lam*L), constraint_error [m] (|p_L-p|-L),
    plus quat (K, 4) (normalised).
    """
    t_eval = np.asarray(t_eval, float)
    s0 = np.concatenate([init['quad_pos'], init['quad_vel'],
                         euler_zyx_to_quat(*init['euler']), init['body_rates'],
                         init['load_pos'], init['load_vel']]).astype(float)
    sol = solve_ivp(_rhs, (t_eval[0], t_eval[-1]), s0, method='DOP853', t_eval=t_eval,
                    rtol=rtol, atol=atol, args=(params, rotor_speed_fn))
    if not sol.success:
        raise RuntimeError(sol.message)
    S = sol.y.T
    p, v, q, Om, pL, vL = S[:, 0:3], S[:, 3:6], S[:, 6:10], S[:, 10:13], S[:, 13:16], S[:, 16:19]
    qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    L = params['cable_length']
    tension = np.empty(len(t_eval))
    for k, tk in enumerate(sol.t):
        U1, _ = _rotor_inputs(params, rotor_speed_fn(tk))
        tension[k] = _kkt_solve(params, p[k], v[k], quat_to_rotmat(qn[k]), U1, pL[k], vL[k])[2] * L
    return dict(t=sol.t, quad_pos=p, quad_vel=v, euler=quat_to_euler_zyx(qn), body_rates=Om,
                load_pos=pL, load_vel=vL, cable_tension=tension,
                constraint_error=np.linalg.norm(pL - p, axis=1) - L, quat=qn)


def energy(params, out):
    """Total mechanical energy (K,) [J]: 0.5 m_q|v|^2 + 0.5 m_L|v_L|^2
    + 0.5 Omega.(I Omega) + m_q g z + m_L g z_L (z up, zero at z = 0)."""
    mq, mL, g = params['quad_mass'], params['load_mass'], params['gravity']
    I = np.asarray(params['inertia'], float)
    v, vL, Om = out['quad_vel'], out['load_vel'], out['body_rates']
    return (0.5 * mq * np.sum(v ** 2, 1) + 0.5 * mL * np.sum(vL ** 2, 1)
            + 0.5 * np.sum(Om * (I * Om), 1)
            + mq * g * out['quad_pos'][:, 2] + mL * g * out['load_pos'][:, 2])


if __name__ == '__main__':
    prm = default_params()
    ang = np.deg2rad([10.0, -5.0, 30.0])
    assert np.allclose(quat_to_euler_zyx(euler_zyx_to_quat(*ang)), ang)
    a, L = np.deg2rad(10.0), prm['cable_length']
    p0 = np.array([0.0, 0.0, 1.0])
    init = dict(quad_pos=p0, quad_vel=np.zeros(3), euler=np.zeros(3), body_rates=np.zeros(3),
                load_pos=p0 + L * np.array([np.sin(a), 0.0, -np.cos(a)]), load_vel=np.zeros(3))
    w_h = np.sqrt((prm['quad_mass'] + prm['load_mass']) * prm['gravity'] / (4 * prm['thrust_coeff']))
    t = np.linspace(0.0, 2.0, 401)
    for name, w in [('hover', w_h), ('rotors off', 0.0)]:
        out = simulate_reference(prm, init, lambda tt, w=w: np.full(4, w), t)
        E = energy(prm, out)
        ce = np.max(np.abs(out['constraint_error']))
        print(f"{name:10s} w={w:8.3f} rad/s  max|constraint err|={ce:.3e} m  "
              f"energy drift max|E-E0|={np.max(np.abs(E - E[0])):.3e} J  "
              f"T0={out['cable_tension'][0]:.4f} N")
        assert ce < 1e-9
