"""gymnasium's interfaces over :mod:`quadload_jax.env` (imports gymnasium; :mod:`quadload_jax.env` registers the ids).

:class:`QuadloadEnv` is one environment (NumPy in and out, jitted reset and step, ``reset(seed=...)``); an
episode's key is ``jax.random.PRNGKey(seed)`` split once per reset, so a reset without a seed continues the
seeded sequence.  :class:`QuadloadVectorEnv` steps N of them in one jitted, vmapped call; its member i is the
single environment seeded ``seed + i`` (gymnasium's convention for vector seeds), and it resets a member whose
episode ended within the same step (``AutoresetMode.SAME_STEP``: the returned observation is the new episode's,
``info["final_obs"]`` and ``info["final_info"]`` hold the ended one's, masked by ``info["_final_obs"]``).
"""

from __future__ import annotations

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from .core import make

#: The vmap axis name of :class:`QuadloadVectorEnv` (the hybrid cable's events per batch).
VECTOR_AXIS = "quadload_env"


def _spaces(env):
    obs = gymnasium.spaces.Box(-np.inf, np.inf, (env.obs_dim,), np.float32)
    act = gymnasium.spaces.Box(-1.0, 1.0, (env.num_actions,), np.float32)
    return obs, act


def _info(info) -> dict:
    return {k: np.asarray(v) for k, v in info.items()}


class QuadloadEnv(gymnasium.Env):
    """One environment of ``task`` (:data:`quadload_jax.env.TASKS`); ``**make_kwargs`` go to
    :func:`quadload_jax.env.make` (plant, action, load_sensor, control_dt, parameter overrides).  No rendering."""

    metadata = {"render_modes": [], "render_fps": 100}

    def __init__(self, task: str = "hover", render_mode: str | None = None, **make_kwargs):
        if render_mode is not None:
            raise ValueError("QuadloadEnv renders nothing: render_mode must be None")
        self.render_mode = None
        self.env, self.env_params = make(task, **make_kwargs)
        self.observation_space, self.action_space = _spaces(self.env)
        self.metadata = dict(self.metadata, render_fps=int(round(1.0 / self.env.control_dt)))
        self._reset = jax.jit(self.env.reset_env)
        self._step = jax.jit(self.env.step_env)
        self._key, self._state = None, None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or self._key is None:
            self._key = jax.random.PRNGKey(seed if seed is not None else int(self.np_random.integers(2**31 - 1)))
        self._key, key = jax.random.split(self._key)
        obs, self._state = self._reset(key, self.env_params)
        return np.asarray(obs), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset before step")
        action = jnp.asarray(np.asarray(action, np.float32))
        obs, self._state, reward, _, info = self._step(self._key, self._state, action, self.env_params)
        info = _info(info)
        return np.asarray(obs), float(reward), bool(info["terminated"]), bool(info["truncated"]), info


class QuadloadVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` environments of ``task`` in one vmapped step (module docstring); NumPy in and out."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, task: str = "hover", render_mode: str | None = None, **make_kwargs):
        if render_mode is not None:
            raise ValueError("QuadloadVectorEnv renders nothing: render_mode must be None")
        make_kwargs.pop("max_episode_steps", None)  # (the episode's end is the mission's)
        self.render_mode = None
        self.num_envs = int(num_envs)
        self.env, self.env_params = make(task, batch_axis=VECTOR_AXIS, **make_kwargs)
        self.single_observation_space, self.single_action_space = _spaces(self.env)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        env = self.env

        def reset_one(key, params):
            key, k = jax.random.split(key)
            obs, state = env.reset_env(k, params)
            return key, obs, state

        def step_one(key, state, action, params):
            obs_st, state_st, reward, done, info = env.step_env(key, state, action, params)
            key_next, k = jax.random.split(key)
            obs_re, state_re = env.reset_env(k, params)
            state = jax.tree_util.tree_map(lambda x, y: jnp.where(done, x, y), state_re, state_st)
            return jnp.where(done, key_next, key), jnp.where(done, obs_re, obs_st), obs_st, state, reward, info

        self._reset = jax.jit(jax.vmap(reset_one, in_axes=(0, None), axis_name=VECTOR_AXIS))
        self._step = jax.jit(jax.vmap(step_one, in_axes=(0, 0, 0, None), axis_name=VECTOR_AXIS))
        self._keys, self._state = None, None

    def reset(self, *, seed=None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31 - 1 - self.num_envs))
        seeds = list(seed) if isinstance(seed, (list, tuple)) else [int(seed) + i for i in range(self.num_envs)]
        if len(seeds) != self.num_envs:
            raise ValueError(f"give one seed or {self.num_envs}, got {len(seeds)}")
        keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
        self._keys, obs, self._state = self._reset(keys, self.env_params)
        return np.asarray(obs), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset before step")
        actions = jnp.asarray(np.asarray(actions, np.float32).reshape(self.num_envs, self.env.num_actions))
        self._keys, obs, final_obs, self._state, reward, info = self._step(self._keys, self._state, actions,
                                                                           self.env_params)
        info = _info(info)
        terminated, truncated = info["terminated"], info["truncated"]
        infos = dict(info, **{f"_{k}": np.ones(self.num_envs, bool) for k in info})
        done = terminated | truncated
        if np.any(done):
            final = np.full(self.num_envs, None, dtype=object)
            final_obs = np.asarray(final_obs)
            for i in np.flatnonzero(done):
                final[i] = final_obs[i]
            infos.update(final_obs=final, _final_obs=done.copy(),
                         final_info={**{k: v for k, v in info.items()}, **{f"_{k}": done.copy() for k in info}},
                         _final_info=done.copy())
        return np.asarray(obs), np.asarray(reward, np.float64), terminated, truncated, infos
