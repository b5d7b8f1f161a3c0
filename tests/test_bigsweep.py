"""Dense sweeps (quadload_jax.sweep): grid parsing and member ids, the results.csv contract with the paper's
tables, SIGKILL + --resume equal to an uninterrupted run, an unstable member flagged while the rest of its
chunk is unchanged, the progress bar, and the CLI's refusals (exit 2, one line)."""

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from quadload_jax import bigsweep
from quadload_jax.model import plant
from quadload_jax import sweep as qs
from quadload_jax.cli import main as cli_main
from quadload_jax.sweep import grid
from quadload_jax.sweep.grid import GridError, parse_values


def sweep_main(argv):
    return cli_main(["sweep", *argv])

# Short runs: 3 s of the mission at 1 ms, chunks of 16 members.
SHORT = ["--duration", "3", "--chunk-size", "16", "--no-progress"]


def _env(tmp_path):
    env = dict(os.environ)
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path / "jax-cache")  # the runs share one compile
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env.pop("XLA_FLAGS", None)
    return env


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# ---------------------------------------------------------------------------------------------------------
# Grids.


def test_parse_values_forms_and_errors():
    assert parse_values("paper", "--masses", paper=(0.005, 0.05)) == (0.005, 0.05)
    assert parse_values("0.1, 0.2,0.35", "--x") == (0.1, 0.2, 0.35)
    v = parse_values("0.005:0.6:10000", "--masses", positive=True)
    assert len(v) == 10000 and v[0] == 0.005 and v[-1] == 0.6
    assert parse_values("2:9:1", "--x") == (2.0,)
    assert parse_values("1,inf", "--t", allow_inf=True)[1] == float("inf")
    for bad, kw in [("", {}), ("a,b", {}), ("1:2", {}), ("1:2:0", {}), ("1:2:x", {}), ("nan", {}),
                    ("1,inf", {}), ("0,1", {"positive": True}), ("-1:1:3", {"positive": True}),
                    ("paper", {})]:
        with pytest.raises(GridError):
            parse_values(bad, "--x", **kw)


def test_cartesian_product_has_stable_ids_last_axis_fastest():
    g = grid.make_grid((0.1, 0.2, 0.3), cable_lengths=(0.5, 1.0), gain_scales=[grid.parse_gain_scale("1,2")])
    assert g.size("pd") == 12 and g.shape("pd") == (3, 2, 2)
    m = g.members("pd", 0, 12)
    assert m["member_id"].tolist() == list(range(12))
    assert m["load_mass_kg"].tolist() == [0.1] * 4 + [0.2] * 4 + [0.3] * 4
    assert m["cable_length_m"].tolist() == [0.5, 0.5, 1.0, 1.0] * 3
    assert m["gain_scale"].tolist() == [1.0, 2.0] * 6
    part = g.members("pd", 5, 9)  # any range gives the same members as the whole
    for k in m:
        assert part[k].tolist() == m[k][5:9].tolist()
    assert grid.Grid.from_json(json.loads(json.dumps(g.to_json()))).digest() == g.digest()
    assert grid.make_grid((0.1, 0.2, 0.31)).digest() != grid.make_grid((0.1, 0.2, 0.3)).digest()


def test_named_gain_scalings():
    from quadload_jax.controllers.pd import pd_gains
    from quadload_jax.controllers.smc import smc_gains

    a = grid.parse_gain_scale("kp_att=0.5:2:4")
    b = grid.parse_gain_scale("pd.kd_att=1,3", controllers=("pd", "smc"))
    assert a.name == "gain_scale_kp_att" and a.values == (0.5, 1.0, 1.5, 2.0) and a.controllers is None
    assert b.name == "gain_scale_pd_kd_att" and b.controllers == ("pd",)
    g = grid.make_grid((0.3,), gain_scales=[grid.parse_gain_scale("2"), b])
    assert g.size("pd") == 2 and g.size("smc") == 1  # the pd-only axis is not in smc's grid
    mult = grid.gain_multipliers(g, "pd", pd_gains(), g.members("pd", 0, 2))
    assert mult["kd_att"].tolist() == [2.0, 6.0] and mult["kp_pos"].tolist() == [2.0, 2.0]
    assert "load_mass_estimate" not in mult and "tilt_limit" not in mult
    assert set(grid.gain_multipliers(g, "smc", smc_gains(), g.members("smc", 0, 1))) == {"k", "lam"}
    # a variant scales the fields of its family (not its boundary layer or rate filter)
    assert set(grid.gain_multipliers(g, "smc-sat", smc_gains(), g.members("smc-sat", 0, 1))) == {"k", "lam"}
    grid.check_gain_fields(g, {"pd": pd_gains(), "smc": smc_gains()})
    with pytest.raises(GridError, match="no field"):
        grid.check_gain_fields(grid.make_grid((0.3,), gain_scales=[a]), {"pd": pd_gains(), "smc": smc_gains()})
    with pytest.raises(GridError, match="not in the sweep"):
        grid.parse_gain_scale("mpc.y_rot=1,2", controllers=("pd",))


