"""The learning environments (quadload_jax.env): a step is the closed loop's own control period, the API is pure
and batches, episodes end where the loop says, the randomisation stays flyable, a policy flies the normal loop,
and the gymnasium interfaces pass their checks."""

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadload_jax.env as qe
from quadload_jax.env.randomise import draw_params
from quadload_jax.model import plant
from quadload_jax.model.dynamics import from_scalars
from quadload_jax.model.params import make_params, max_total_thrust
from quadload_jax.presets import preset
from quadload_jax.simulation.records import Conditions
from quadload_jax.simulation.rollout import rollout

G = 9.81


_RUNS = {}


def _env_run(env, params, key, actions):
    """Reset with ``key`` and step through ``actions`` (N, 4) in one jitted scan (compiled once per environment):
    (first state, per-step states, per-step rewards, dones, infos)."""
    def run(key, actions, params):
        _, s0 = env.reset_env(key, params)

        def body(s, a):
            _, s1, r, d, info = env.step_env(key, s, a, params)
            return s1, (from_scalars(s1.carry[0]), r, d, info)

        _, out = jax.lax.scan(body, s0, actions)
        return s0, out

    if id(env) not in _RUNS:
        _RUNS[id(env)] = (env, jax.jit(run))
    return _RUNS[id(env)][1](key, actions, params)


def _loop_run(env, params, key, s_start, controller, gains, n):
    """The same episode as one rollout of ``controller`` (its plant, start and noise key those of the reset)."""
    k_init = jax.random.split(key, 3)[1]
    s0, c0 = env.initial_state(k_init, s_start.params, params)
    cond = Conditions(environment=env.environment, key=s_start.key, cable_params=env.cable_params, init_cable=c0)
    cfg = env.config._replace(duration=n * env.control_dt)
    return jax.jit(lambda g, p, s, c: rollout(p, g, env.mission, s, controller, cfg, c))(gains, s_start.params, s0, cond)


def _assert_same_trajectory(states, res, tol):
    """The environment's state after step k is the rollout's log sample k (the last one its final state)."""
    log = res.log
    for field, logged in (("pos", log.quad_pos), ("vel", log.quad_vel), ("euler", log.euler),
                          ("body_rates", log.body_rates), ("cable", log.cable)):
        env_v = np.asarray(getattr(states, field))
        np.testing.assert_allclose(env_v[:-1], np.asarray(logged)[1:], rtol=0, atol=tol, err_msg=field)
        np.testing.assert_allclose(env_v[-1], np.asarray(getattr(res.final_state, field)), rtol=0, atol=tol)


def _held_sequence(env, params, n, seed=3, scale=0.3):
    actions = jax.random.uniform(jax.random.PRNGKey(seed), (n, 4), minval=-scale, maxval=scale)
    return actions, qe.held_controller(env, params, lambda table, obs, k: table[k], name="sequence")


def _check_step_is_the_loop(env, params, n, tol):
    actions, ctrl = _held_sequence(env, params, n)
    key = jax.random.PRNGKey(5)
    s_start, (states, _, _, _) = _env_run(env, params, key, actions)
    res = _loop_run(env, params, key, s_start, ctrl, actions, n)
    _assert_same_trajectory(states, res, tol)
    moved = np.max(np.abs(np.asarray(res.log.euler)))
    assert moved > 1e-3  # the actions did move the vehicle (the comparison is not of two hovers)
    return res


def test_a_step_is_one_control_period_of_the_closed_loop_paper_plant():
    env, params = qe.make("paper-square", action="attitude")
    _check_step_is_the_loop(env, params, 25, 1e-6)


def test_a_step_is_the_loop_with_noisy_sensors():
    noisy = preset("paper")._replace(name="noisy", noise={"pos_std": 1e-3, "vel_std": 1e-2, "euler_std": 2e-3,
                                                          "rate_std": 1e-2, "accel_std": 0.1})
    env, params = qe.make("hover", plant=noisy, action="rates")
    assert env.config.model.sensing
    _check_step_is_the_loop(env, params, 25, 1e-6)
    # the noise is the episode's key's: another key gives other measurements, hence another trajectory
    actions, _ = _held_sequence(env, params, 25)
    _, (a, _, _, _) = _env_run(env, params, jax.random.PRNGKey(5), actions)
    _, (b, _, _, _) = _env_run(env, params, jax.random.PRNGKey(6), actions)
    assert np.max(np.abs(np.asarray(a.euler) - np.asarray(b.euler))) > 1e-6


