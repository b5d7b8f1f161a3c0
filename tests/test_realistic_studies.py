"""The critical-mass study and the tuner on the realistic plant preset (quadload_jax.presets).

Surface cells and a load drop on the realistic preset run and give finite numbers; at the near-limit cell
where the paper's per-rotor clipping lets PD diverge (16 N, 0.032 m/s^2, 0.62 kg; docs/critical_mass.md),
the attitude-priority mixer keeps it finite; a short tuning run through the noisy closed loop has finite
gradients, and its before/after table is judged over held-out seeds, never the tuning ones; the commands
refuse a bad preset or seed count with one line.  float32, short horizons.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadload_jax import critical_mass as cm
from quadload_jax.model import plant as plant_mod
from quadload_jax import tune as T
from quadload_jax.cli import main as cli_main
from quadload_jax.controllers.registry import get_controller
from quadload_jax.missions.square import SQUARE_DIRECTIONS, square_mission
from quadload_jax.model.params import TABLE1, make_params
from quadload_jax.presets import model_of, params_kwargs, preset
from quadload_jax.simulation.rollout import SimConfig

REALISTIC = preset("realistic")
PAPER = preset("paper")


@pytest.fixture(scope="module")
def pd():
    return get_controller("pd")


@pytest.mark.slow  # CI time (~40 s each)
def test_surface_cells_on_the_realistic_preset(pd):
    """An easy cell passes, the near-limit one stays finite with the priority mixer (it sinks: the
    mixer gives up thrust for attitude), and the noise and motors change the numbers from the paper's."""
    ctrl, gains = pd
    cells = dict(thrusts=[16.0, 16.0], accels=[1.0, cm.PAPER_ACCEL], masses=[0.1, 0.62])
    out = cm.evaluate_cells(ctrl, gains, **cells, plant=REALISTIC, seed=3)
    for k in ("e_max_xy_m", "e_max_z_m", "vz_end_mps", "arrival_s"):
        assert np.all(np.isfinite(out[k])), k
    status = out["status"]
    assert not np.any(status & plant_mod.STATUS_NONFINITE)
    assert bool(out["pass"][0])  # 0.1 kg at 1 m/s^2: well inside the limit
    assert out["e_max_xy_m"][0] < 0.1
    assert status[1] & plant_mod.STATUS_THRUST_GIVEN_UP  # informational, not fatal
    assert bool(out["pass_xy"][1])  # it still tracks the edge
    paper = cm.evaluate_cells(ctrl, gains, [16.0], [1.0], [0.1])
    assert out["e_max_xy_m"][0] != paper["e_max_xy_m"][0]


def test_priority_mixer_keeps_pd_finite_where_clipping_diverges(pd):
    """16 N, 0.032 m/s^2, 0.62 kg: with per-rotor clipping a saturated collective leaves no attitude torque
    and the run diverges; the attitude-priority mixer (the only change) gives up thrust instead."""
    ctrl, gains = pd
    cell = ([16.0], [cm.PAPER_ACCEL], [0.62])
    clip = cm.evaluate_cells(ctrl, gains, *cell, plant=PAPER)
    prio = cm.evaluate_cells(ctrl, gains, *cell, plant=PAPER._replace(mixer="priority"))
    assert clip["status"][0] & plant_mod.STATUS_NONFINITE
    assert not bool(clip["pass"][0])
    assert not prio["status"][0] & plant_mod.STATUS_NONFINITE
    assert prio["status"][0] & plant_mod.STATUS_THRUST_GIVEN_UP
    assert bool(prio["pass"][0]) and prio["e_max_xy_m"][0] < 0.01


