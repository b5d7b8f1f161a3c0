"""The gradient-free baselines of the tuning benchmark: a batch of candidates is judged as each alone is, a failed
candidate is infinite without touching the others, and the searches find what they should within their budget."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.controllers.registry import get_controller
from quadload_jax.missions.library import total_duration
from quadload_jax.missions.spec import parse_mission
from quadload_jax.model.params import make_params
from quadload_jax.model.plant import STATUS_FATAL
from quadload_jax.simulation.records import SimConfig
from quadload_jax.tune import evaluate_gains
from quadload_jax.tune import baselines as bl
from quadload_jax.tune.parametrisation import expand_params, gains_from_theta

MISSION = "lemniscate:size=1,period=5,laps=0.25,ramp=1,hover=0.5"


@pytest.mark.x64
def test_a_chunk_of_candidates_is_judged_as_each_alone_and_a_failure_is_infinite():
    mission = parse_mission(MISSION, dtype=jnp.float64)
    masses = [0.1, 0.4]
    params = make_params(0.1, max_total_thrust=31.4, dtype=jnp.float64)
    _, table2 = get_controller("pd", dtype=jnp.float64)
    names = expand_params("pd", ("full",))
    ev = bl.CandidateEvaluator("pd", table2, names, masses, params, mission,
                               SimConfig(duration=total_duration(mission)), bound=20.0, chunk=4)
    rng = np.random.default_rng(0)
    thetas = rng.uniform(-0.5, 0.5, (3, len(names)))
    for name, th in (("kp_roll", 20.0), ("kp_pitch", 20.0), ("kd_roll", -20.0), ("kd_pitch", -20.0)):
        thetas[1, names.index(name)] = th  # attitude P x20, D / 20: an undamped attitude loop diverges
    got = ev(thetas)  # padded to the chunk of 4; 3 counted
    assert ev.evals == 3
    for i in (0, 2):
        gains = gains_from_theta("pd", table2, jnp.asarray(thetas[i]), 20.0, names)
        want = np.max(evaluate_gains("pd", gains, masses, params, mission)["e_rms_m"])
        assert got[i] == pytest.approx(want, rel=1e-9)
    alone = evaluate_gains("pd", gains_from_theta("pd", table2, jnp.asarray(thetas[1]), 20.0, names), masses,
                           params, mission)
    assert math.isinf(got[1]) and np.all((alone["status"] & STATUS_FATAL) != 0)


class _Bowl:
    """A quadratic in log-gain units with its minimum at ``centre``, evaluated like :class:`CandidateEvaluator`."""

    def __init__(self, centre, chunk):
        self.centre, self.chunk, self.bound = np.asarray(centre, float), chunk, 20.0
        self.evals, self.wall_s, self.compile_s = 0, 0.0, 0.0

    def __call__(self, thetas):
        th = np.atleast_2d(thetas)
        self.evals += th.shape[0]
        self.wall_s += 1e-3 * th.shape[0]
        return 1.0 + np.sum((th - self.centre) ** 2, axis=1)


def test_the_searches_descend_a_bowl_within_their_budget():
    centre = np.array([0.7, -0.4, 0.2, 1.1])
    for name, run in (("compass", lambda ev: bl.compass_search(ev, np.zeros(4), ev(np.zeros((1, 4)))[0], 400)),
                      ("cma", lambda ev: bl.cma_search(ev, np.zeros(4), ev(np.zeros((1, 4)))[0], 400, 0.5, seed=0)),
                      ("random", lambda ev: bl.random_search(ev, np.zeros(4), ev(np.zeros((1, 4)))[0], 400, 3.0, 0))):
        ev = _Bowl(centre, chunk=8)
        tr = run(ev)
        assert tr.evals[-1] <= 400 and ev.evals <= 401
        assert all(a >= b for a, b in zip(tr.best, tr.best[1:]))  # best so far never worsens
        excess = tr.best[-1] - 1.0
        assert excess < {"compass": 1e-4, "cma": 1e-4, "random": 0.3}[name], name
        theta, best = tr.at_evals(tr.evals[-1])
        assert best == tr.best[-1] and np.allclose(1.0 + np.sum((theta - centre) ** 2), best)
        assert tr.at_evals(0)[1] == tr.best[0]


def test_single_factor_scans_the_masked_coordinates_and_theta_of_factor_inverts_the_bound():
    for c in (0.1, 1.0, 7.0):
        th = bl.theta_of_factor(c, 20.0)
        b = math.log(20.0)
        assert math.exp(b * math.tanh(th / b)) == pytest.approx(c, rel=1e-9)
    ev = _Bowl([0.5, 0.5, 0.0], chunk=6)
    factors = np.geomspace(0.5, 4.0, 12)
    c, theta, tr = bl.single_factor(ev, [True, True, False], factors)
    assert theta[2] == 0.0 and theta[0] == theta[1]
    want = factors[np.argmin([abs(bl.theta_of_factor(f, 20.0) - 0.5) for f in factors])]
    assert c == pytest.approx(want)
    assert tr.evals[-1] == 12