@pytest.mark.slow
@pytest.mark.x64
@pytest.mark.parametrize("task,cable", [("pickup", None), ("hover", "rigid")])
def test_a_step_is_the_loop_on_the_realistic_plant(task, cable):  # (motor lag, priority mixer, mocap and IMU)
    env, params = qe.make(task, plant="realistic", **({"cable": cable} if cable else {}))
    assert env.config.model.sensors is not None
    _check_step_is_the_loop(env, params, 30, 1e-6)


def _hover_policy(env, params):
    """A linear policy (obs @ W) that holds the reference: the PD of Eq. 13 written on the observation."""
    w = np.zeros((env.obs_dim, 4), np.float32)
    k_t, tilt = float(params.thrust_range), float(params.tilt_max)
    w[2, 0], w[5, 0] = 4.0 / (G * k_t), 3.0 / (G * k_t)
    w[1, 1], w[4, 1], w[22, 1] = -2.0 / (G * tilt), -2.5 / (G * tilt), -1.0 / (G * tilt)
    w[0, 2], w[3, 2], w[21, 2] = 2.0 / (G * tilt), 2.5 / (G * tilt), 1.0 / (G * tilt)
    return jnp.asarray(w), lambda weights, obs: obs @ weights


@pytest.fixture(scope="module")
def hover():
    return qe.make("hover", load_mass=0.3)


def test_a_policy_flies_the_normal_loop_as_it_flies_the_environment(hover):
    env, params = hover
    w, apply = _hover_policy(env, params)
    n = env.max_steps
    key = jax.random.PRNGKey(11)

    def run(key):
        obs, s = env.reset_env(key, params)

        def body(c, _):
            o, s = c
            o2, s2, r, d, info = env.step_env(key, s, apply(w, o), params)
            return (o2, s2), (from_scalars(s2.carry[0]), info)

        return s, jax.lax.scan(body, (obs, s), None, length=n)[1]

    s_start, (states, info) = jax.jit(run)(key)
    res = _loop_run(env, params, key, s_start, qe.policy_controller(env, params, apply), w, n)
    _assert_same_trajectory(states, res, 2e-5)
    e = np.asarray(info["e_pos"])
    assert e[0] > 0.1 and e[-1] < 0.01  # it started off the point (init_offset) and the policy brought it back
    truncated, done = np.asarray(info["truncated"]), np.asarray(info["terminated"])
    assert not done.any() and truncated[-1] and not truncated[:-1].any()  # the episode ends at the mission's end


def test_reset_and_step_are_pure_and_draw_per_key(hover):
    env, params = hover
    o1, s1 = env.reset(jax.random.PRNGKey(1), params)
    o2, s2 = env.reset(jax.random.PRNGKey(1), params)
    o3, s3 = env.reset(jax.random.PRNGKey(2), params)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s2)))
    assert float(s1.params.cable_length) != float(s3.params.cable_length)
    a = jnp.asarray([0.2, 0.1, -0.1, 0.0])
    r1 = env.step(jax.random.PRNGKey(7), s1, a, params)
    r2 = env.step(jax.random.PRNGKey(7), s1, a, params)
    assert np.array_equal(r1[0], r2[0]) and float(r1[2]) == float(r2[2])
    assert np.asarray(o1).dtype == np.float32 and o1.shape == (env.obs_dim,)
    # the observation is the error to the reference at the start: the mission's start minus the start's offset
    start = env.start
    np.testing.assert_allclose(o1[:3], start - np.asarray(s1.carry[0][:3]), atol=1e-6)


def test_vmap_is_a_loop_over_members(hover):
    env, params = hover
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    actions = jax.random.uniform(jax.random.PRNGKey(8), (3, 4), minval=-0.5, maxval=0.5)
    singles = [env.reset(k, params) for k in keys]
    states = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[s for _, s in singles])
    out = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))(keys, states, actions, params)
    loads = set()
    for i in range(3):
        one = env.step(keys[i], singles[i][1], actions[i], params)
        np.testing.assert_allclose(out[0][i], one[0], rtol=0, atol=1e-6)
        assert float(out[2][i]) == pytest.approx(float(one[2]), abs=1e-6)
        np.testing.assert_allclose(out[1].params.load_mass[i], one[1].params.load_mass)
        loads.add(float(singles[i][1].params.cable_length))
    assert len(loads) == 3  # the members are different plants


