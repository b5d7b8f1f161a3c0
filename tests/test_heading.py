"""``yaw=heading`` (quadload_jax.missions.heading): the reference yaw is the direction of the horizontal reference
velocity wherever the path moves, continuous (unwrapped), held at rest, with finite derivatives everywhere;
orbits in closed form, waypoint and sampled paths through knots."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.cli import main
from quadload_jax.missions.heading import Heading
from quadload_jax.missions.spec import parse_mission
from quadload_jax.missions.library import mission_reference, scale_mission, total_duration
from quadload_jax.controllers.common import tilt_command
from quadload_jax.model.plant import rotation_matrix


def _files(tmp_path):
    wp = tmp_path / "wp.csv"  # a 3-D path that turns left and right, through more than a full turn
    wp.write_text("x,y,z\n0,0,1.5\n1,0,2\n1,1,1.5\n0,1,1\n1,0,1.5\n")
    back = tmp_path / "back.csv"  # out and back: the path stops and reverses
    back.write_text("x,y,z\n0,0,1.5\n1,0,1.5\n0,0,1.5\n")
    ts = np.linspace(0.0, 6.0, 61)
    ramp = np.minimum(ts, 1.0) * np.minimum(6.0 - ts, 1.0)
    rows = ["t,x,y,z,vx,vy,vz,ax,ay,az"] + [
        f"{t},{np.cos(t)},{np.sin(t)},1.5,{-np.sin(t) * r},{np.cos(t) * r},0,0,0,0" for t, r in zip(ts, ramp)]
    sampled = tmp_path / "s.csv"
    sampled.write_text("\n".join(rows) + "\n")
    return {"circle": "circle:radius=1,period=8,yaw=heading",
            "lemniscate": "lemniscate:size=1,period=6,laps=1,ramp=3,yaw=heading",
            "waypoints": f"waypoints:{wp},yaw=heading,hover=2",
            "reversal": f"waypoints:{back},yaw=heading,hover=2",
            "sampled": f"waypoints:{sampled},yaw=heading"}


@jax.jit
def _trace(m, ts):
    """yaw, velocity and the yaw's time derivative (jvp) of mission ``m`` at times ``ts``."""
    def at(t):
        ref = mission_reference(m, t)
        _, rate = jax.jvp(lambda s: mission_reference(m, s).yaw, (t,), (jnp.ones(()),))
        return ref.yaw, ref.vel, rate

    return jax.vmap(at)(ts)


@pytest.mark.x64
@pytest.mark.parametrize("name", ["circle", "lemniscate", "waypoints", "reversal", "sampled"])
def test_yaw_is_the_heading_of_the_velocity_continuous_and_held_at_rest(tmp_path, name):
    m = parse_mission(_files(tmp_path)[name], settle_time=1.0, dtype=jnp.float64)
    assert isinstance(m.yaw, Heading)
    ts = jnp.linspace(0.0, total_duration(m), 20001)
    yaw, vel, rate = (np.asarray(x) for x in _trace(m, ts))
    assert np.all(np.isfinite(yaw)) and np.all(np.isfinite(rate))
    speed = np.hypot(vel[:, 0], vel[:, 1])
    fast = speed > 0.01 * speed.max()
    wrapped = np.angle(np.exp(1j * (yaw - np.arctan2(vel[:, 1], vel[:, 0]))))
    np.testing.assert_allclose(wrapped[fast], 0.0, atol=1e-9)
    # continuous: no 2 pi jumps; where the path moves, steps as small as the heading rate allows
    steps = np.abs(np.diff(yaw))
    assert steps.max() < 1.0, steps.max()
    dt = float(ts[1] - ts[0])
    both = fast[1:] & fast[:-1]
    assert np.all(steps[both] <= 1.01 * np.maximum(np.abs(rate[1:]), np.abs(rate[:-1]))[both] * dt + 1e-9)
    # held at rest: before the first and after the last motion, the heading of that motion
    first, last = np.argmax(fast), fast.size - 1 - np.argmax(fast[::-1])
    np.testing.assert_allclose(yaw[:first], yaw[first], atol=0.05)
    np.testing.assert_allclose(yaw[last:], yaw[last], atol=0.05)
    assert np.ptp(yaw[ts < 1.0]) < 1e-12 and np.ptp(yaw[-50:]) < 1e-12  # settle and final hover: constant
    # the rate is the derivative: central differences where the path moves (a sampled path's velocity is
    # linear between its samples, so its heading rate jumps there: away from them)
    fd = (yaw[2:] - yaw[:-2]) / (2 * dt)
    inner = fast[2:] & fast[1:-1] & fast[:-2]
    if name == "sampled":
        tm = np.asarray(ts)[1:-1] - 1.0
        inner &= np.abs(tm - np.round(tm, 1)) > 2 * dt
    np.testing.assert_allclose(fd[inner], rate[1:-1][inner], rtol=1e-3, atol=1e-3 * np.abs(rate).max())
    if name == "reversal":  # the out-and-back path turns round where it stops
        assert abs(abs(yaw[-1] - yaw[0]) - np.pi) < 1e-9
    if name == "circle":  # counter-clockwise, first towards +y: phi + pi/2, three laps in all
        assert yaw[0] == pytest.approx(np.pi / 2) and yaw[-1] == pytest.approx(np.pi / 2 + 6 * np.pi)


