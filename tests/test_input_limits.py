"""Every input has a limit (docs/inputs.md): a value beyond it is refused at argument validation -- exit 2,
one line on stderr, no traceback, nothing written -- by every command that takes the option, before anything
is compiled or run (each case runs in-process in well under a second).

One table, one row per (limit class, command): run lengths (--duration, --settle-time, mission laps, heights
and speeds, scenario rates, --latency, tune --horizon, critical-mass holds), physics steps and logged
samples of a run, the physics step's lower bound, CPU devices, grid sizes, input files (size, waypoints),
gains as the run's dtype holds them, the lightest load, gain scales, the square mission's reach, waypoint
time spacing, seeds, release times inside the run, a flight's windows, fit steps and record size.
"""

from __future__ import annotations

import json
import os
import time

import pytest

from quadload_jax.cli import main
from quadload_jax.options import (DT_MIN, MAX_FILE_BYTES, MAX_GRID_RUNS, MAX_LATENCY, MAX_RUN_TIME, MAX_WAYPOINTS,
                                  MIN_LOAD_MASS, MIN_TIME_SPACING)

#: Where each command writes (relative to the test's working directory).
OUT = {"simulate": "run.npz", "sweep": "sw", "scenario": "sw", "tune": "tn", "critical-mass": "cm",
       "flight-fit": "fit.json", "flight": "w.png"}

#: The cheapest valid invocation of each command (the options under test are appended).
BASE = {
    "simulate": ["simulate", "--out", OUT["simulate"]],
    "sweep": ["sweep", "--controllers", "pd", "--masses", "0.3", "--no-progress", "--out", OUT["sweep"]],
    "scenario": ["sweep", "--scenario", "pickup", "--cable", "hybrid", "--controllers", "pd", "--masses", "0.3",
                 "--no-progress", "--out", OUT["scenario"]],
    "tune": ["tune", "--controller", "pd", "--masses", "0.3", "--steps", "1", "--quiet", "--out", OUT["tune"]],
    "critical-mass": ["critical-mass", "--controllers", "pd", "--no-fig12", "--out", OUT["critical-mass"]],
    "flight-fit": ["flight", "--out", OUT["flight-fit"]],  # (each case names the flights it fits)
    "flight": ["flight", "--data", "flight.csv", "--plot", OUT["flight"]],
}

BIG = 2 * MAX_RUN_TIME
SIM, SWEEP, SCEN, TUNE, CM = "simulate", "sweep", "scenario", "tune", "critical-mass"
FLIGHT, FIT = "flight", "flight-fit"
HYBRID = ["--cable", "hybrid"]


