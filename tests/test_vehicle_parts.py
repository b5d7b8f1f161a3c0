"""The real vehicle's parts in the loop (priority mixer, motors, drag and wind, noise, latency): the scalar
random draws against ``jax.random`` bit for bit, the turbulence switch, and gradients through the loop against
central differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fd_checks import assert_kp_x_derivative_matches_central_difference

from quadload_jax.model import draws
from quadload_jax import presets
from quadload_jax.simulation.batch import batch_params, hover_states, run_batch
from quadload_jax.controllers.registry import get_controller
from quadload_jax.model.environment import make_environment, make_push
from quadload_jax.missions.square import square_mission
from quadload_jax.model.params import make_params
from quadload_jax.simulation.rollout import PlantModel, SimConfig, simulate
from quadload_jax.model.sensing import make_sensing
from quadload_jax.model.wind_spec import parse_wind

f64 = jnp.float64
REAL = presets.preset("realistic")
#: every part of the realistic preset but its hybrid cable and ground (those: tests/test_cable_step.py)
ALL = PlantModel(mixer="priority", motors=True, aero=True, sensing=True, latency=10)
WIND = "const:3,0,0+gust:0.5,1,2,0,0+step:1,0,1,0+dryden:light"


@pytest.mark.x64
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_flat_draws_equal_jax_random_bit_for_bit(dtype):
    """fold_in, split and normal on word pairs give jax.random's bits (the measurement's chain of keys)."""
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(1000) * 7919 + 3)

    def ref(key, i):
        ki = jax.random.fold_in(jax.random.fold_in(key, i), 0)
        ks = jax.random.split(ki, 5)
        return ki, ks, jnp.stack([jax.random.normal(k, (3,), dtype) for k in ks])

    def flat(key, i):
        kp = draws.fold_in(draws.fold_in(draws.key_words(key), i), 0)
        ks = draws.split(kp, 5)
        return (jnp.stack(kp), jnp.stack([jnp.stack(k) for k in ks]),
                jnp.stack([jnp.stack(draws.normal(k, 3, dtype)) for k in ks]))

    ref_b, flat_b = jax.jit(jax.vmap(ref, (0, None))), jax.jit(jax.vmap(flat, (0, None)))
    for i in (0, 1, 74999):
        a, b = ref_b(keys, jnp.int32(i)), flat_b(keys, jnp.int32(i))
        for u, v in zip(a, b):
            np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    assert np.asarray(b[2]).dtype == dtype and 0.9 < float(np.std(np.asarray(b[2]))) < 1.1


def _realistic_batch(dtype, masses, wind=WIND):
    p0 = make_params(dtype=dtype, **presets.params_kwargs(REAL))
    pb = batch_params(p0, load_mass=jnp.asarray(masses, dtype))
    m = square_mission(dtype=dtype)
    env = make_environment(sensing=make_sensing(dtype=dtype, **REAL.noise), wind=parse_wind(wind, dtype=dtype),
                           push=make_push(quad_force=(0.5, -0.3, 0.0), load_force=(0.0, 0.2, 0.0), start=0.8,
                                          stop=1.2, dtype=dtype), dtype=dtype)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(len(masses)))
    return pb, m, hover_states(pb, m), env, keys


@pytest.mark.slow  # (CI time, 29 s)
def test_turbulence_off_gives_the_runs_of_zero_turbulence():
    """PlantModel(turbulence=False) skips the Dryden filters: bit for bit the run of an environment whose
    turb_sigma is zero (its gust is exactly zero)."""
    ctrl, gains = get_controller("pd")
    pb, m, s0, env, keys = _realistic_batch(jnp.float32, [0.1, 0.4], wind="const:2,1,0+gust:0.2,1,2,0,0")
    runs = [run_batch(pb, gains, m, s0, ctrl, SimConfig(duration=0.5, model=PlantModel(aero=True, turbulence=turb)),
                      keep_log=True, environment=env, key=keys, batch_key=True) for turb in (True, False)]
    for a, b in zip(jax.tree_util.tree_leaves(runs[0].log), jax.tree_util.tree_leaves(runs[1].log)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not presets.model_of(REAL, 1e-3).turbulence
    assert presets.model_of(REAL._replace(wind="dryden:light"), 1e-3).turbulence
    assert presets.model_of(presets.preset("paper"), 1e-3) == PlantModel()


@pytest.mark.x64
@pytest.mark.slow  # (CI time: by default the loop's FD check runs on the paper plant, tests/test_loop.py, and
# every feature's reverse-mode FD check, tests/test_realism.py)
def test_the_loop_gradient_with_the_real_vehicle_matches_finite_differences():
    """d(final state)/d(gain) through the priority mixer, motors, drag and wind, noise and latency on the
    loop (forward mode, float64) against central differences."""
    ctrl, gains = get_controller("pd", dtype=f64)
    pb, m, s0, env, keys = _realistic_batch(f64, [0.3], wind="const:2,0,0")
    one = jax.tree_util.tree_map(lambda x: x[0], (pb, s0, keys))
    cfg = SimConfig(duration=0.5, model=ALL._replace(turbulence=False))
    assert_kp_x_derivative_matches_central_difference(
        gains, lambda g: simulate(one[0], g, m, one[1], ctrl, cfg, keep_log=False, environment=env,
                                  key=one[2]).final_state)