def test_heading_is_unchanged_by_scaling_and_its_gradients_are_finite_in_float32(tmp_path):
    m = parse_mission(_files(tmp_path)["waypoints"])
    ts = jnp.linspace(0.0, total_duration(m), 4001)
    ks = jnp.asarray([0.5, 1.0, 3.0])

    @jax.jit
    def yaws(ks):
        def one(k):
            sm = scale_mission(m, k)
            yaw = lambda s: mission_reference(sm, s).yaw  # noqa: E731
            return jax.vmap(lambda t: (yaw(t), jax.grad(yaw)(t)))(ts)
        return jax.vmap(one)(ks)

    yaw, grad = (np.asarray(x) for x in yaws(ks))
    assert np.all(np.isfinite(yaw)) and np.all(np.isfinite(grad))
    # float32 rounding of the slow velocities near rest turns their direction by up to ~1e-4 rad
    np.testing.assert_allclose(yaw[0], yaw[1], atol=5e-4)
    np.testing.assert_allclose(yaw[2], yaw[1], atol=5e-4)
    # and an orbit's, through the size as well (reverse mode, as tuning differentiates)
    c = parse_mission("lemniscate:size=1,period=6,laps=1,yaw=heading")
    g = jax.jit(jax.vmap(jax.grad(lambda t, k: mission_reference(scale_mission(c, k), t).yaw, argnums=(0, 1)),
                         in_axes=(0, None)))(ts * 2.0, 1.0)
    assert np.all(np.isfinite(np.asarray(g[0]))) and np.all(np.asarray(g[1]) == 0.0)


@pytest.mark.x64
def test_the_tilt_command_points_the_thrust_along_the_demand_at_any_heading():
    """(phi_d, theta_d, psi_d) from tilt_command(..., yaw=psi_d), at the attitude it commands (Eq. 13 divides
    by the measured cos phi cos theta: its fixed point): U1 R(phi_d, theta_d, psi_d) e_3 = m (a + g e_3)
    (Z-Y-X Euler angles), for random demands and headings; yaw=0 is the paper's Eq. 13 to the bit."""
    rng = np.random.default_rng(3)
    level = jnp.zeros(3)
    for _ in range(20):
        a = jnp.asarray(rng.uniform(-3, 3, 3))
        psi = float(rng.uniform(-np.pi, np.pi))
        euler = level
        for _ in range(60):
            u1, phi, theta = tilt_command(a, euler, 1.2, 9.81, jnp.asarray(1.2), yaw=psi)
            euler = jnp.stack([phi, theta, jnp.asarray(psi)])
        thrust = float(u1) * np.asarray(rotation_matrix(euler)[:, 2])
        np.testing.assert_allclose(thrust, 1.2 * np.asarray(a + jnp.asarray([0.0, 0.0, 9.81])), atol=1e-9)
    a = jnp.asarray([1.0, -2.0, 0.5])
    assert [float(v) for v in tilt_command(a, level, 1.2, 9.81, 0.5, yaw=0.0)] == \
        [float(v) for v in tilt_command(a, level, 1.2, 9.81, 0.5)]


@pytest.mark.slow
def test_simulate_flies_a_heading_circle(tmp_path):
    # the command path: parsed by simulate, read by PD as reference_fn(t).yaw (the desired yaw it logs), the
    # vehicle starts on the first heading and flies the whole circle with its yaw on the tangent.
    out = tmp_path / "y.npz"
    spec = "circle:radius=1,period=8,laps=1,hover=1,yaw=heading"
    assert main(["simulate", "--controller", "pd", "--mission", spec, "--out", str(out)]) == 0
    log = np.load(out)
    m = parse_mission(spec)
    ref = np.asarray(jax.vmap(lambda t: mission_reference(m, t).yaw)(jnp.asarray(log["t"])))
    np.testing.assert_allclose(log["desired_euler"][:, 2], ref, atol=1e-6)
    assert ref[0] == pytest.approx(np.pi / 2) and log["euler"][0, 2] == pytest.approx(np.pi / 2)
    err = (log["euler"][:, 2] - ref + np.pi) % (2 * np.pi) - np.pi
    assert np.max(np.abs(err)) < 0.02
    assert int(log["final_status"]) == 0
    e_xy = np.hypot(*(log["ref_pos"][:, :2] - log["quad_pos"][:, :2]).T)
    assert np.max(e_xy) < 0.03
