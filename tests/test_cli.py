"""`quadload simulate`: runs end to end, writes a valid NPZ and PNG, refuses bad input with exit 2."""

import os
import subprocess
import sys

import numpy as np
import pytest

from quadload_jax.cli import main

NPZ_KEYS = ("t", "quad_pos", "quad_vel", "euler", "body_rates", "load_pos", "load_vel", "cable_tension",
            "controls", "rotor_speeds", "ref_pos", "ref_vel", "ref_acc", "status")


def test_simulate_end_to_end(tmp_path):
    out, png = tmp_path / "run.npz", tmp_path / "run.png"
    proc = subprocess.run(
        [sys.executable, "-m", "quadload_jax.cli", "simulate", "--controller", "pd", "--load-mass", "0.3",
         "--duration", "4", "--initial-swing", "5", "--out", str(out), "--plot", str(png)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "e_max_m" in proc.stdout and "status" in proc.stdout
    d = np.load(out)
    for k in NPZ_KEYS:
        assert k in d.files, k
    n = d["t"].shape[0]
    assert n == 400 and d["quad_pos"].shape == (n, 3) and d["controls"].shape == (n, 4)
    # the columns belong together: the load velocity is the time derivative of the load position (central
    # differences on the 10 ms log), and the swinging load's tension averages its weight m_L g
    fd = (d["load_pos"][2:] - d["load_pos"][:-2]) / (d["t"][2:] - d["t"][:-2])[:, None]
    assert np.max(np.abs(d["load_vel"][1:-1, :2])) > 0.05  # the load does swing
    np.testing.assert_allclose(fd, d["load_vel"][1:-1], atol=2e-3)
    assert float(np.mean(d["cable_tension"])) == pytest.approx(0.3 * 9.81, rel=0.02)
    swing0 = np.degrees(np.arcsin((d["load_pos"][0, 0] - d["quad_pos"][0, 0]) / 0.5))
    assert abs(swing0 - 5.0) < 1e-3
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp")]


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--load-mass", "0"], "load mass"),
        (["--load-mass", "-0.1"], "load mass"),
        (["--load-mass", "nan"], "--load-mass"),
        (["--load-mass", "0.7"], "beyond what the rotors can lift"),
        (["--load-mass", "0.3", "--no-thrust-limit", "--max-thrust", "5"], "not both"),
        (["--cable-length", "0"], "--cable-length"),
        (["--dt", "0"], "--dt"),
        (["--dt", "-1e-3"], "--dt"),
        (["--dt", "0.05"], "too coarse"),
        (["--controller", "lqr"], "unknown controller"),
        (["--initial-swing", "95"], "--initial-swing"),
        (["--duration", "0"], "--duration"),
        (["--out", "/nonexistent-dir/run.npz"], "does not exist"),
        (["--out", "run.txt"], ".npz"),
        (["--load-estimate", "heavy"], "--load-estimate"),
        (["--bogus"], "unrecognized"),
    ],
)
def test_bad_input_exit_2_one_line(args, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = main(["simulate", "--duration", "1", *args] if "--duration" not in args else ["simulate", *args])
    err = capsys.readouterr().err
    assert code == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0], err
    assert "Traceback" not in err
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("flag", ["--out", "--plot"])
def test_output_under_a_regular_file_is_refused(flag, tmp_path, capsys):
    """A path below a regular file cannot be written by anyone, root included: refused before running,
    one line, nothing written, the file untouched."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    target = blocker / ("run.npz" if flag == "--out" else "run.png")
    code = main(["simulate", "--duration", "1", flag, str(target)])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and str(blocker) in lines[0], err
    assert "Traceback" not in err
    assert os.listdir(tmp_path) == ["file"] and blocker.read_text() == "x"


def test_unwritable_output_directory(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as a user that can write read-only directories")
        code = main(["simulate", "--duration", "1", "--out", str(ro / "run.npz")])
        assert code == 2 and "not writable" in capsys.readouterr().err
    finally:
        ro.chmod(0o700)


def test_json_metrics(capsys):
    import json

    assert main(["simulate", "--duration", "2", "--json", "--load-estimate", "true"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["status"] == 0 and rec["e_max_z_m"] < 0.01 and rec["load_mass_kg"] == 0.3


@pytest.mark.slow
def test_gains_file_used_by_simulate_and_sweep(tmp_path, capsys):
    """A gains file changes the closed loop the same way in `simulate` and `sweep` (and equals the API)."""
    import csv
    import json

    import jax.numpy as jnp

    from quadload_jax import make_params, square_mission, sweep_load_masses
    from quadload_jax.controllers.pd import make_pd, pd_gains
    from quadload_jax.controllers.gains_io import save_gains
    from quadload_jax.simulation.rollout import SimConfig

    g = pd_gains()._replace(kp_pos=jnp.array([6.0, 6.0, 30.0]), kd_pos=jnp.array([5.0, 5.0, 12.0]))
    path = tmp_path / "gains.json"
    save_gains(path, "pd", g)
    assert main(["simulate", "--duration", "3", "--json", "--gains", str(path)]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert main(["sweep", "--controllers", "pd", "--masses", "0.3", "--duration", "3", "--no-progress",
                 "--gains", str(path), "--out", str(tmp_path / "sw")]) == 0
    capsys.readouterr()
    row = next(csv.DictReader(open(tmp_path / "sw" / "results.csv")))
    api = sweep_load_masses([0.3], make_pd(), pd_gains()._replace(
        kp_pos=jnp.array([6.0, 6.0, 30.0]), kd_pos=jnp.array([5.0, 5.0, 12.0])),
        make_params(0.3), square_mission(), SimConfig(duration=3.0), keep_log=False)
    default = sweep_load_masses([0.3], make_pd(), pd_gains(), make_params(0.3), square_mission(),
                                SimConfig(duration=3.0), keep_log=False)
    tuned_ez = float(api.metrics["e_max_z_m"][0])
    assert abs(tuned_ez - float(default.metrics["e_max_z_m"][0])) > 1e-3  # the file matters
    assert sim["e_max_z_m"] == pytest.approx(tuned_ez, rel=1e-4)
    assert float(row["e_max_z_m"]) == pytest.approx(tuned_ez, rel=1e-4)
    # a file of the wrong family is refused
    assert main(["sweep", "--controllers", "smc", "--masses", "0.3", "--duration", "1", "--gains", str(path),
                 "--out", str(tmp_path / "sw2")]) == 2
