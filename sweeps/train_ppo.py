"""PPO on a quadload_jax environment, then the paper's mass sweep flown by the trained policy beside PD.

    python sweeps/train_ppo.py [--task paper-square] [--action attitude] [--plant paper] [--envs 64]
        [--steps 20000000] [--seed 0] [--minutes 20] --out DIR

purejaxrl's PPO in JAX and optax: vmapped envs, a ``lax.scan`` rollout, GAE, the clipped objective over minibatch
epochs, tanh MLPs (a Gaussian actor with a state-independent std, its sample clipped to the action box; a critic),
running observation normalisation, reward scaling by the running std of the discounted return, a time limit
bootstrapped with the critic's value of the final observation.  It stops after ``--steps`` env steps or ``--minutes``
of wall time and writes to DIR ``policy.npz`` (the deterministic policy: layers and observation statistics),
``training.csv`` (per update), ``evaluation.csv`` and ``evaluation.json`` (the policy, through
``quadload_jax.env.policy_controller``, and PD over the paper's masses on the paper square, ``sweep_load_masses``).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

import quadload_jax.env as qenv
from quadload_jax.commands.errors import CLIError, Parser
from quadload_jax.controllers.registry import get_controller
from quadload_jax.io import OutputError, atomic_write, check_output_dir, write_csv
from quadload_jax.model.plant import STATUS_FATAL, describe_status
from quadload_jax.paper import PAPER_MASSES
from quadload_jax.presets import PRESETS
from quadload_jax.simulation.batch import sweep_load_masses

ROLLOUT = 128  #: control periods per environment per update
#: The environment's parameters for training (``quadload_jax.env.make`` overrides): a sharper tracking reward, an
#: episode that ends 0.5 m off the reference (the agent spends its samples near it), +-10 deg of tilt and +-30 % of
#: thrust per unit action (the exploration noise stays small beside the small tilts a square needs).
ENV_OVERRIDES = {"track_scale": 0.1, "max_error": 0.5, "tilt_max": math.radians(10.0), "thrust_range": 0.3}
TRAIN_COLUMNS = ("update", "env_steps", "wall_s", "mean_return", "mean_e_pos_m", "episode_length", "fatal_fraction",
                 "terminated_fraction", "loss", "env_steps_per_s")


class PPOConfig(NamedTuple):
    """PPO's settings (static): envs, control periods per rollout, epochs and minibatches per update, discount,
    GAE lambda, clip range, entropy and value coefficients, gradient-norm clip, Adam's step, hidden width, the
    actor's initial log std."""

    envs: int = 64
    rollout: int = ROLLOUT
    epochs: int = 4
    minibatches: int = 8
    gamma: float = 0.99
    lam: float = 0.95
    clip: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    lr: float = 3e-4
    hidden: int = 64
    log_std0: float = -1.0


def init_mlp(key, sizes, last_scale: float) -> list:
    """Orthogonal-initialised layers ``[(W (n_in, n_out), b (n_out,)), ...]`` for the layer widths ``sizes``."""
    keys = jax.random.split(key, len(sizes) - 1)
    layers = []
    for i, (k, n_in, n_out) in enumerate(zip(keys, sizes[:-1], sizes[1:])):
        scale = last_scale if i == len(sizes) - 2 else math.sqrt(2.0)
        layers.append((jax.nn.initializers.orthogonal(scale)(k, (n_in, n_out)), jnp.zeros(n_out)))
    return layers


def mlp(layers, x):
    """The tanh MLP: ``x`` (..., n_in) -> (..., n_out), the last layer linear."""
    for w, b in layers[:-1]:
        x = jnp.tanh(x @ w + b)
    w, b = layers[-1]
    return x @ w + b


def init_agent(key, obs_dim: int, act_dim: int, cfg: PPOConfig) -> dict:
    """Actor, critic and the actor's log std (act_dim,)."""
    ka, kc = jax.random.split(key)
    return {"actor": init_mlp(ka, (obs_dim, cfg.hidden, cfg.hidden, act_dim), 0.01),
            "critic": init_mlp(kc, (obs_dim, cfg.hidden, cfg.hidden, 1), 1.0),
            "log_std": jnp.full((act_dim,), cfg.log_std0, jnp.float32)}


class RunningStats(NamedTuple):
    """Running mean and variance (per entry) of a stream of samples and their count (the parallel Welford update)."""

    mean: jnp.ndarray
    var: jnp.ndarray
    count: jnp.ndarray


def init_stats(shape) -> RunningStats:  # mean 0, variance 1, a vanishing count
    return RunningStats(jnp.zeros(shape), jnp.ones(shape), jnp.asarray(1e-4))


