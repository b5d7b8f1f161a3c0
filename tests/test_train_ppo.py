"""sweeps/train_ppo.py: its GAE against a hand-computed sequence, a few PPO updates on the hover task (finite loss,
parameters that move), the saved policy's round trip through policy.npz and its flight through
``policy_controller`` and ``sweep_load_masses``, and the script's refusals."""

import importlib.util
import io
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadload_jax.env as qenv
from quadload_jax.simulation.batch import sweep_load_masses

_PATH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "sweeps", "train_ppo.py")
_SPEC = importlib.util.spec_from_file_location("train_ppo", _PATH)
tp = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(tp)


def test_gae_matches_a_hand_computed_sequence():
    # gamma 0.9, lambda 0.5; the episode ends at t = 1, so t = 0 sees V(obs_1) and t = 1 no next value
    # t=2: delta = 3 + 0.9*2.0 - 1.5 = 3.3 = A2;  t=1: delta = 2 - 1.0 = 1.0 = A1;
    # t=0: delta = 1 + 0.9*1.0 - 0.5 = 1.4, A0 = 1.4 + 0.9*0.5*1.0 = 1.85
    rewards = jnp.array([[1.0], [2.0], [3.0]])
    values = jnp.array([[0.5], [1.0], [1.5]])
    dones = jnp.array([[0.0], [1.0], [0.0]])
    adv, target = tp.gae(rewards, values, dones, jnp.array([2.0]), 0.9, 0.5)
    np.testing.assert_allclose(np.asarray(adv)[:, 0], [1.85, 1.0, 3.3], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(target)[:, 0], [2.35, 2.0, 4.8], rtol=1e-6)


def test_running_stats_agree_with_numpy():
    x = np.random.default_rng(0).normal(2.0, 3.0, (300, 2)).astype(np.float32)
    s = tp.RunningStats(jnp.zeros(2), jnp.ones(2), jnp.asarray(0.0))
    s = tp.update_stats(tp.update_stats(s._replace(count=jnp.asarray(1e-12)), x[:100]), x[100:])
    np.testing.assert_allclose(np.asarray(s.mean), x.mean(0), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(s.var), x.var(0), rtol=1e-3)


@pytest.fixture(scope="module")
def trained():
    env, params = qenv.make("hover")
    cfg = tp.PPOConfig(envs=4, rollout=16, epochs=2, minibatches=2)
    k_agent = jax.random.split(jax.random.PRNGKey(3), 3)[0]  # the agent's initial draw in make_train's init
    start = jax.device_get(tp.policy_params(tp.init_agent(k_agent, env.obs_dim, 4, cfg), tp.init_stats((env.obs_dim,))))
    pp, rows, summary = tp.train(env, params, cfg, steps=3 * 4 * 16, seed=3, minutes=5.0, file=io.StringIO())
    return env, params, start, pp, rows, summary


def test_a_few_updates_run_with_a_finite_loss_and_move_the_policy(trained):
    env, params, start, pp, rows, summary = trained
    assert [r["update"] for r in rows] == [1, 2, 3] and summary["env_steps"] == 3 * 64
    assert all(np.isfinite(r["loss"]) for r in rows)
    assert all(np.isfinite(r["mean_e_pos_m"]) and r["mean_e_pos_m"] > 0 for r in rows)
    assert max(float(np.max(np.abs(pp[k] - start[k]))) for k in start if k.startswith("w")) > 1e-5
    assert float(np.max(np.abs(pp["obs_mean"]))) > 0  # the observation statistics were updated


def test_the_policy_round_trips_and_flies_through_policy_controller(trained, tmp_path):
    env, params, _, pp, _, _ = trained
    path = str(tmp_path / "policy.npz")
    tp.save_policy(path, pp)
    loaded = tp.load_policy(path)
    assert sorted(loaded) == sorted(pp)
    for k in pp:
        np.testing.assert_array_equal(np.asarray(loaded[k]), np.asarray(pp[k]))
    obs = jax.random.normal(jax.random.PRNGKey(0), (env.obs_dim,))
    a = tp.policy_apply(loaded, obs)
    assert a.shape == (4,) and np.all(np.abs(np.asarray(a)) <= 1.0)
    ctrl = qenv.policy_controller(env, params, tp.policy_apply)
    res = sweep_load_masses([0.1, 0.3], ctrl, loaded, env.base_params, env.mission, env.config._replace(duration=0.5),
                            keep_log=False)
    e_max = np.asarray(res.metrics["e_max_m"])
    assert np.all(np.isfinite(e_max)) and np.all(e_max >= 0)
    # a policy that commands a full tilt flies differently: the metric comes from the policy
    bold = dict(loaded, b2=jnp.full_like(loaded["b2"], 5.0))
    res2 = sweep_load_masses([0.1, 0.3], ctrl, bold, env.base_params, env.mission, env.config._replace(duration=0.5),
                             keep_log=False)
    assert np.all(np.asarray(res2.metrics["e_max_m"]) > e_max + 1e-3)


@pytest.mark.parametrize("argv, word", [
    (["--envs", "0"], "--envs"), (["--steps", "ten"], "--steps"), (["--minutes", "-1"], "--minutes"),
    (["--minutes", "nan"], "--minutes"), (["--task", "orbit"], "--task"), (["--action", "torque"], "--action"),
    (["--seed", "-3"], "--seed"), (["--bogus", "1"], "--bogus")])
def test_bad_options_give_one_line_and_exit_2(argv, word, tmp_path, capsys):
    assert tp.main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0]
    assert not (tmp_path / "o").exists()
