"""The square mission of Sec. 4.1: profile, distances, continuity, derivatives (float32, as users run it)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.mission import (maneuver_starts, mission_duration, peak_acceleration, cruise_speed, reference,
                                  square_mission)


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