def _cases():
    """(id, command, extra options, a phrase of the one line)."""
    c = []

    def add(ident, commands, extra, needle):
        for cmd in commands:
            c.append(pytest.param(cmd, extra, needle, id=f"{ident}-{cmd}"))

    # run lengths
    add("duration", (SIM, SWEEP), ["--duration", f"{BIG:g}"], f"at most {MAX_RUN_TIME:g}")
    add("settle-time", (SIM, SWEEP, TUNE, CM), ["--settle-time", f"{BIG:g}"], f"at most {MAX_RUN_TIME:g}")
    add("settle-plus-mission", (SIM, SWEEP, TUNE, CM), ["--settle-time", f"{MAX_RUN_TIME - 1:g}"], "the run lasts")
    add("laps", (SIM, SWEEP, TUNE, CM), ["--mission", "circle:laps=1e9"], "the mission lasts")
    add("climb-height", (SIM, SWEEP, TUNE), ["--mission", "climb:height=1e9"], "the mission lasts")
    add("waypoint-speed", (SIM, SWEEP, TUNE, CM), ["--mission", "waypoints:two.csv,speed=1e-9"], "the mission lasts")
    add("scenario-rate", (SIM,), [*HYBRID, "--scenario", "pickup:rate=1e-9"], "the profile")
    add("scenario-rate", (SCEN,), ["--climb-rates", "1e-9"], "the profile")
    add("setdown-rate", (SIM,), [*HYBRID, "--scenario", "setdown:rate=1e-9"], "the profile")
    add("latency", (SIM, SWEEP, TUNE, CM, SCEN), ["--latency", "5"], f"at most {MAX_LATENCY:g}")
    add("latency-not-below-run", (SIM, SWEEP), ["--plant", "realistic", "--latency", "0.5", "--duration", "0.4"],
        "not shorter than the 0.4 s run")
    add("imu-latency", (SIM, SWEEP), ["--plant", "realistic", "--imu-latency", "5"], f"at most {MAX_LATENCY:g}")
    add("mocap-rate", (SIM, SWEEP, CM), ["--plant", "realistic", "--mocap-rate", "2000"], "faster than the physics step")
    add("mocap-latency-steps", (SIM, SWEEP), ["--plant", "realistic", "--latency", "0.0105"], "whole number of physics")
    add("horizon", (TUNE,), ["--horizon", f"{BIG:g}"], f"at most {MAX_RUN_TIME:g}")
    add("hold-time", (CM,), ["--hold-time", f"{BIG:g}"], f"at most {MAX_RUN_TIME:g}")
    add("fig12-duration", (CM,), ["--fig12-duration", f"{BIG:g}"], f"at most {MAX_RUN_TIME:g}")
    add("steps", (SIM, SWEEP), ["--dt", "1e-5", "--duration", "2e4"], "physics steps")
    add("steps", (SCEN,), ["--dt", "1e-5", "--climb-rates", "5e-5"], "physics steps")
    add("steps", (CM,), ["--dt", "1e-5", "--hold-time", "2e4"], "physics steps")
    add("log-samples", (SIM,), ["--log-every", "1", "--duration", "2e4"], "the log would hold")
    # the physics step
    add("dt-too-fine", (SIM, SWEEP, CM, SCEN), ["--dt", "1e-9"], f"at least {DT_MIN:g}")
    # CPU devices
    add("cpu-devices", (SWEEP, SCEN), ["--cpu-devices", "100000"], "--cpu-devices 100000 is more than")
    # grid sizes
    add("axis-values", (SWEEP, SCEN, TUNE), ["--masses", "0.1:0.5:100000000"], "a grid axis may hold")
    add("axis-values", (CM,), ["--thrusts", "12:20:100000000"], "a grid axis may hold")
    add("seeds", (SWEEP, SCEN), ["--seeds", "100000000"], "a grid axis may hold")
    add("grid-product", (SWEEP,), ["--masses", "0.1:0.5:10000", "--cable-lengths", "0.4:0.6:10000"], "the sweep is")
    add("grid-product", (SCEN,), ["--masses", "0.1:0.5:10000", "--seeds", "10000"], "the sweep is")
    add("grid-product", (CM,), ["--probes", "100000000"], "the study is")
    add("grid-product-grid-method", (CM,), ["--method", "grid", "--mass-points", "100000000"], "the study is")
    add("chunk-size", (SWEEP, SCEN), ["--chunk-size", str(10**12)], "--chunk-size must be at most")
    add("validation-runs", (TUNE,), ["--validate-seeds", "100000000"], "the before/after table")
    # input files
    add("waypoints-device", (SIM, SWEEP, TUNE, CM), ["--mission", "waypoints:/dev/zero"], "larger than 10 MB")
    add("waypoints-large", (SIM,), ["--mission", "waypoints:big.csv"], "larger than 10 MB")
    add("waypoints-many", (SIM,), ["--mission", "waypoints:many.csv"], f"more than the {MAX_WAYPOINTS}")
    add("gains-device", (SIM, SWEEP, SCEN), ["--gains", "/dev/zero"], "larger than 10 MB")
    add("gains-large", (SIM, SWEEP), ["--gains", "big.json"], "larger than 10 MB")
    # gains as the run holds them
    add("gains-overflow-float32", (SIM, SWEEP, SCEN), ["--gains", "huge.json"], "must be finite in float32")
    add("gains-underflow-float32", (SIM, SWEEP), ["--gains", "tiny.json"], "must be positive in float32")
    # the lightest load
    add("load-mass", (SIM,), ["--load-mass", "1e-40"], f"a load must be finite and at least {MIN_LOAD_MASS:g} kg")
    add("load-mass", (SWEEP, SCEN, TUNE), ["--masses", "1e-40"], f"a load must be finite and at least {MIN_LOAD_MASS:g} kg")
    add("drop-mass", (CM,), ["--recovery", "--drop-masses", "1e-40"], f"a load must be finite and at least {MIN_LOAD_MASS:g} kg")
    add("mass-range", (CM,), ["--mass-range", "1e-40:0.5"], f"a load must be finite and at least {MIN_LOAD_MASS:g} kg")
    # gain scales
    for v in ("0", "-1", "kp_att=0,1", "pd.kd_att=1,-2", "1e300"):
        add(f"gain-scale[{v}]", (SWEEP,), ["--gain-scales", v], "a gain scale must lie within")
    # the square mission's reach
    add("square-reach", (SIM, SWEEP, TUNE), ["--edge-length", "1e9"], "the square mission (--edge-length 1e+09 m)")
    # waypoint times
    add("waypoint-spacing", (SIM, SWEEP, TUNE, CM), ["--mission", "waypoints:close.csv"],
        f"at least {MIN_TIME_SPACING:g} s apart")
    add("waypoint-spacing-float32", (SIM,), ["--mission", "waypoints:close32.csv"], "in the run's precision")
    # seeds
    add("seed-2^32", (SIM, SWEEP, TUNE, CM, SCEN), ["--seed", str(2**32)], "0 <= seed < 2^31")
    add("seed-2^31", (SIM, SWEEP, TUNE, CM), ["--seed", str(2**31)], "0 <= seed < 2^31")
    add("seed-negative", (SIM, SWEEP), ["--seed", "-1"], "0 <= seed < 2^31")
    add("seeds-past-2^31", (SWEEP, SCEN), ["--seed", str(2**31 - 10), "--seeds", "100"], "exceed 2^31 - 1")
    add("held-out-seeds-past-2^31", (TUNE,), ["--seed", str(2**31 - 10)], "held-out seeds")
    # release times inside the run
    add("release-time", (SIM,), [*HYBRID, "--scenario", "release:time=1000"], "inside the 75 s run")
    add("release-time-duration", (SIM,), [*HYBRID, "--scenario", "release:time=20", "--duration", "10"],
        "inside the 10 s run")
    c.append(pytest.param(SCEN, ["--scenario", "release:time=1000"], "inside the 75 s run", id="release-time-scenario"))
    c.append(pytest.param(SCEN, ["--scenario", "release", "--release-times", "10,100"], "--release-times must lie",
                          id="release-times-scenario"))
    # flights (docs/flight.md): windows, fit steps, the record's size
    add("flight-window", (FLIGHT,), ["--windows", "500"], "outside [1, 120] s")
    add("flight-windows-many", (FLIGHT,), ["--windows", "1,2,3,4,5,6,7,8,9"], "more than 8")
    add("flight-steps", (FIT,), ["--fit", "flight.csv", "--steps", "100000"], "--steps must be in 1..5000")
    add("flight-device", (FIT,), ["--fit", "/dev/zero"], "more than 64 MB")
    return c