def normalise(s: RunningStats, x):
    """``x`` standardised by the running statistics, clipped to +-10."""
    return jnp.clip((x - s.mean) / jnp.sqrt(s.var + 1e-8), -10.0, 10.0)


def update_stats(s: RunningStats, x) -> RunningStats:
    """``s`` updated with the samples ``x`` (N, *shape)."""
    n, m, v = x.shape[0], jnp.mean(x, 0), jnp.var(x, 0)
    tot = s.count + n
    delta = m - s.mean
    var = (s.var * s.count + v * n + delta**2 * s.count * n / tot) / tot
    return RunningStats(s.mean + delta * n / tot, var, tot)


def policy_params(agent: dict, obs_stats: RunningStats) -> dict:
    """The deterministic policy as a flat dict of arrays: ``w{i}``, ``b{i}`` per layer, ``obs_mean``, ``obs_std``."""
    out = {"obs_mean": obs_stats.mean, "obs_std": jnp.sqrt(obs_stats.var + 1e-8)}
    for i, (w, b) in enumerate(agent["actor"]):
        out[f"w{i}"], out[f"b{i}"] = w, b
    return out


def policy_apply(pp: dict, obs):
    """Action in [-1, 1] (act_dim,) of the saved policy ``pp`` for a raw observation ``obs`` (obs_dim,)."""
    n = sum(1 for k in pp if k.startswith("w"))
    x = jnp.clip((obs - pp["obs_mean"]) / pp["obs_std"], -10.0, 10.0)
    return jnp.clip(mlp([(pp[f"w{i}"], pp[f"b{i}"]) for i in range(n)], x), -1.0, 1.0)


def save_policy(path: str, pp: dict) -> None:
    """``pp`` as plain arrays in an .npz, written atomically."""
    arrays = {k: np.asarray(v) for k, v in pp.items()}
    atomic_write(path, lambda fh: np.savez(fh, **arrays))


def load_policy(path: str) -> dict:
    """The policy params saved by :func:`save_policy` (``allow_pickle=False``)."""
    with np.load(path, allow_pickle=False) as f:
        return {k: jnp.asarray(f[k]) for k in f.files}


def gae(rewards, values, dones, last_value, gamma: float, lam: float):
    """Generalised advantage estimates and value targets of a rollout (T, N) (time first).

    ``values[t]`` is V(obs_t); ``dones[t]`` says whether the episode ended at step t (then no value of the next
    observation enters); ``last_value`` (N,) is V of the observation after the last step."""
    def back(carry, x):
        adv, next_v = carry
        r, v, d = x
        delta = r + gamma * next_v * (1.0 - d) - v
        adv = delta + gamma * lam * (1.0 - d) * adv
        return (adv, v), adv

    _, adv = jax.lax.scan(back, (jnp.zeros_like(last_value), last_value), (rewards, values, dones), reverse=True)
    return adv, adv + values


def gaussian_logp(x, mean, log_std):
    return jnp.sum(-0.5 * ((x - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi), -1)


def ppo_loss(agent, batch, cfg: PPOConfig):
    """The clipped PPO objective of a minibatch (obs, raw action, old logp, old value, advantage, target)."""
    obs, act, logp_old, v_old, adv, target = batch
    mean, value = mlp(agent["actor"], obs), mlp(agent["critic"], obs)[..., 0]
    ratio = jnp.exp(gaussian_logp(act, mean, agent["log_std"]) - logp_old)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv))
    v_clip = v_old + jnp.clip(value - v_old, -cfg.clip, cfg.clip)
    vf = 0.5 * jnp.mean(jnp.maximum((value - target) ** 2, (v_clip - target) ** 2))
    ent = jnp.sum(agent["log_std"] + 0.5 * math.log(2 * math.pi * math.e))
    return pg + cfg.vf_coef * vf - cfg.ent_coef * ent, (pg, vf, ent)


class Runner(NamedTuple):
    agent: dict
    opt_state: object
    env_state: object
    obs: jnp.ndarray  #: raw observations (N, obs_dim)
    done: jnp.ndarray  #: the episode ended at the last step: the env is reset before the next (N,) bool
    obs_stats: RunningStats
    ret_stats: RunningStats
    disc_ret: jnp.ndarray  #: running discounted return per env, for the reward scale
    ep_ret: jnp.ndarray  #: return of the episode in flight per env
    ep_len: jnp.ndarray
    key: jnp.ndarray