def test_auto_batch_shape():
    # bounded by memory, capped, a multiple of the devices and of the lanes, no larger than needed
    assert qs.auto_batch_shape(11, 1000, 1e9, 1, "cpu") == 16
    assert qs.auto_batch_shape(10_000, 1000, 1e9, 1, "cpu") == 256
    assert qs.auto_batch_shape(10_000, 1e6, 100e6, 1, "cpu") == 64
    assert qs.auto_batch_shape(10_000, 1000, 1e9, 4, "cpu") == 1024
    assert qs.auto_batch_shape(100_000, 1000, 1e12, 1, "gpu") == 16384
    assert qs.auto_batch_shape(30, 1000, 1e9, 4, "cpu") == 32


# ---------------------------------------------------------------------------------------------------------
# CLI contract and refusals.


@pytest.mark.parametrize("args,needle", [
    (["--masses", "0"], "--masses"),
    (["--masses", "0.1:0.5"], "--masses"),
    (["--masses", "0.7"], "beyond what the rotors can lift"),
    (["--masses", "0.3", "--max-thrusts", "5,12"], "beyond what the rotors can lift"),
    (["--max-thrusts", "20", "--max-thrust", "20"], "not both"),
    (["--max-thrusts", "20", "--rotor-speeds-max", "400"], "not both"),
    (["--cable-lengths", "0.5,-1"], "--cable-lengths"),
    (["--cable-lengths", "0.5,1", "--cable-length", "0.7"], "not both"),
    (["--gain-scales", "kq=1,2"], "no field"),
    (["--gain-scales", "smc.k=1,2"], "not in the sweep"),
    (["--gain-scales", "1,x"], "--gain-scales"),
    (["--controllers", "lqr"], "unknown controller"),
    (["--controllers", "pd,pd"], "twice"),
    (["--chunk-size", "0"], "--chunk-size"),
    (["--memory-limit", "-1"], "--memory-limit"),
    (["--runner", "dask"], "--runner"),
    (["--ray-address", "auto"], "--runner ray"),
    (["--load-estimate", "0.2"], "none or true"),
    (["--dt", "0.05"], "too coarse"),
    (["--resume", "--restart"], "not both"),
    (["--bogus"], "unrecognized"),
])
def test_bad_input_exit_2_one_line(args, needle, capsys, tmp_path):
    code = sweep_main(["--controllers", "pd", "--out", str(tmp_path / "o"), *args])
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert code == 2 and len(lines) == 1 and needle in lines[0], err
    assert not (tmp_path / "o").exists()


