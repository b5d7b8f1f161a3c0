"""The sampled closed loop linearised about a hover trim: its dominant eigenvalues and where they leave the unit
circle.

One *cycle* is the controller's slowest period (``Controller.cycle_every`` physics steps: the MPC's
translational period, 50 ms by default; PD and SMC: one 1 ms step), with the faster loops' steps composed inside
it, computed by the closed loop's own steps (:func:`quadload_jax.simulation.rollout.control_periods`).  Its
state is every continuous quantity the loop carries: the plant's 16 scalars, the controller's state (the MPC's
predictor, plans and held inputs; the SMC's filter), the last velocity (the measured acceleration's) and the
rotor speeds with motor dynamics.  Leaves the cycle passes through unchanged and that nothing changes (the
MPC's prepared QPs and predictor gain) are parameters of the map, not states, and are held fixed.

The mission is a hover at ``start``: the cycle map is the same map every cycle, and its fixed point -- the trim,
with the PD's steady altitude sag and the estimators' steady disturbance -- is found by Newton's method on
``F(x) - x`` with the Jacobian by forward-mode differentiation (``jax.jacfwd``), so an unstable trim is found
as well as a stable one.  The eigenvalues of ``dF/dx`` at the trim give the growth per cycle of each mode
(the spectral radius: > 1 unstable) and its frequency ``|arg(lambda)| / (2 pi T)``.

What it accepts: a smooth law (PD, SMC with ``sat`` or ``tanh`` switching, the MPC) about a taut (rigid
cable), unsaturated trim without sensor noise or turbulence, in float64, with any mixer, motor lag, drag, a
steady wind and a measurement latency (the delay line's samples are states too; the map then spans the cycles
that bring the line back to its first slot).  A law that switches discontinuously (the paper's ``sign`` SMC), a
trim at a rotor limit, noise or turbulence (no fixed point) have no derivative or no trim there and are refused
(:class:`ValueError`).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import numerics
from ..controllers.common import prepared_gains
from ..missions.square import square_mission
from ..model import plant
from ..model.sensing import suite_steps
from ..simulation.records import Conditions
from ..simulation.rollout import control_periods

#: the parameters a sweep may vary (fields of :class:`~quadload_jax.model.params.Params`)
SWEEPABLE = ("motor_tau", "load_mass", "cable_length")


class Stability(NamedTuple):
    """The linearised cycle at the trim.

    Attributes:
      spectral_radius: the largest |lambda| of the cycle's Jacobian: the dominant mode's growth per cycle.
      dominant_hz: that mode's frequency |arg lambda| / (2 pi cycle_s), Hz (0 for a real mode).
      cycle_s: one cycle, s.
      eigenvalues: all eigenvalues of the map, complex, (n_states,), largest modulus first (of ``cycles``
        cycles composed with a delay line, :class:`CycleMap`).
      n_states: the cycle's continuous states (parameters of the map excluded).
      trim_residual: max |F(x) - x| at the trim found.
    """

    spectral_radius: float
    dominant_hz: float
    cycle_s: float
    eigenvalues: np.ndarray
    n_states: int
    trim_residual: float


class CycleMap(NamedTuple):
    """``cycles`` cycles of the loop as a map of its states: ``evaluate(z) -> (z_next, status bits, d z_next / d z)``
    over the flat vector ``z`` of the states (float64, n); ``z0`` the loop's own start at hover, ``cycle_s`` s
    per cycle; ``cycles`` 1 unless a measurement delay line makes it the cycles that bring the line back to its
    first slot (:func:`_cycle_periods`)."""

    evaluate: object
    z0: jnp.ndarray
    cycle_s: float
    cycles: int = 1
    step: object = None
    plant_states: int = 0


def _cycle_periods(controller, latency: int = 0, step_cycle: int = 1) -> tuple:
    """``(control periods the linearised map spans, cycles it spans)``: one cycle (the slowest period), composed
    until the delay line of ``latency`` periods is back at its first slot and a sensor suite's sampling and
    delay lines (``step_cycle`` physics steps, :class:`~quadload_jax.model.sensing.SuiteSteps`) repeat (their
    slots turn with the step index, so only such a span is the same map every time)."""
    ce = controller.control_every
    every = controller.cycle_every or ce
    if every % ce:
        raise ValueError(f"cycle_every ({every}) must be a multiple of control_every ({ce})")
    span_steps = math.lcm(every, int(latency) * ce if latency > 0 else every, int(step_cycle))
    return span_steps // ce, span_steps // every


_STATIC = ("controller", "config", "periods", "frozen")


def _start_leaves_raw(params, gains, mission, init_state, environment, *, controller, config, periods):
    """The continuous leaves of the loop's carry at its start, and one cycle from such leaves:
    ``cycle(leaves) -> (leaves after the cycle, status bits)``."""
    carry0, advance = control_periods(params, gains, mission, init_state, controller, config,
                                      Conditions(environment=environment), periods=periods)
    leaves, treedef = jax.tree_util.tree_flatten(carry0[:4])

    def cycle(ls, step0=None):
        step = carry0[5] if step0 is None else jnp.asarray(step0, carry0[5].dtype)
        out = advance((*jax.tree_util.tree_unflatten(treedef, ls), carry0[4], step))
        return jax.tree_util.tree_leaves(out[:4]), out[4]
    return leaves, cycle


def _cycle_raw(z, fixed, params, gains, mission, init_state, environment, *, controller, config, periods, frozen,
               step0=None):
    """One cycle from the states ``z`` and the held leaves ``fixed`` (from the physics step ``step0``; None: the
    loop's start): ``(z_next, status bits)``."""
    leaves, cycle = _start_leaves_raw(params, gains, mission, init_state, environment, controller=controller,
                                      config=config, periods=periods)
    merged, offset, held = [], 0, iter(fixed)
    for leaf, is_held in zip(leaves, frozen):
        if is_held:
            merged.append(next(held))
        else:
            merged.append(z[offset:offset + leaf.size].reshape(leaf.shape).astype(leaf.dtype))
            offset += leaf.size
    out, status = cycle(merged, step0)
    moving = [leaf for leaf, is_held in zip(out, frozen) if not is_held]
    return jnp.concatenate([jnp.ravel(leaf).astype(z.dtype) for leaf in moving]), status


@functools.partial(jax.jit, static_argnames=_STATIC)
def _cycle_and_jacobian(z, fixed, params, gains, mission, init_state, environment, *, controller, config, periods,
                        frozen):
    """``(z_next, status bits, d z_next / d z (n, n))`` of :func:`_cycle_raw`, the derivative by forward mode:
    one program for the value and its Jacobian."""
    def f(x):
        out = _cycle_raw(x, fixed, params, gains, mission, init_state, environment, controller=controller,
                         config=config, periods=periods, frozen=frozen)
        return out[0], out

    jac, (z_next, status) = numerics.jacfwd(f, has_aux=True)(z)  # the marks kept in the tangents
    return z_next, status, jac


@functools.partial(jax.jit, static_argnames=_STATIC)
def _cycle_tangents(z, tangents, step0, fixed, params, gains, mission, init_state, environment, *, controller, config,
                    periods, frozen):
    """``(z after the cycle, the tangents after it)``: one cycle from ``z`` at the physics step ``step0`` and its
    derivative along each of ``tangents`` (a tuple of (n,) vectors)."""
    def f(x):
        return _cycle_raw(x, fixed, params, gains, mission, init_state, environment, controller=controller,
                          config=config, periods=periods, frozen=frozen, step0=step0)[0]

    with numerics.forward_mode_marks():
        outs = [jax.jvp(f, (z,), (t,)) for t in tangents]
    return outs[0][0], tuple(o[1] for o in outs)


@functools.partial(jax.jit, static_argnames=("controller", "config", "periods"))
def _start_and_tangents(tangents, params, gains, mission, init_state, environment, *, controller, config, periods):
    """``(start leaves, the cycle's output tangents leaf by leaf for the input ``tangents``)``."""
    leaves, cycle = _start_leaves_raw(params, gains, mission, init_state, environment, controller=controller,
                                      config=config, periods=periods)
    with numerics.forward_mode_marks():  # the marks kept in the tangents
        return leaves, jax.jvp(cycle, (leaves,), (tangents,), has_aux=True)[1]


def _held_leaves(shapes, run_tangents) -> tuple:
    """Which carry leaves the cycle passes through unchanged and that nothing changes: under a random tangent on
    every leaf, the leaf's tangent comes back exactly (for two independent draws).  ``run_tangents(tangents) ->
    (start leaves, output tangents)``; returns ``(held flags, start leaves)``."""
    held = [True] * len(shapes)
    for seed in (0, 1):
        keys = jax.random.split(jax.random.PRNGKey(seed), len(shapes))
        tangents = [jax.random.normal(k, sh.shape, sh.dtype) for k, sh in zip(keys, shapes)]
        leaves, back = run_tangents(tangents)
        held = [h and bool(np.array_equal(np.asarray(b), np.asarray(t))) for h, b, t in zip(held, back, tangents)]
    return tuple(held), leaves


def cycle_map(params, gains, controller, config, start=(0.0, 0.0, 1.5), environment=None) -> CycleMap:
    """The loop's cycle at a hover at ``start`` (m, world) as a map of its states (all arguments as
    :func:`~quadload_jax.simulation.rollout.rollout`'s; float64 arrays).  ``config.model.cable`` must be rigid;
    a measurement latency (``config.model.latency`` periods) makes the map span the cycles that return the delay
    line to its first slot (``CycleMap.cycles``)."""
    dtype = jnp.asarray(params.cable_length).dtype
    if dtype != jnp.float64:
        raise ValueError("the linearisation runs in float64 (jax.enable_x64 and float64 parameters)")
    if config.model.sensing or (config.model.aero and config.model.turbulence):
        raise ValueError("the linearisation needs a loop without measurement noise or turbulence (no fixed point)")
    gains = prepared_gains(controller, gains)
    mission = square_mission(edge_length=0.0, start=start, dtype=dtype)
    init_state = plant.hover_state(params, start)
    step_cycle = suite_steps(config.model.sensors, config.dt).cycle if config.model.sensors is not None else 1
    periods, cycles = _cycle_periods(controller, config.model.latency, step_cycle)
    args = (params, gains, mission, init_state, environment)
    static = dict(controller=controller, config=config, periods=periods)
    shapes = jax.eval_shape(lambda: _start_leaves_raw(*args, **static)[0])
    frozen, leaves = _held_leaves(shapes, lambda t: _start_and_tangents(t, *args, **static))
    fixed = tuple(leaf for leaf, h in zip(leaves, frozen) if h)
    z0 = jnp.concatenate([jnp.ravel(leaf).astype(dtype) for leaf, h in zip(leaves, frozen) if not h])
    bound = dict(fixed=fixed, params=params, gains=gains, mission=mission, init_state=init_state,
                 environment=environment, frozen=frozen, **static)
    one = dict(bound, periods=periods // cycles)
    steps_per_cycle = periods // cycles * controller.control_every
    plant_states = sum(leaf.size for leaf, h in zip(leaves[:16], frozen[:16]) if not h)
    return CycleMap(evaluate=functools.partial(_cycle_and_jacobian, **bound), z0=z0,
                    cycle_s=steps_per_cycle * config.dt, cycles=cycles,
                    step=lambda z, t, j: _cycle_tangents(z, t, j * steps_per_cycle, **one),
                    plant_states=plant_states)


def _mode_frequency(cmap: CycleMap, z, mu, v) -> float:
    """The frequency (Hz) of the mode of the k-cycle map's eigenvalue ``mu`` and eigenvector ``v`` at the trim
    ``z``: its phase followed cycle by cycle through the plant's states (each cycle's increment within
    (-pi, pi]), so that a mode up to half the cycle rate is told from its aliases (``arg mu / k`` alone tells
    frequencies apart only up to ``1 / (2 k cycle_s)``)."""
    k = cmap.cycles
    if k == 1:
        return abs(math.atan2(mu.imag, mu.real)) / (2.0 * math.pi * cmap.cycle_s)
    n = cmap.plant_states
    t = (jnp.asarray(v.real, z.dtype), jnp.asarray(v.imag, z.dtype))
    ref = v[:n]
    c_prev, phase, zz = np.vdot(ref, v[:n]), 0.0, z
    for j in range(k):
        zz, t = cmap.step(zz, t, j)
        x = np.asarray(t[0][:n]) + 1j * np.asarray(t[1][:n])
        c = np.vdot(ref, x)
        phase += math.atan2((c / c_prev).imag, (c / c_prev).real)
        c_prev = c
    return abs(phase) / (2.0 * math.pi * k * cmap.cycle_s)


def trim(cmap: CycleMap, iterations: int = 30, tol: float = 1e-11):
    """``(z*, Jacobian at z*, residual)``: the fixed point of the cycle by damped Newton's method from the hover
    start (the Jacobian by ``jax.jacfwd``; a step that does not lower the residual is halved); ValueError where it
    does not converge."""
    z = cmap.z0
    z_next, _, jac = cmap.evaluate(z)
    r = z_next - z
    res = float(jnp.max(jnp.abs(r)))
    eye = jnp.eye(z.size, dtype=z.dtype)
    for _ in range(iterations):
        if res <= tol * (1.0 + float(jnp.max(jnp.abs(z)))):
            return z, jac, res
        step = jnp.linalg.solve(jac - eye, r)
        for _ in range(30):  # halve the step until the residual falls
            z_new = z - step
            z_next, _, jac_new = cmap.evaluate(z_new)
            res_new = float(jnp.max(jnp.abs(z_next - z_new)))
            if math.isfinite(res_new) and res_new < res:
                break
            step = 0.5 * step
        else:
            break
        z, r, res, jac = z_new, z_next - z_new, res_new, jac_new
    raise ValueError(f"no trim found: Newton's method did not converge (residual {res:.3g})")


def stability(params, gains, controller, config, start=(0.0, 0.0, 1.5), environment=None) -> Stability:
    """:class:`Stability` of the loop's cycle about its hover trim at ``start`` (``environment``: its wind,
    :func:`~quadload_jax.simulation.rollout.rollout`'s; a map over k cycles (a delay line, a sensor suite) gives
    the growth per cycle ``|mu|^(1/k)`` of its eigenvalues mu, and the dominant mode's frequency from its phase
    followed cycle by cycle, :func:`_mode_frequency`, up to half the cycle rate)."""
    cmap = cycle_map(params, gains, controller, config, start, environment)
    z, jacobian, res = trim(cmap)
    status = int(cmap.evaluate(z)[1])
    if status & plant.STATUS_SATURATED:
        raise ValueError("the trim holds a rotor at its limit: the loop has no derivative there")
    lam, vec = np.linalg.eig(np.asarray(jacobian))
    order = np.argsort(-np.abs(lam), kind="stable")
    lam, vec = lam[order], vec[:, order]
    dominant, k = lam[0], cmap.cycles
    hz = _mode_frequency(cmap, z, dominant, vec[:, 0])
    return Stability(spectral_radius=float(abs(dominant)) ** (1.0 / k), dominant_hz=float(hz), cycle_s=cmap.cycle_s,
                     eigenvalues=lam, n_states=int(z.size), trim_residual=res)


def sweep(params, gains, controller, config, name: str, values, start=(0.0, 0.0, 1.5), environment=None) -> list:
    """:func:`stability` with ``params.<name>`` (one of :data:`SWEEPABLE`) at each of ``values``."""
    if name not in SWEEPABLE:
        raise ValueError(f"a sweep varies one of {', '.join(SWEEPABLE)}, not {name!r}")
    dtype = jnp.asarray(params.cable_length).dtype
    return [stability(params._replace(**{name: jnp.asarray(v, dtype)}), gains, controller, config, start,
                      environment) for v in values]


def critical_value(values, radii):
    """The first value where the spectral radius crosses 1 (linear between the swept values), or None."""
    for (a, ra), (b, rb) in zip(zip(values, radii), zip(values[1:], radii[1:])):
        if (ra - 1.0) * (rb - 1.0) <= 0.0 and ra != rb:
            return float(a + (1.0 - ra) * (b - a) / (rb - ra))
        if ra == 1.0:
            return float(a)
    return None


#: the controllers (``Controller.name``) whose law switches discontinuously: no linearisation
DISCONTINUOUS_LAWS = ("smc(sign)",)


def linearisable(config, environment=None):
    """``(config, environment)`` of the noise-free, taut-cable loop a linearisation takes from a rollout's: the
    measurement noise and the turbulence off, the cable rigid (a hybrid cable's taut mode; an elastic one is
    refused), no ground; ValueError for a wind that changes in time (steps, gusts)."""
    model = config.model
    if model.cable == "elastic":
        raise ValueError("an elastic cable has no taut trim to linearise about")
    if environment is not None:
        wind = environment.wind
        if wind.step_time.size or wind.gust_start.size:
            raise ValueError("a wind with steps or gusts changes the loop in time")
        environment = environment._replace(wind=wind._replace(turb_sigma=jnp.zeros_like(wind.turb_sigma)))
    model = model._replace(sensing=False, cable="rigid", ground=False, turbulence=False)
    return config._replace(model=model), environment