def test_a_fatal_state_ends_the_episode_and_auto_resets(hover):
    env, params = hover
    _, s = env.reset(jax.random.PRNGKey(3), params)
    a = jnp.zeros(4)
    _, s1, r_ok, d_ok, _ = env.step(jax.random.PRNGKey(8), s, a, params)
    broken = s1._replace(carry=(*s1.carry[:4], s1.carry[4] | plant.STATUS_NONFINITE, s1.carry[5]))
    obs, s2, r, done, info = env.step(jax.random.PRNGKey(9), broken, a, params)
    assert not bool(d_ok) and bool(done) and bool(info["terminated"]) and float(info["discount"]) == 0.0
    assert int(info["status"]) & plant.STATUS_NONFINITE
    assert float(r) == pytest.approx(float(r_ok) - float(params.term_penalty), abs=0.05)
    assert int(s2.steps) == 0 and int(s2.carry[5]) == 0 and int(s2.carry[4]) == 0  # a fresh episode
    fresh, _ = env.reset(jax.random.split(jax.random.PRNGKey(9))[1], params)
    np.testing.assert_array_equal(obs, fresh)


def test_an_episode_without_thrust_falls_and_ends_below_the_ground(hover):
    env, params = hover
    n = 120
    s0, (states, _, done, info) = _env_run(env, params, jax.random.PRNGKey(2),
                                           jnp.tile(jnp.array([-1.0, 0, 0, 0]), (n, 1)))
    done, z = np.asarray(done), np.asarray(states.pos)[:, 2]
    k = int(np.argmax(done))
    assert done.any() and z[k] < 0.0 <= z[k - 1]  # the step it went below z = 0 ends it
    assert int(np.asarray(info["status"])[k]) & plant.STATUS_BELOW_GROUND
    assert not np.asarray(info["terminated"])[:k].any()
    # U1 = T_ref (1 - k_T) on vehicle and load, the cable taut: the fall's acceleration is g - U1 / M
    t = (k + 1) * env.control_dt
    acc = G - float(params.thrust_ref) * (1 - float(params.thrust_range)) / (1.0 + float(params.load_mass[0]))
    assert z[k] == pytest.approx(float(s0.carry[0].pz) - 0.5 * acc * t**2, abs=2e-3)


def test_action_modes_turn_the_action_into_the_documented_inputs():
    from quadload_jax.controllers.laws import ScalarObservation
    from quadload_jax.env.inner import action_inputs
    from quadload_jax.env.tasks import inner_gains
    from quadload_jax.model.dynamics import attitude_trig, to_scalars

    _, params = qe.make("hover")
    p = make_params(0.3)
    y = to_scalars(plant.hover_state(p))
    obs = ScalarObservation(y, (0.0, 0.0, 0.0), attitude_trig(y))
    g = inner_gains(params)
    a = jnp.asarray([0.5, 0.2, -0.4, 0.1])
    u, euler_d = action_inputs("attitude", g, p, a, obs)
    assert float(u.u1) == pytest.approx(float(params.thrust_ref) * (1 + 0.5 * float(params.thrust_range)), rel=1e-6)
    assert float(euler_d[0]) == pytest.approx(0.2 * float(params.tilt_max), rel=1e-6)
    kp = np.asarray(params.kp_att)  # at rest the roll torque is (I_x / l) K_p e
    assert float(u.u2) == pytest.approx(7.5e-3 / 0.25 * kp[0] * 0.2 * float(params.tilt_max), rel=1e-5)
    u, _ = action_inputs("rates", g, p, a, obs)  # at rest: (I_y / l) K_rate w_d
    assert float(u.u3) == pytest.approx(7.5e-3 / 0.25 * float(params.k_rate[1]) * -0.4 * float(params.rate_max),
                                        rel=1e-5)
    u, _ = action_inputs("rotors", g, p, jnp.zeros(4), obs)
    assert float(u.u1) == pytest.approx(float(params.thrust_ref), rel=1e-6) and abs(float(u.u2)) < 1e-6


def test_space_samples_lie_in_their_bounds():
    env, params = qe.make("hover")
    box = env.action_space(params)
    x = jax.jit(jax.vmap(box.sample))(jax.random.split(jax.random.PRNGKey(0), 2000))
    assert x.shape == (2000, 4) and x.dtype == jnp.float32
    assert bool(jnp.all(x >= -1)) and bool(jnp.all(x <= 1)) and float(jnp.std(x)) > 0.5
    assert bool(box.contains(x[0])) and not bool(box.contains(x[0] + 3.0))
    mixed = qe.Box(np.array([0.0, -np.inf, -np.inf]), np.array([np.inf, 2.0, np.inf]), (3,))
    y = jax.jit(jax.vmap(mixed.sample))(jax.random.split(jax.random.PRNGKey(1), 500))
    assert bool(jnp.all(y[:, 0] >= 0)) and bool(jnp.all(y[:, 1] <= 2)) and bool(jnp.all(jnp.isfinite(y)))
    obs_space = env.observation_space(params)
    assert obs_space.shape == (env.obs_dim,) and env.num_actions == 4 and env.name == "quadload/hover"