def make_train(env, env_params, cfg: PPOConfig):
    """``(init(key) -> Runner, update(runner) -> (runner, metrics))``, both jitted; one update is ``cfg.envs`` x
    ``cfg.rollout`` env steps and ``cfg.epochs`` x ``cfg.minibatches`` gradient steps."""
    obs_dim = int(np.prod(env.observation_space(env_params).shape))
    act_dim = int(np.prod(env.action_space(env_params).shape))
    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.lr, eps=1e-5))
    reset = jax.vmap(env.reset_env, in_axes=(0, None))
    step = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))

    def init(key):  # no env compile: every env is reset inside the first step (done=True)
        k_agent, k_env, key = jax.random.split(key, 3)
        agent = init_agent(k_agent, obs_dim, act_dim, cfg)
        shapes = jax.eval_shape(reset, jax.random.split(k_env, cfg.envs), env_params)
        obs, state = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        zeros = jnp.zeros(cfg.envs)
        return Runner(agent, tx.init(agent), state, obs, jnp.ones(cfg.envs, bool), init_stats((obs_dim,)),
                      init_stats(()), zeros, zeros, zeros, key)

    def env_step(r: Runner, _):
        key, k_act, k_step, k_reset = jax.random.split(r.key, 4)
        obs_r, st_r = reset(jax.random.split(k_reset, cfg.envs), env_params)
        pick = lambda a, b: jnp.where(r.done.reshape(r.done.shape + (1,) * (a.ndim - 1)), a, b)
        state, obs = jax.tree_util.tree_map(pick, st_r, r.env_state), pick(obs_r, r.obs)
        obs_n = normalise(r.obs_stats, obs)
        mean, value = mlp(r.agent["actor"], obs_n), mlp(r.agent["critic"], obs_n)[..., 0]
        act = mean + jnp.exp(r.agent["log_std"]) * jax.random.normal(k_act, mean.shape)
        obs_t, st_t, reward, done, info = step(jax.random.split(k_step, cfg.envs), state, jnp.clip(act, -1.0, 1.0),
                                               env_params)
        trunc = info["truncated"].astype(jnp.float32)
        v_final = mlp(r.agent["critic"], normalise(r.obs_stats, obs_t))[..., 0] * trunc  # bootstraps a time limit
        d = done.astype(jnp.float32)
        ep_ret, ep_len = r.ep_ret + reward, r.ep_len + 1
        disc_ret = r.disc_ret * cfg.gamma + reward
        out = dict(obs=obs_n, obs_raw=obs, act=act, logp=gaussian_logp(act, mean, r.agent["log_std"]), value=value,
                   reward=reward, done=d, v_final=v_final, disc_ret=disc_ret, e_pos=info["e_pos"],
                   ended_ret=ep_ret * d, ended_len=ep_len * d, fatal=((info["status"] & STATUS_FATAL) != 0) & done,
                   terminated=info["terminated"] & done)
        r = r._replace(env_state=st_t, obs=obs_t, done=done, key=key, ep_ret=ep_ret * (1 - d), ep_len=ep_len * (1 - d),
                       disc_ret=disc_ret * (1 - d))
        return r, out

    def update(r: Runner):
        r, tr = jax.lax.scan(env_step, r, None, cfg.rollout)
        scale = jnp.sqrt(r.ret_stats.var + 1e-8)
        rewards = tr["reward"] / scale + cfg.gamma * tr["v_final"]
        obs_n = normalise(r.obs_stats, r.obs)
        adv, target = gae(rewards, tr["value"], tr["done"], mlp(r.agent["critic"], obs_n)[..., 0], cfg.gamma, cfg.lam)
        flat = lambda x: x.reshape((-1,) + x.shape[2:])
        data = tuple(flat(x) for x in (tr["obs"], tr["act"], tr["logp"], tr["value"], adv, target))
        agent, opt_state, losses, key = _epochs(r.agent, r.opt_state, data, r.key, tx, cfg)
        n_end = jnp.sum(tr["done"])  # per episode ended in the rollout (NaN where none did)
        per_end = lambda x: jnp.where(n_end > 0, jnp.sum(x) / jnp.maximum(n_end, 1), jnp.nan)
        metrics = {"mean_return": per_end(tr["ended_ret"]), "episode_length": per_end(tr["ended_len"]),
                   "mean_e_pos_m": jnp.mean(tr["e_pos"]), "fatal_fraction": per_end(tr["fatal"]),
                   "terminated_fraction": per_end(tr["terminated"]), "loss": jnp.mean(losses)}
        r = r._replace(agent=agent, opt_state=opt_state, key=key,
                       obs_stats=update_stats(r.obs_stats, flat(tr["obs_raw"])),
                       ret_stats=update_stats(r.ret_stats, flat(tr["disc_ret"])))
        return r, metrics

    return jax.jit(init), jax.jit(update)