@pytest.mark.slow  # CI time (~40 s each)
def test_a_drop_on_the_realistic_preset(pd):
    """Dropping 0.3 kg mid-edge: the PD, which knows only m_q, climbs by about its steady-offset change
    Δm g / (m_q K_pz); the numbers are finite and the run is not fatal."""
    ctrl, gains = pd
    mission = square_mission(directions=SQUARE_DIRECTIONS[:1], hover_time=3.0)  # 18 s
    rows, logs, meta = cm.drop_sweep({"pd": (ctrl, gains)}, change_times=(7.5,), masses=(0.3,), mission=mission,
                                     window=5.0, plant=REALISTIC, seed=1)
    (row,) = rows
    for k in cm.RECOVERY_METRICS:
        assert math.isfinite(row[k]), k
    assert not row["status"] & plant_mod.STATUS_FATAL
    offset = (0.3 - 0.005) * 9.81 / (TABLE1["quad_mass"] * float(gains.kp_pos[2]))  # 0.145 m
    assert 0.5 * offset < row["z_jump_m"] < 2.0 * offset
    assert np.all(np.isfinite(logs["pd"].quad_pos))


@pytest.mark.slow  # the seeds and held-out draws of tuning: also tests/test_tune_more.py (robust tuning)
def test_tuning_on_the_realistic_preset_and_held_out_seeds():
    # the realistic vehicle's actuation and sensing with the rigid cable: the tuner's seeds and validation are
    # what is tested (reverse mode through the hybrid cable's events: tests/test_cable.py; 3x the time here)
    REALISTIC = preset("realistic")._replace(cable="rigid", ground=False)
    masses = (0.1, 0.3)
    res = T.tune("pd", masses=masses, steps=2, horizon=1.0, plant=REALISTIC, seed=5, progress=None)
    assert res.seeds == (5, 6)  # one fixed noise seed per mass member
    assert all(r["finite"] == 1 for r in res.history)
    assert all(math.isfinite(r["grad_norm"]) and r["grad_norm"] > 0 for r in res.history[:-1])
    assert T.result_meta(res)["tuning_seeds"] == [5, 6]

    seeds = T.validation_seeds(5, 2)
    assert seeds == [1005, 1006] and not set(seeds) & set(res.seeds)
    params = make_params(0.1, **params_kwargs(REALISTIC))
    mission = square_mission()
    cfg = SimConfig(duration=4.0, model=model_of(REALISTIC, 1e-3))
    rows = T.before_after_rows("pd", res.base_gains, res.gains, list(masses), params, mission, cfg,
                               plant=REALISTIC, seeds=seeds)
    assert [r["load_mass_kg"] for r in rows] == list(masses)
    for r in rows:
        assert r["n_seeds"] == 2 and r["seeds"] == "1005-1006"
        for k in T.BEFORE_AFTER_METRICS:
            for side in ("table2", "tuned"):
                assert math.isfinite(r[f"{k}_{side}"])
                assert r[f"{k}_{side}_worst"] >= r[f"{k}_{side}"]
    # the seeds matter: the two held-out draws differ somewhere (the mean is below the worst)
    assert any(r[f"{k}_table2_worst"] > r[f"{k}_table2"] for r in rows for k in ("e_max_m", "phi_max_deg"))
    # one seed: the mean is that run; the per-seed evaluation agrees with the batched table
    ev = T.evaluate_gains("pd", res.base_gains, list(masses), params, mission, cfg, plant=REALISTIC, seeds=seeds)
    assert ev["e_max_m"].shape == (2, 2)
    np.testing.assert_allclose(ev["e_max_m"].mean(1), [r["e_max_m_table2"] for r in rows], rtol=1e-6)
    summary = T.summarize_rows(rows)
    assert any(s["agg"] == "worst_seed" for s in summary)


@pytest.mark.parametrize("argv,needle", [
    (["critical-mass", "--plant", "nope"], "unknown plant preset"),
    (["tune", "--plant", "nope"], "unknown plant preset"),
    (["tune", "--validate-seeds", "0"], "--validate-seeds"),
    (["tune", "--validate-plant", "nope"], "--validate-plant"),
    (["critical-mass", "--plant", "realistic", "--seed", "-1"], "--seed"),
])
def test_commands_refuse_bad_plant_options(tmp_path, capsys, argv, needle):
    out = tmp_path / "o"
    assert cli_main(argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err
    assert not out.exists()