def test_ten_thousand_draws_of_a_wide_distribution_are_all_flyable():
    base = make_params(0.3)
    _, wide = qe.make("hover", load_mass=(0.01, 2.0), thrust_scale=(0.5, 1.5), cable_length=(0.2, 1.0))
    draw = jax.jit(jax.vmap(draw_params, in_axes=(0, None, None)))
    draws = draw(jax.random.split(jax.random.PRNGKey(0), 10_000), base, wide)
    hover = (draws.quad_mass + draws.load_mass) * G
    t_max = max_total_thrust(draws)
    assert bool(jnp.all(hover <= qe.HOVER_MARGIN * t_max)) and bool(jnp.all(qe.flyable(draws)))
    m, scale = np.asarray(draws.load_mass), np.asarray(draws.rotor_speed_max / base.rotor_speed_max) ** 2
    assert m.min() >= 0.01 and scale.min() >= 0.5 - 1e-6 and scale.max() <= 1.5 + 1e-6
    assert 0.2 <= float(draws.cable_length.min()) and float(draws.cable_length.max()) <= 1.0
    assert m.max() > 0.8 and m.max() < 2.0 * 0.6  # heavy loads where the thrust allows, never an unflyable one
    # the default distribution cuts the loads the default vehicle cannot carry on 90 % thrust (> ~0.44 kg)
    _, default = qe.make("hover")
    d = draw(jax.random.split(jax.random.PRNGKey(1), 10_000), base, default)
    m = np.asarray(d.load_mass)
    assert bool(jnp.all(qe.flyable(d))) and m.min() >= 0.05 and m.max() <= 0.5
    heavy = m > 0.45  # flyable only with a thrust scale above ~1.01 (of 0.95-1.05): fewer than a uniform share
    assert 0 < heavy.mean() < 0.5 * 0.05 / 0.45


def test_make_refuses_what_cannot_be_flown_or_run():
    with pytest.raises(ValueError, match="no flyable member"):
        qe.make("hover", load_mass=(0.6, 0.8), thrust_scale=1.0)
    with pytest.raises(ValueError, match="unknown task"):
        qe.make("loop-the-loop")
    with pytest.raises(ValueError, match="whole number"):
        qe.make("hover", control_dt=0.0105)
    with pytest.raises(ValueError, match="unknown environment parameter"):
        qe.make("hover", gravity=3.0)
    with pytest.raises(ValueError, match="reach"):
        qe.make("pickup", cable_length=(0.3, 0.6))
    _, tau = qe.make("hover", motor_tau=(0.01, 0.02), thrust_ref=14.0)
    assert np.allclose(tau.motor_tau, [0.01, 0.02]) and float(tau.thrust_ref) == 14.0
    env, params = qe.make("pickup")
    assert env.config.model.cable == "hybrid" and env.config.model.ground and env.max_steps == 1200
    assert qe.make("paper-square")[0].max_steps == 7500 and qe.make("lemniscate")[0].max_steps == 3500


# ---------------------------------------------------------------------------------------------------------
# gymnasium

gymnasium = pytest.importorskip("gymnasium")