def _epochs(agent, opt_state, data, key, tx, cfg: PPOConfig):
    """``cfg.epochs`` passes over ``data`` (each (B, ...)) in ``cfg.minibatches`` shuffled minibatches."""
    grad_fn = jax.value_and_grad(ppo_loss, has_aux=True)
    size = data[0].shape[0] // cfg.minibatches

    def minibatch(carry, batch):
        agent, opt_state = carry
        (loss, _), grads = grad_fn(agent, batch, cfg)
        upd, opt_state = tx.update(grads, opt_state, agent)
        return (optax.apply_updates(agent, upd), opt_state), loss

    def epoch(carry, k):
        perm = jax.random.permutation(k, size * cfg.minibatches)
        batches = tuple(x[perm].reshape((cfg.minibatches, size) + x.shape[1:]) for x in data)
        return jax.lax.scan(minibatch, carry, batches)

    key, k = jax.random.split(key)
    (agent, opt_state), losses = jax.lax.scan(epoch, (agent, opt_state), jax.random.split(k, cfg.epochs))
    return agent, opt_state, losses, key


def train(env, env_params, cfg: PPOConfig, *, steps: int, seed: int, minutes: float, out: str | None = None,
          file=sys.stderr):
    """Run PPO updates until ``steps`` env steps or ``minutes`` of wall time; returns ``(policy params, rows,
    summary)``: one row per update (:data:`TRAIN_COLUMNS`) and the run's totals (wall time, compile time,
    env steps per second without the first update's compile).  ``out``: training.csv is rewritten there every
    few updates."""
    init, update = make_train(env, env_params, cfg)
    per_update = cfg.envs * cfg.rollout
    n_updates = max(1, steps // per_update)
    t0 = time.perf_counter()
    runner = jax.block_until_ready(init(jax.random.PRNGKey(seed)))
    rows, t_compiled, last_print = [], None, -1e9
    for i in range(n_updates):
        runner, m = update(runner)
        m = {k: float(v) for k, v in jax.device_get(m).items()}
        now = time.perf_counter() - t0
        if t_compiled is None:
            t_compiled = now  # the first update's wall time holds the compile
        rate = i * per_update / (now - t_compiled) if i else float("nan")
        rows.append({"update": i + 1, "env_steps": (i + 1) * per_update, "wall_s": now,
                     **{k: m[k] for k in TRAIN_COLUMNS[3:9]}, "env_steps_per_s": rate})
        if not math.isfinite(m["loss"]):
            raise FloatingPointError(f"update {i + 1}: the PPO loss is {m['loss']}")
        done = i == n_updates - 1 or now > 60.0 * minutes
        if now - last_print > 10.0 or done:
            last_print = now
            print(f"update {i + 1}/{n_updates}  steps {(i + 1) * per_update:,}  {now:5.0f} s  return "
                  f"{m['mean_return']:8.2f}  e_pos {m['mean_e_pos_m'] * 1e3:6.1f} mm  ep len {m['episode_length']:5.0f}"
                  f"  fatal {m['fatal_fraction']:.2f}  ended {m['terminated_fraction']:.2f}  {rate:,.0f} steps/s",
                  file=file, flush=True)
            if out:
                write_csv(os.path.join(out, "training.csv"), rows, TRAIN_COLUMNS)
        if done:
            break
    wall = time.perf_counter() - t0
    n_done = len(rows)
    summary = {"updates": n_done, "env_steps": n_done * per_update, "wall_s": wall, "first_update_s": t_compiled,
               "env_steps_per_s": (n_done - 1) * per_update / (wall - t_compiled) if n_done > 1 else float("nan")}
    return jax.device_get(policy_params(runner.agent, runner.obs_stats)), rows, summary


EVAL_COLUMNS = ("controller", "load_mass_kg", "e_max_m", "phi_max_deg", "t_smax_s", "status", "status_text")


def evaluate(env, env_params, pp: dict, masses) -> tuple:
    """The policy ``pp`` and PD over ``masses`` (kg) on the paper square, one ``sweep_load_masses`` each; returns
    ``(rows, rates)``: :data:`EVAL_COLUMNS` rows and, per controller, plant steps per second of its sweep
    (the second, compiled, call timed)."""
    params, mission, config = env.base_params, env.mission, env.config
    pd_ctrl, pd_gains = get_controller("pd")
    rows, rates = [], {}
    for name, ctrl, gains in (("ppo", qenv.policy_controller(env, env_params, policy_apply), pp),
                              ("pd", pd_ctrl, pd_gains)):
        for _ in range(2):  # the second call is timed
            t = time.perf_counter()
            res = jax.block_until_ready(sweep_load_masses(masses, ctrl, gains, params, mission, config, keep_log=False))
        rates[name] = len(masses) * config.n_steps() / (time.perf_counter() - t)
        status = np.asarray(res.status)
        for i, m in enumerate(masses):
            rows.append({"controller": name, "load_mass_kg": float(m), "status": int(status[i]),
                         "status_text": describe_status(int(status[i])),
                         **{k: float(np.asarray(res.metrics[k])[i]) for k in EVAL_COLUMNS[2:5]}})
    return rows, rates


def parse_args(argv):
    """The options, validated; a bad value raises ``CLIError`` (one line, exit 2)."""
    p = Parser(prog="train_ppo.py", description=__doc__.split("\n")[0])
    for flag, default in (("task", "paper-square"), ("action", "attitude"), ("plant", "paper"), ("envs", "64"),
                          ("steps", "20000000"), ("seed", "0"), ("minutes", "20")):
        p.add_argument(f"--{flag}", default=default)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    if a.task not in qenv.TASKS:
        raise CLIError(f"--task {a.task!r}: choose from {', '.join(qenv.TASKS)}")
    if a.action not in qenv.ACTION_MODES:
        raise CLIError(f"--action {a.action!r}: choose from {', '.join(qenv.ACTION_MODES)}")
    if a.plant not in PRESETS:
        raise CLIError(f"--plant {a.plant!r}: choose from {', '.join(PRESETS)}")
    for name, lo in (("envs", 1), ("steps", 1), ("seed", 0)):
        text = getattr(a, name)
        if not (text.strip().isdigit() and int(text) >= lo) or (name == "envs" and int(text) > 65536):
            raise CLIError(f"--{name} {text!r}: a whole number >= {lo}" + (" and <= 65536" if name == "envs" else ""))
        setattr(a, name, int(text))
    try:
        a.minutes = float(a.minutes)
    except ValueError:
        raise CLIError(f"--minutes {a.minutes!r}: not a number") from None
    if not (math.isfinite(a.minutes) and a.minutes > 0):
        raise CLIError(f"--minutes {a.minutes!r}: a finite number of minutes > 0")
    a.out = check_output_dir(a.out)
    return a


def main(argv=None) -> int:
    try:
        a = parse_args(sys.argv[1:] if argv is None else argv)
    except (CLIError, OutputError) as e:
        print(f"train_ppo.py: error: {e}", file=sys.stderr)
        return 2
    os.makedirs(a.out, exist_ok=True)
    env, env_params = qenv.make(a.task, action=a.action, plant=a.plant, **ENV_OVERRIDES)
    cfg = PPOConfig(envs=a.envs)
    pp, rows, summary = train(env, env_params, cfg, steps=a.steps, seed=a.seed, minutes=a.minutes, out=a.out)
    save_policy(os.path.join(a.out, "policy.npz"), pp)
    write_csv(os.path.join(a.out, "training.csv"), rows, TRAIN_COLUMNS)
    eval_env, eval_params = qenv.make("paper-square", action=a.action, plant=a.plant, **ENV_OVERRIDES)
    ev_rows, rates = evaluate(eval_env, eval_params, pp, PAPER_MASSES)
    write_csv(os.path.join(a.out, "evaluation.csv"), ev_rows, EVAL_COLUMNS)
    report = {"command": " ".join(["python", "sweeps/train_ppo.py", *(sys.argv[1:] if argv is None else argv)]),
              "options": {k: v for k, v in vars(a).items() if k != "out"}, "ppo": cfg._asdict(), "training": summary,
              "sweep_plant_steps_per_s": rates, "evaluation": ev_rows}
    atomic_write(os.path.join(a.out, "evaluation.json"), json.dumps(report, indent=1))
    for r in ev_rows:
        print(f"{r['controller']:4s} {r['load_mass_kg']:5.3f} kg  e_max {r['e_max_m'] * 1e3:8.2f} mm  Phi_max "
              f"{r['phi_max_deg']:6.2f} deg  t_smax {r['t_smax_s']:6.2f} s  {r['status_text']}")
    print(f"training: {summary['env_steps']:,} env steps in {summary['wall_s']:.0f} s "
          f"({summary['env_steps_per_s']:,.0f} env steps/s); sweeps: "
          + ", ".join(f"{k} {v:,.0f} plant steps/s" for k, v in rates.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