def test_paper_masses_contract_and_tables(tmp_path, capsys):
    out = tmp_path / "paper"
    assert sweep_main(["--controllers", "pd", "--masses", "paper", "--out", str(out), "--duration", "2",
                       "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "Table 3" in text and "Table 4" in text and "50.6" in text  # the paper's 0.3 kg PD value beside ours
    rows = _rows(out / "results.csv")
    assert [float(r["load_mass_kg"]) for r in rows] == [0.005, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5]
    for col in ("controller", "load_mass_kg", "e_max_m", "phi_max_deg", "t_smax_s", "status", "member_id"):
        assert col in rows[0]
    assert all(r["controller"] == "pd" and r["status"] == "0" for r in rows)
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] and man["chunks_done"] == ["pd-000000"] and man["controllers"]["pd"]["batch_shape"] == 16
    assert len(json.loads((out / "results.json").read_text())) == 11
    # a second run of a finished sweep starts over quietly; --resume of a finished one recomputes nothing
    assert sweep_main(["--controllers", "pd", "--masses", "paper", "--out", str(out), "--duration", "2",
                       "--no-progress", "--resume"]) == 0
    assert _rows(out / "results.csv") == rows
    assert "closed loops in" not in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------------------
# Fault isolation.


def _spec(masses, gain_scales, duration=3.0):
    axes = [grid.Axis(grid.GAIN_SCALE, tuple(gain_scales))]
    return qs.SweepSpec(controllers=("pd",), controller_options={"pd": {}},
                        grid=grid.make_grid(masses, gain_scales=axes), dt=1e-3, duration=duration,
                        log_every={"pd": 10})


def test_unstable_member_flagged_rest_of_chunk_unchanged(tmp_path):
    masses = tuple(np.linspace(0.005, 0.5, 8).tolist())
    # 8 masses x (stable, negative gains): one chunk of 16 holding both
    mixed = qs.run_sweep(_spec(masses, (1.0, -1.0)), str(tmp_path / "mixed"), chunk_size=16, progress=False)
    clean = qs.run_sweep(_spec(masses, (1.0,)), str(tmp_path / "clean"), chunk_size=16, progress=False)
    assert len(mixed) == 16 and len(clean) == 8
    bad = [r for r in mixed if r["gain_scale"] == -1.0]
    good = [r for r in mixed if r["gain_scale"] == 1.0]
    assert all(r["status"] & plant.STATUS_FATAL for r in bad), [r["status_text"] for r in bad]
    assert any("non-finite" in r["status_text"] for r in bad)
    assert all(np.isfinite(r["e_max_m"]) for r in mixed)  # frozen at the last finite state: rows stay usable
    skip = ("member_id",)
    for g, c in zip(good, clean):
        assert {k: v for k, v in g.items() if k not in skip} == {k: v for k, v in c.items() if k not in skip}


# ---------------------------------------------------------------------------------------------------------
# SIGKILL mid-way, --resume: the merged result equals an uninterrupted run.

_SLOW_DRIVER = textwrap.dedent("""
    import os, sys, time
    from quadload_jax.cli import standalone_main
    from quadload_jax.sweep import store

    orig = store.record_chunk

    def record(out_dir, manifest, res, cols, **kw):
        if res.index >= 1:  # chunk 1 is in flight: leave a torn temporary file and wait to be killed
            with open(os.path.join(out_dir, "chunks", ".tmp-torn.csv"), "w") as fh:
                fh.write("controller,member_id\\npd,1")
            print("INFLIGHT", flush=True)
            time.sleep(120)
        orig(out_dir, manifest, res, cols, **kw)

    store.record_chunk = record
    sys.exit(standalone_main("sweep", sys.argv[1:]))
""")


def test_sigkill_then_resume_equals_uninterrupted(tmp_path, capsys):
    args = ["--controllers", "pd", "--masses", "0.005:0.5:56", *SHORT]  # 4 chunks, the last one padded
    env = _env(tmp_path)
    # the uninterrupted run through `python -m quadload_jax.sweep`, the resumed one through the old
    # `python -m quadload_jax.bigsweep`: both are `quadload sweep`
    full = subprocess.Popen([sys.executable, "-m", "quadload_jax.sweep", *args, "--out", str(tmp_path / "full")],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = subprocess.Popen([sys.executable, "-c", _SLOW_DRIVER, *args, "--out", str(tmp_path / "part")], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        for line in killed.stdout:
            if "INFLIGHT" in line or time.time() > deadline:
                break
        assert killed.poll() is None, killed.stderr.read()
        killed.send_signal(signal.SIGKILL)
        killed.wait(30)
    finally:
        if killed.poll() is None:
            killed.kill()
    part = tmp_path / "part"
    man = json.loads((part / "manifest.json").read_text())
    assert man["chunks_done"] == ["pd-000000"] and not man["complete"]
    assert not (part / "results.csv").exists()

    # without --resume an unfinished sweep is refused; with other settings too (in-process: nothing runs)
    for extra, needle in (([], "--resume"), (["--resume", "--band-deg", "0.3"], "other settings")):
        assert sweep_main([*args, *extra, "--out", str(part)]) == 2
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1, err

    res = subprocess.run([sys.executable, "-m", "quadload_jax.bigsweep", *args, "--resume", "--out", str(part)],
                         env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "resuming: 16 of 56 members already done" in res.stderr
    assert "40 closed loops" in res.stdout  # only the missing chunks ran
    out, err = full.communicate(timeout=300)
    assert full.returncode == 0, err

    a = (tmp_path / "full" / "results.csv").read_text()
    b = (part / "results.csv").read_text()
    assert a == b
    rows = _rows(part / "results.csv")
    assert [int(r["member_id"]) for r in rows] == list(range(56))
    assert not [f for f in os.listdir(part / "chunks") if f.startswith(".tmp")]
    assert json.loads((part / "manifest.json").read_text())["complete"]


def test_ray_runner_missing_is_one_line(monkeypatch, capsys, tmp_path):
    from quadload_jax.sweep import ray as sweep_ray

    monkeypatch.setattr(sweep_ray, "available", lambda: False)
    assert bigsweep.main(["--controllers", "pd", "--runner", "ray", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install" in err and "ray" in err


def test_progress_bar_in_a_log_file():
    import io

    # not a terminal: one line per redraw, at most one per interval, and always the last one
    buf = io.StringIO()
    bar = qs.Progress(100, 20, buf, min_interval=3600.0)
    bar.start("pd")
    time.sleep(0.01)
    bar.update(30)
    bar.update(10)  # within the interval: no line
    bar.start("smc")
    bar.update(40)
    bar.close()
    lines = buf.getvalue().splitlines()
    assert "\r" not in buf.getvalue() and len(lines) == 2, lines
    assert "20/100 members" in lines[0] and "sweep pd" in lines[0]
    assert "100/100 members" in lines[1] and "sweep smc" in lines[1] and "members/s" in lines[1]
    assert "ETA" in lines[1] and "[" + "#" * 24 + "]" in lines[1]
    buf = io.StringIO()
    bar = qs.Progress(10, 0, buf, min_interval=0.0)
    bar.start("pd")
    bar.update(5)
    assert "5/10 members ( 50.0 %)" in buf.getvalue().splitlines()[-1]
    quiet = io.StringIO()
    bar = qs.Progress(10, 0, quiet, enabled=False)
    bar.start("pd")
    bar.update(10)
    bar.close()
    assert quiet.getvalue() == ""


def test_float64_spec_needs_x64():
    # the library never turns x64 on: a float64 spec in a float32 process is refused, not silently downcast
    spec = _spec((0.1,), (1.0,))._replace(x64=True)
    with pytest.raises(qs.SweepError, match="x64"):
        qs.ChunkRunner(spec, "pd", 8)


def test_old_names_still_import():
    from quadload_jax.sweep import PAPER_MASSES, get_controller, run_batch, slice_log  # noqa: F401

    assert bigsweep.SweepSpec is qs.SweepSpec and bigsweep.run_sweep is qs.run_sweep
    assert len(PAPER_MASSES) == 11 and get_controller("pd")[1].kp_pos.shape == (3,)


def _sweep_spec(argv):
    from quadload_jax.cli import build_parser
    from quadload_jax.commands.sweep import spec_from_args

    return spec_from_args(build_parser().parse_args(["sweep", *argv]))


def test_the_mpc_of_a_sweep_is_built_for_its_time_step(tmp_path):
    # The MPC's sample times are multiples of the physics step: at dt = 2 ms its attitude loop runs every
    # 5 steps, not the 10 of the 1 ms default.
    spec = _sweep_spec(["--controllers", "mpc,mpc-plain", "--masses", "0.3", "--dt", "0.002", "--duration", "1",
                  "--out", str(tmp_path / "o")])
    for name in ("mpc", "mpc-plain"):
        r = qs.ChunkRunner(spec, name, 8)
        assert r.ctrl.control_every == 5 and r.config.log_every % 5 == 0, name
    assert qs.get_controller("mpc")[0].control_every == 10


def test_the_lift_check_uses_the_largest_thrust_of_the_grid(tmp_path):
    out = str(tmp_path / "o")
    spec = _sweep_spec(["--masses", "0.7,0.9", "--max-thrusts", "20,30", "--out", out])  # 30 N lifts 2.06 kg
    assert spec.grid.axis("load_mass_kg").values == (0.7, 0.9)
    assert sweep_main(["--masses", "0.7,0.9", "--max-thrusts", "12,15", "--out", out]) == 2  # 15 N: 0.53 kg
    assert sweep_main(["--masses", "0.7", "--out", out]) == 2  # the default 15.70 N: 0.6 kg