def test_the_single_environment_passes_gymnasiums_checker():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("quadload/Hover-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (the unbounded observation box is reported, not an error)
        check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    obs2, r, term, trunc, info = env.step(np.zeros(4, np.float32))
    assert obs.dtype == np.float32 and isinstance(r, float) and not term and not trunc
    assert info["time"] == pytest.approx(0.01) and float(info["e_pos"]) == pytest.approx(
        float(np.linalg.norm(obs2[:3])), abs=1e-6)  # (paper plant: the observation is the true error)


@pytest.mark.parametrize("env_id", sorted(qe.GYM_IDS))
def test_the_ids_are_registered(env_id):
    env = gymnasium.make(env_id)
    assert env.unwrapped.env.task == qe.GYM_IDS[env_id]
    assert env.action_space.shape == (4,) and env.observation_space.shape == (env.unwrapped.env.obs_dim,)
    env.close()


def test_make_vec_gives_the_vector_environment():
    from quadload_jax.env.gym import QuadloadVectorEnv

    envs = gymnasium.make_vec("quadload/Lemniscate-v0", num_envs=5, action="rates")
    assert isinstance(envs.unwrapped, QuadloadVectorEnv) and envs.unwrapped.env.task == "lemniscate"
    assert envs.unwrapped.env.action == "rates" and envs.observation_space.shape == (5, 28)
    envs.close()


@pytest.mark.slow
@pytest.mark.parametrize("env_id", sorted(qe.GYM_IDS))
def test_every_id_steps(env_id):
    env = gymnasium.make(env_id)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs2, r, term, trunc, info = env.step(np.zeros(4, np.float32))
    assert obs.shape == env.observation_space.shape and np.all(np.isfinite(obs2)) and not term
    assert info["time"] == pytest.approx(0.03)


def test_the_vector_environment_is_its_members_and_autoresets():
    from quadload_jax.env.gym import QuadloadEnv, QuadloadVectorEnv

    n, steps, kw = 3, 40, {"max_error": 0.32}  # an episode ends 0.32 m off (the start is up to 0.52 m off)
    actions = np.tile(np.array([[0.6, 0.3, -0.3, 0.0]], np.float32), (n, 1))
    single, expected = QuadloadEnv("hover", **kw), []
    for i in range(n):  # member i is the single environment seeded 10 + i, reset when its episode ends
        obs0, _ = single.reset(seed=10 + i)
        run = [obs0]
        for _ in range(steps):
            o, r, t, tr, _ = single.step(actions[i])
            final = o if (t or tr) else None
            if t or tr:
                o, _ = single.reset()  # the next key of its sequence
            run.append((o, r, t, final))
        expected.append(run)
    venv = QuadloadVectorEnv(num_envs=n, task="hover", **kw)
    obs, _ = venv.reset(seed=10)
    assert obs.shape == (n, venv.env.obs_dim) and venv.action_space.shape == (n, 4)
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    for i in range(n):
        np.testing.assert_allclose(obs[i], expected[i][0], atol=1e-6)
    ended = 0
    for k in range(1, steps + 1):
        obs, rew, term, trunc, info = venv.step(actions)
        assert rew.shape == (n,) and term.dtype == bool
        for i in range(n):
            o, r, t, final = expected[i][k]
            np.testing.assert_allclose(obs[i], o, atol=1e-5)
            assert rew[i] == pytest.approx(r, abs=1e-5) and term[i] == t
            if final is not None:
                np.testing.assert_allclose(info["final_obs"][i], final, atol=1e-5)
                assert info["_final_obs"][i] and info["final_info"]["_status"][i]
                ended += 1
    assert ended  # some member's episode ended and was reset
    venv.close()


@pytest.mark.parametrize("name", ["crazyflie", "x500"])
def test_a_vehicle_preset_is_the_plant_the_actions_are_scaled_to(name):
    """``make(vehicle=...)`` flies that vehicle: the nominal plant is its body, load and cable, the default ranges
    are scaled to its load and cable, and with the load fixed at its default, no start offset and the zero action
    (hover thrust, level attitude) the vehicle holds the hover point -- which fails if the plant and the action's
    thrust scaling came from different vehicles."""
    from quadload_jax.model import vehicles

    v = vehicles.vehicle(name)
    env, params = qe.make("hover", vehicle=name)
    assert float(env.base_params.quad_mass) == pytest.approx(v.quad_mass, rel=1e-6)
    assert float(env.base_params.cable_length) == pytest.approx(v.cable_length, rel=1e-6)
    np.testing.assert_allclose(np.asarray(params.load_mass), [0.05 * v.load_mass / 0.3, 0.5 * v.load_mass / 0.3],
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(params.cable_length), [0.4 * v.cable_length / 0.5, 0.6 * v.cable_length / 0.5],
                               rtol=1e-6)
    with pytest.raises(ValueError, match="differs"):
        qe.make("hover", plant=preset("paper"), vehicle=name)
    env, params = qe.make("hover", vehicle=name, load_mass=v.load_mass, cable_length=v.cable_length, init_offset=0.0,
                          thrust_scale=1.0)
    _, (_, _, dones, info) = _env_run(env, params, jax.random.PRNGKey(0), jnp.zeros((50, 4)))
    assert not bool(np.any(np.asarray(dones)))
    assert int(np.asarray(info["status"])[-1]) & plant.STATUS_FATAL == 0
    assert float(np.max(np.asarray(info["e_pos"]))) < 5e-3