def _inputs(d):
    """The input files the table refers to, in the working directory ``d``."""
    (d / "two.csv").write_text("x,y,z\n0,0,1.5\n1,0,1.5\n")
    (d / "flight.csv").write_text("t,x,y,z,qx,qy,qz,qw,load_x,load_y,load_z\n"
                                  + "".join(f"{k / 30},0,0,3.5,0,0,0,1,0,0,0.5\n" for k in range(60)))
    (d / "many.csv").write_text("x,y,z\n" + "".join(f"{k % 2},{k // 2},1.5\n" for k in range(MAX_WAYPOINTS + 1)))
    (d / "close.csv").write_text("t,x,y,z\n0,0,0,1.5\n1e-9,0.5,0,1.5\n5,1,0,1.5\n")
    # 2 ms apart in float64, one instant in float32 (its spacing at 1e5 s is 7.8 ms)
    (d / "close32.csv").write_text("t,x,y,z\n0,0,0,1.5\n100000,0.5,0,1.5\n100000.002,1,0,1.5\n")
    for name in ("big.csv", "big.json"):
        with open(d / name, "wb") as fh:  # sparse: no disk space
            fh.truncate(MAX_FILE_BYTES + 1)
    from quadload_jax.controllers.pd import pd_gains
    from quadload_jax.controllers.gains_io import FORMAT, VERSION, gains_to_dict

    for name, value in (("huge.json", 1e300), ("tiny.json", 1e-300)):
        fields = gains_to_dict("pd", pd_gains())
        fields["kp_pos"] = [value, value, value]
        (d / name).write_text(json.dumps({"format": FORMAT, "version": VERSION, "controller": "pd", "gains": fields}))
    return sorted(os.listdir(d))


@pytest.mark.parametrize("command,extra,needle", _cases())
def test_refused_at_validation(command, extra, needle, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    inputs = _inputs(tmp_path)
    t0 = time.perf_counter()
    code = main(BASE[command] + extra)
    took = time.perf_counter() - t0
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, (out, err)
    assert len(lines) == 1 and lines[0].startswith("quadload:") and needle in lines[0], err
    assert "Traceback" not in err
    assert not os.path.exists(OUT[command]) and sorted(os.listdir(tmp_path)) == inputs  # nothing written
    assert took < 10.0, f"refused after {took:.1f} s: the check must come before any compilation"


@pytest.mark.parametrize("command,phrases", [
    ("simulate", [f"at most {MAX_RUN_TIME:g} s", f"{DT_MIN:g} ..", f"at most {MAX_LATENCY:g} s", "2^31",
                  f"{MAX_FILE_BYTES / 1e6:g} MB", f"at least {MIN_LOAD_MASS:g}", f"{MAX_WAYPOINTS} minimum-snap"]),
    ("sweep", [f"at most {MAX_RUN_TIME:g} s", f"{DT_MIN:g} ..", "2^31", f"{MAX_GRID_RUNS:.0e}", "at most 4 per core",
               f"within 1e-06 .. 1e+06", f"at least {MIN_LOAD_MASS:g} kg"]),
    ("tune", [f"at most {MAX_RUN_TIME:g}", "2^31", f"at most {MAX_LATENCY:g} s"]),
    ("critical-mass", [f"{DT_MIN:g} ..", f"at most {MAX_RUN_TIME:g}", f"{MAX_GRID_RUNS:.0e}", "2^31"]),
    ("flight", ["each in [1, 120], at most 8", "1..5000"]),
])
def test_limits_are_in_the_help(command, phrases, capsys):
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for phrase in phrases:
        assert phrase in text, phrase


def test_limits_are_documented():
    """docs/inputs.md gives every limit constant of quadload_jax.options by name."""
    from quadload_jax import options

    doc = (os.path.dirname(__file__) + "/../docs/inputs.md")
    text = open(doc).read()
    names = [n for n in vars(options) if n.isupper() and not n.startswith("_")]
    assert names and all(n in text for n in names), [n for n in names if n not in text]
