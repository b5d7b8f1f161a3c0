"""The square mission of Sec. 4.1: profile, distances, continuity, derivatives (float32, as users run it); the
optional settle hover before it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.missions.square import (SQUARE_DIRECTIONS, maneuver_starts, mission_duration, peak_acceleration,
                                  phase_changes, cruise_speed, reference, square_mission, _edge_profile, edge_duration)


def test_paper_profile_numbers():
    m = square_mission()
    assert mission_duration(m) == 75.0
    assert abs(float(cruise_speed(m)) - 0.08) < 1e-8
    assert abs(float(peak_acceleration(m)) - 0.032) < 1e-8


def test_square_corners_and_hover():
    m = square_mission()
    corners = {0.0: (0, 0), 15.0: (1, 0), 30.0: (1, 1), 45.0: (0, 1), 60.0: (0, 0), 75.0: (0, 0)}
    for t, (x, y) in corners.items():
        r = reference(m, jnp.asarray(t))
        np.testing.assert_allclose(r.pos, [x, y, 1.5], atol=2e-6)
        np.testing.assert_allclose(r.vel, 0.0, atol=2e-6)
    r = reference(m, jnp.asarray(7.5))
    np.testing.assert_allclose(r.vel, [0.08, 0, 0], atol=2e-6)
    np.testing.assert_allclose(reference(m, jnp.asarray(1.0)).acc, [0.032, 0, 0], atol=2e-6)
    np.testing.assert_allclose(reference(m, jnp.asarray(58.0)).acc, [0, 0.032, 0], atol=2e-6)  # -y decel


@pytest.mark.parametrize("edge", [1.0, 0.5, 2.0])
def test_velocity_and_acceleration_are_derivatives(edge):
    m = square_mission(edge_length=edge)
    ts = jnp.linspace(0.013, 74.9, 777)
    pos_dot = jax.jit(jax.vmap(lambda t: jax.jvp(lambda s: reference(m, s).pos, (t,), (jnp.ones(()),))[1]))(ts)
    vel_dot = jax.jit(jax.vmap(lambda t: jax.jvp(lambda s: reference(m, s).vel, (t,), (jnp.ones(()),))[1]))(ts)
    refs = jax.jit(jax.vmap(lambda t: reference(m, t)))(ts)
    np.testing.assert_allclose(pos_dot, refs.vel, atol=2e-6)
    np.testing.assert_allclose(vel_dot, refs.acc, atol=2e-6)
    # position continuous and distance per edge = edge length
    fine = jax.jit(jax.vmap(lambda t: reference(m, t).pos))(jnp.linspace(0, 75, 75001))
    assert float(jnp.max(jnp.abs(jnp.diff(fine, axis=0)))) < 1.01 * float(cruise_speed(m)) * 1e-3
    np.testing.assert_allclose(reference(m, jnp.asarray(15.0)).pos[0], edge, atol=2e-6)


def test_episode_starts_follow_the_paper():
    m = square_mission()
    np.testing.assert_allclose(maneuver_starts(m, 1), [15, 27.5, 45, 57.5])
    np.testing.assert_allclose(maneuver_starts(m, 0), [0, 12.5, 30, 42.5])


def test_bad_mission_is_refused():
    with pytest.raises(ValueError):
        square_mission(edge_length=-1.0)
    with pytest.raises(ValueError):
        square_mission(accel_time=0.0)
    with pytest.raises(ValueError):
        square_mission(accel_time=-1.0)
    with pytest.raises(ValueError):
        square_mission(settle_time=-1.0)
    with pytest.raises(ValueError):
        square_mission(settle_time=float("inf"))


def _unshifted_reference(mission, t):
    """The reference as written before the settle hover existed (the paper's square from t = 0)."""
    n = mission.directions.shape[0]
    te = edge_duration(mission)
    v = cruise_speed(mission)
    a = peak_acceleration(mission)
    k = jnp.clip(jnp.floor(t / te), 0, n - 1).astype(jnp.int32)
    tau = t - k * te
    dist, speed, acc = _edge_profile(tau, mission.accel_time, mission.cruise_time, v, a)
    done = (jnp.arange(n) < k).astype(mission.directions.dtype)
    corner = mission.start + mission.edge_length * (done @ mission.directions)
    direction = mission.directions[k]
    return corner + dist * direction, speed * direction, acc * direction


def test_no_settle_hover_is_the_unshifted_mission_bit_for_bit():
    m = square_mission()
    assert float(m.settle_time) == 0.0
    ts = jnp.arange(0, 75001) * 1e-3
    new = jax.jit(jax.vmap(lambda t: reference(m, t)))(ts)
    old = jax.jit(jax.vmap(lambda t: _unshifted_reference(m, t)))(ts)
    for a, b in zip((new.pos, new.vel, new.acc), old):
        np.testing.assert_array_equal(a, b)
    for t in (0.0, 0.012, 15.0, 27.5, 60.0):  # scalar calls, as the rollout makes them
        r = jax.jit(lambda t: reference(m, t))(jnp.asarray(t))
        for a, b in zip((r.pos, r.vel, r.acc), jax.jit(lambda t: _unshifted_reference(m, t))(jnp.asarray(t))):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("directions", [SQUARE_DIRECTIONS, SQUARE_DIRECTIONS[:1]])
def test_settle_hover_shifts_the_mission(directions):
    """settle_time = 5 s: hover at the start (zero velocity and acceleration) until 5 s, then the mission
    of settle_time = 0 five seconds late; durations and episode times shifted by 5 s."""
    m0 = square_mission(directions=directions)
    m5 = square_mission(directions=directions, settle_time=5.0)
    assert mission_duration(m5) == mission_duration(m0) + 5.0
    for axis in (0, 1):
        np.testing.assert_allclose(phase_changes(m5, axis), phase_changes(m0, axis) + 5.0)
        np.testing.assert_allclose(maneuver_starts(m5, axis), maneuver_starts(m0, axis) + 5.0)
    ref = jax.jit(jax.vmap(lambda m, t: reference(m, t), in_axes=(None, 0)))
    early = jnp.linspace(0.0, 4.999, 500)
    r = ref(m5, early)
    np.testing.assert_array_equal(r.pos, np.broadcast_to(np.asarray(m5.start), (500, 3)))
    assert np.all(np.asarray(r.vel) == 0.0) and np.all(np.asarray(r.acc) == 0.0)
    ts = jnp.linspace(0.0, mission_duration(m0), 3001)
    a, b = ref(m5, ts + 5.0), ref(m0, ts)
    for x, y in zip((a.pos, a.vel, a.acc), (b.pos, b.vel, b.acc)):
        np.testing.assert_allclose(x, y, atol=2e-6)
    # derivatives still hold across the hover's end
    tt = jnp.linspace(4.0, 8.0, 401)
    dpos = jax.vmap(lambda t: jax.jvp(lambda s: reference(m5, s).pos, (t,), (jnp.ones(()),))[1])(tt)
    np.testing.assert_allclose(dpos, ref(m5, tt).vel, atol=2e-6)


def test_missions_with_settle_hovers_batch():
    """The settle time is an array leaf: missions with different hovers stack and vmap."""
    ms = [square_mission(settle_time=s, directions=SQUARE_DIRECTIONS[:1]) for s in (0.0, 2.0, 4.0)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ms)
    assert stacked.settle_time.shape == (3,)
    r = jax.jit(jax.vmap(reference, in_axes=(0, None)))(stacked, jnp.asarray(3.0))
    # at 3 s: the first edge accelerates for 3 s, 1 s, and not yet
    np.testing.assert_allclose(np.asarray(r.vel)[:, 0], [0.032 * 2.5, 0.032 * 1.0, 0.0], atol=2e-6)
    np.testing.assert_allclose(np.asarray(r.acc)[:, 0], [0.0, 0.032, 0.0], atol=2e-6)
