"""Independent event-driven reference for the hybrid taut/slack cable (NumPy + ``scipy.integrate.solve_ivp``).

Two point masses in Cartesian coordinates, world frame z up: the vehicle (mass m_q, a vertical force
``force_z(t)`` N, e.g. rotor thrust plus a push; no attitude) and the load (mass m_L), gravity ``-g e_z`` on
both, a massless inextensible cable of length L between them.  The state is
``y = (p_q, v_q, p_L, v_L)``, (12,), m and m/s.

* Slack: both move freely.  Terminal event ``|d| - L`` (d = p_L - p_q) crossing upwards: the cable tautens.
  The positions are put on ``|d| = L`` (the event is located to solve_ivp's root tolerance; the centre of
  mass is kept) and the impulse ``J = (1 + e) u m_q m_L / (m_q + m_L)`` along ``n = d / |d|`` with
  ``u = n.(v_L - v_q)`` is applied.  With e = 0 the cable is taut afterwards; with e > 0 the load rebounds
  and the motion stays slack.
* Taut: the constraint ``|d| = L`` with the tension from its second derivative,
  ``T = mu (|dv|^2 - d.F / m_q) / |d|``, mu = m_q m_L / (m_q + m_L), F = force_z e_z (derived here from
  ``d.d'' + |d'|^2 = 0`` with ``d'' = -T n / mu - F / m_q``).  Terminal event T crossing downwards: slack.

Each event restarts the integration (DOP853, rtol = atol = 1e-13 by default); ``breakpoints`` are times
where ``force_z`` has a kink (the integration is restarted there too, so no step straddles one).
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

E_Z = np.array([0.0, 0.0, 1.0])


class Reference:
    """Piecewise solution: ``segments`` [(t0, t1, mode, OdeSolution)], ``events`` [(t, kind, J N s)] with
    kind 'taut' (cable jerked tight), 'rebound' (jerk with e > 0, stays slack) or 'slack'."""

    def __init__(self):
        self.segments = []
        self.events = []

    def state_at(self, t: float) -> np.ndarray:
        """State (12,) at time t (the right limit at an event time: after the jerk)."""
        for t0, t1, _, sol in reversed(self.segments):
            if t0 <= t <= t1:
                return sol(t)
        raise ValueError(f"t = {t} outside the reference's span")

    def event_times(self, kind: str) -> list:
        return [t for t, k, _ in self.events if k == kind]


def simulate(m_q, m_l, length, g, force_z, x0, t_end, *, slack=True, restitution=0.0, breakpoints=(),
             rtol=1e-13, atol=1e-13) -> Reference:
    """Integrate from ``x0`` (12,) over [0, t_end] starting slack (``slack=True``) or taut."""
    mu = m_q * m_l / (m_q + m_l)

    def split(y):
        return y[0:3], y[3:6], y[6:9], y[9:12]

    def tension(t, y):
        pq, vq, pl, vl = split(y)
        d, dv = pl - pq, vl - vq
        return mu * (dv @ dv - d @ (force_z(t) * E_Z) / m_q) / np.linalg.norm(d)

    def rhs_free(t, y):
        _, vq, _, vl = split(y)
        return np.concatenate([vq, force_z(t) * E_Z / m_q - g * E_Z, vl, -g * E_Z])

    def rhs_taut(t, y):
        pq, vq, pl, vl = split(y)
        d = pl - pq
        n = d / np.linalg.norm(d)
        tn = tension(t, y) * n
        return np.concatenate([vq, (force_z(t) * E_Z + tn) / m_q - g * E_Z, vl, -tn / m_l - g * E_Z])

    def gap(t, y):
        pq, _, pl, _ = split(y)
        return np.linalg.norm(pl - pq) - length

    gap.terminal, gap.direction = True, 1.0
    tension.terminal, tension.direction = True, -1.0

    ref = Reference()
    stops = sorted({float(b) for b in breakpoints if 0 < b < t_end} | {float(t_end)})
    t, y, is_slack = 0.0, np.asarray(x0, dtype=float), bool(slack)
    for stop in stops:
        while t < stop:
            rhs, ev = (rhs_free, gap) if is_slack else (rhs_taut, tension)
            sol = solve_ivp(rhs, (t, stop), y, method="DOP853", rtol=rtol, atol=atol, events=ev,
                            dense_output=True)
            if sol.status < 0:
                raise RuntimeError(sol.message)
            t_hit = sol.t_events[0]
            t1 = float(t_hit[0]) if len(t_hit) else stop
            ref.segments.append((t, t1, "slack" if is_slack else "taut", sol.sol))
            y = sol.sol(t1) if len(t_hit) else sol.y[:, -1]
            t = t1
            if not len(t_hit):
                break
            if is_slack:
                y, j, taut = _jerk(y, m_q, m_l, length, restitution)
                ref.events.append((t, "taut" if taut else "rebound", j))
                is_slack = not taut
            else:
                ref.events.append((t, "slack", 0.0))
                is_slack = True
        t = stop
    return ref


def _jerk(y, m_q, m_l, length, e):
    """The cable jerks tight at state y: put |d| = L (centre of mass kept), apply the impulse."""
    pq, vq, pl, vl = y[0:3], y[3:6], y[6:9], y[9:12]
    total = m_q + m_l
    d = pl - pq
    dist = np.linalg.norm(d)
    n = d / dist
    excess = dist - length
    pq, pl = pq + (m_l / total) * excess * n, pl - (m_q / total) * excess * n
    u = max(float(n @ (vl - vq)), 0.0)
    j = (1.0 + e) * u * m_q * m_l / total
    vq, vl = vq + j * n / m_q, vl - j * n / m_l
    taut = e == 0.0 or e * u < 1e-9
    return np.concatenate([pq, vq, pl, vl]), j, taut
