"""A run's result does not depend on the batch it shares: the same member alone (``quadload simulate``), in a
batch of 11, of 4096, and as a row of a chunked ``quadload sweep`` gives the same metrics and status.

One loop runs every batch size, so the only differences left are XLA's: a vectorised kernel over many members
and a scalar one over a single member may round an operation differently in the last bit, and the closed loop
carries that bit through the mission.  In float64 every continuous law (PD, the boundary-layer SMC, the MPC)
agrees to 1e-9 relative; in float32 the PD to 1e-6, the boundary-layer SMC to 5e-6 (measured 2.9e-6) and the
MPC, whose predictor amplifies it, to ~1e-4 (measured).  The paper's ``sign`` SMC is discontinuous, and its
spread is measured below and in ``docs/performance.md``, not asserted away.
"""

import csv
import json

import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.simulation.batch import batch_params, hover_states, run_batch
from quadload_jax.cli import main
from quadload_jax.controllers.common import prepared_gains
from quadload_jax.controllers.registry import get_controller
from quadload_jax.simulation.metrics import episodes as mission_episodes
from quadload_jax.missions.square import square_mission
from quadload_jax.model.params import make_params
from quadload_jax.paper import PAPER_MASSES
from quadload_jax.simulation.rollout import SimConfig

DURATION = 12.0  # s: the square's first two edges, with their accelerations and stops
MEMBER = 6  # 0.3 kg of the paper's 11 masses
METRICS = ("e_max_m", "theta_max_deg", "rms_xy_m", "rms_z_m", "swing_max_deg", "swing_rms_deg")
#: (controller, precision, relative agreement asserted).  XLA rounds a batched and a single matrix product or
#: reduction differently in the last bit; the MPC's closed loop amplifies that (its predictor's high-gain
#: disturbance state) to ~1e-4 over the run in float32, so its batch independence is asserted in float64 and
#: its float32 spread measured (test_spread_across_batch_sizes_is_measured)
#: (the float64 MPC's 4096-member batch costs ~2 min of the default suite: there it is 512, 4096 with -m slow)
CASES = [("pd", "float32", 1e-6, 4096), pytest.param("smc-sat", "float32", 5e-6, 4096, marks=pytest.mark.slow),
         pytest.param("smc-sat", "float64", 1e-9, 512, marks=pytest.mark.x64),
         pytest.param("mpc", "float64", 1e-9, 512, marks=pytest.mark.x64),
         pytest.param("mpc", "float64", 1e-9, 4096, marks=[pytest.mark.x64, pytest.mark.slow])]


def _batch(name, masses, dtype="float32"):
    dtype = jnp.dtype(dtype)
    ctrl, gains = get_controller(name, dtype=dtype)
    gains = prepared_gains(ctrl, gains)
    mission = square_mission(dtype=dtype)
    cfg = SimConfig(duration=DURATION)
    pb = batch_params(make_params(dtype=dtype), share=True, load_mass=jnp.asarray(masses, dtype))
    res = run_batch(pb, gains, mission, hover_states(pb, mission), ctrl, cfg,
                    episodes=mission_episodes(mission, DURATION), keep_log=False)
    return {k: np.asarray(v) for k, v in res.metrics.items()}, np.asarray(res.status)


def _simulate_cli(name, mass, capsys, dtype):
    x64 = ["--x64"] if dtype == "float64" else []
    assert main(["simulate", "--controller", name, "--load-mass", str(mass), "--duration", str(DURATION),
                 "--json", "--compile-cache", "off", *x64]) == 0
    return json.loads(capsys.readouterr().out)


def _sweep_cli(name, tmp_path, dtype):
    out = tmp_path / name
    x64 = ["--x64"] if dtype == "float64" else []
    assert main(["sweep", "--controllers", name, "--masses", "paper", "--duration", str(DURATION),
                 "--chunk-size", "4", "--out", str(out), "--no-progress", "--compile-cache", "off", *x64]) == 0
    with open(out / "results.csv") as fh:
        return list(csv.DictReader(fh))


def _rel(a, b):
    return abs(float(a) - float(b)) / max(abs(float(b)), 1e-12)


@pytest.mark.parametrize("name, dtype, tol, size", CASES)
def test_a_member_gives_the_same_metrics_alone_in_11_in_4096_and_in_a_chunked_sweep(name, dtype, tol, size, tmp_path,
                                                                                     capsys):
    masses = np.asarray(PAPER_MASSES, dtype)
    m11, s11 = _batch(name, masses, dtype)
    big = np.resize(masses, size)  # 0.3 kg at every 11th member
    m4096, s4096 = _batch(name, big, dtype)
    alone = _simulate_cli(name, float(masses[MEMBER]), capsys, dtype)
    rows = _sweep_cli(name, tmp_path, dtype)
    row = next(r for r in rows if abs(float(r["load_mass_kg"]) - masses[MEMBER]) < 1e-9)
    assert int(row["status"]) == int(s11[MEMBER]) == alone["status"]
    np.testing.assert_array_equal(s4096, np.resize(s11, size))
    worst = {}
    for k in METRICS:
        ref = m11[k][MEMBER]
        assert np.isfinite(ref) and ref != 0.0, k
        last = MEMBER + 11 * ((size - 1 - MEMBER) // 11)  # the batch's last copy of the member
        others = {"alone": alone[k], "sweep": row[k], **{f"{size}[{j}]": m4096[k][j] for j in (MEMBER, last)}}
        for where, value in others.items():
            worst[f"{k} {where}"] = _rel(value, ref)
        # the 4096 batch's copies of every mass against the 11
        tiled = np.resize(m11[k], size)
        worst[f"{k} {size} all"] = float(np.max(np.abs(m4096[k] - tiled) / np.maximum(np.abs(tiled), 1e-9)))
    print(name, "largest relative differences:", sorted(worst.items(), key=lambda kv: -kv[1])[:4])
    assert max(worst.values()) <= tol, worst


@pytest.mark.parametrize("name, bound", [pytest.param("smc", 0.5, marks=pytest.mark.slow),
                                         pytest.param("mpc", 1e-3, marks=pytest.mark.slow)])
def test_spread_across_batch_sizes_is_measured(name, bound):
    """float32 runs of the same member in batches of 1, 11 and 4096: the discontinuous ``sign`` SMC (what one
    rounding bit does to a chattering law) and the MPC (rounding amplified by its predictor).  Printed
    (``pytest -s``, docs/performance.md) and bounded loosely: the statuses equal, e_max within ``bound``."""
    masses = np.asarray(PAPER_MASSES, np.float32)
    runs = {1: _batch(name, masses[MEMBER:MEMBER + 1]), 11: _batch(name, masses),
            4096: _batch(name, np.resize(masses, 4096))}
    idx = {1: 0, 11: MEMBER, 4096: MEMBER}
    e = {b: float(runs[b][0]["e_max_m"][idx[b]]) for b in runs}
    st = {b: int(runs[b][1][idx[b]]) for b in runs}
    spread = (max(e.values()) - min(e.values())) / min(e.values())
    print(f"{name} e_max at 0.3 kg by batch size: {e}; relative spread {spread:.3g}; statuses {st}")
    assert len(set(st.values())) == 1
    assert spread < bound
