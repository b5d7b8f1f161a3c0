"""``quadload view``'s scene, on a headless viser server: the vehicle, cable and load of the run and time shown
are the log's, the cable is grey while slack and on the tension colour map while taut, the run picker and
the slider show what they name, playback moves the time on; the command refuses a missing path, a folder
without logs and a bad port with one line."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest

viser = pytest.importorskip("viser")

from quadload_jax.cli import main  # noqa: E402
from quadload_jax.simulation import logfiles  # noqa: E402
from quadload_jax.viz import scene, viewer  # noqa: E402
from sweep_logs_case import N_MEMBERS, run_sweep  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """The small sweep saved with --save-logs, and a single run in ``quadload simulate --out``'s format whose
    cable is slack for its first half (a hybrid cable: zero tension) and taut after."""
    base = tmp_path_factory.mktemp("viewer")
    assert run_sweep(base / "sweep", "--save-logs") == 0
    run = logfiles.folder_runs(str(base / "sweep"))[2]
    log = {k: np.asarray(v) for k, v in run.log.items() if k != "cable_model"}
    n = len(log["t"])
    log["cable_tension"] = np.where(np.arange(n) < n // 2, 0.0, 1.0 + np.arange(n) / n).astype(np.float32)
    log["load_pos"] = log["load_pos"].copy()
    log["load_pos"][0, 2] = 0.0  # resting on the ground at t = 0
    path = base / "run.npz"
    np.savez(path, **log, final_status=np.int32(0), load_mass_kg=np.float64(0.3), cable_length=np.float64(0.5),
             dt=np.float64(0.001), controller=np.array("pd"), cable_model=np.array("hybrid"),
             metrics_json=np.array(json.dumps({"e_max_m": 0.01})))
    return base / "sweep", path


@pytest.fixture()
def server():
    srv = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    yield srv
    srv.stop()


def _at(log, t):
    i = int(np.argmin(np.abs(np.asarray(log["t"], float) - t)))
    assert abs(float(log["t"][i]) - t) < 1e-6  # (a sample's time, to float32 rounding)
    return i


def test_the_scene_shows_the_log_of_the_run_and_time_picked(saved, server):
    folder, single = saved
    runs = logfiles.load_runs(str(folder)) + logfiles.load_runs(str(single))
    assert len(runs) == N_MEMBERS + 1
    v = viewer.build_viewer(server, runs)
    last = len(runs) - 1
    run = runs[last]
    n = len(run.log["t"])
    t_slack, t_taut = float(run.log["t"][n // 4]), float(run.log["t"][3 * n // 4])

    shown = viewer.show(v, run=last, time=t_slack)
    assert shown.slack and v.nodes["cable"].colors.reshape(-1, 3).tolist() == [list(viewer.SLACK_RGB)] * 2
    i = _at(run.log, t_slack)
    np.testing.assert_allclose(v.nodes["load"].position, run.log["load_pos"][i], atol=1e-6)
    np.testing.assert_allclose(v.nodes["cable"].points[0], [run.log["quad_pos"][i], run.log["load_pos"][i]],
                               atol=1e-6)
    assert v.nodes["ground"].visible  # a hybrid cable's run has the ground

    v.gui["time"].value = t_taut  # what the slider does
    i = _at(run.log, t_taut)
    assert v.t == pytest.approx(t_taut) and not v.shown.slack
    rgb = v.nodes["cable"].colors.reshape(-1, 3)[0]
    tension = float(run.log["cable_tension"][i])
    assert rgb.tolist() == viewer.tension_rgb(tension, float(run.log["cable_tension"].max())).tolist()
    assert rgb.tolist() != list(viewer.SLACK_RGB)
    quad = np.asarray(run.log["quad_pos"][i], float)
    arms = v.nodes["arms"].points  # (3, 2, 3): body y through the centre, the tail half, the nose half
    np.testing.assert_allclose(arms[0].mean(axis=0), quad, atol=1e-6)
    np.testing.assert_allclose(arms[1, 1], quad, atol=1e-6)
    np.testing.assert_allclose(arms[2], [quad, scene.rotor_centres(quad, run.log["euler"][i])[1]], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(arms[2, 1] - quad), 0.25, rtol=1e-6)

    viewer.show(v, time=float(run.log["t"][0]))  # the load rests on the ground: marked
    assert v.shown.load_on_ground and tuple(v.nodes["load"].color) == viewer.LOAD_GROUND_RGB
    assert "on the ground" in v.gui["info"].content

    viewer.show(v, time=float(runs[0].log["t"][-2]))
    v.gui["pick"].value = v.labels[5]  # another run, at the time shown
    other = runs[5]
    assert v.run == 5 and v.gui["run"].value == 5 and other.row == 5
    i = _at(other.log, v.t)
    np.testing.assert_allclose(v.nodes["load"].position, other.log["load_pos"][i], atol=1e-6)
    assert not v.nodes["ground"].visible and not v.shown.slack  # the sweep's rigid cable, no ground
    assert "m_L = " in v.labels[5] and f"e_max_m: {float(other.metrics['e_max_m']):.4g}" in v.gui["info"].content
    v.gui["run"].value = 1
    assert v.run == 1 and v.gui["pick"].value == v.labels[1]
    assert not np.allclose(v.nodes["load"].position, other.log["load_pos"][_at(other.log, v.t)])

    v.gui["speed"].value = 2.0  # playback: 0.1 s of wall time at 2x moves 0.2 s on
    viewer.show(v, time=0.0)
    assert viewer.advance(v, 0.1) == 0.0  # paused
    viewer.set_playing(v, True)
    assert v.gui["play"].label == "Pause"
    assert viewer.advance(v, 0.1) == pytest.approx(0.2)
    np.testing.assert_allclose(v.nodes["load"].position, runs[1].log["load_pos"][_at(runs[1].log, 0.2)], atol=1e-6)


def test_the_tension_colour_map_runs_from_dark_to_yellow():
    low, mid, top = (viewer.tension_rgb(x, 10.0) for x in (0.0, 5.0, 10.0))
    assert low.tolist() == viewer.TENSION_ANCHORS[0].tolist() and top.tolist() == viewer.TENSION_ANCHORS[-1].tolist()
    assert int(low.sum()) < int(mid.sum()) < int(top.sum())  # brighter with the tension
    assert viewer.tension_rgb(20.0, 10.0).tolist() == top.tolist()


def _refused(capsys, argv, *needles):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("quadload: error:") and "\n" not in err and "Traceback" not in err, err
    for n in needles:
        assert n in err, err


def test_view_refuses_a_missing_path_a_folder_without_logs_and_a_bad_port(saved, tmp_path, capsys):
    folder, single = saved
    _refused(capsys, ["view", str(tmp_path / "nothing.npz")], "does not exist")
    _refused(capsys, ["view", str(tmp_path)], "not a sweep folder")
    (tmp_path / "manifest.json").write_text(json.dumps({"chunks_done": [], "chunks": {}, "complete": True}))
    _refused(capsys, ["view", str(tmp_path)], "no saved logs", "--save-logs")
    (tmp_path / "junk.npz").write_bytes(b"not an npz")
    _refused(capsys, ["view", str(tmp_path / "junk.npz")], "not a saved run")
    for port in ("0", "70000", "http"):
        _refused(capsys, ["view", str(single), "--port", port], "--port")


@pytest.mark.slow
def test_a_pickup_from_quadload_simulate_is_slack_then_taut(tmp_path, server):
    path = tmp_path / "pickup.npz"
    assert main(["simulate", "--cable", "hybrid", "--scenario", "pickup:rate=1,height=1", "--duration", "3",
                 "--out", str(path)]) == 0
    (run,) = logfiles.load_runs(str(path))
    assert run.ground and str(run.log["cable_model"]) == "hybrid"
    v = viewer.build_viewer(server, [run])
    tension = np.asarray(run.log["cable_tension"], float)
    slack_i, taut_i = int(np.argmax(tension <= 0)), len(tension) - 1  # slack on the ground, taut once lifted
    assert viewer.show(v, time=float(run.log["t"][slack_i])).slack
    assert v.nodes["cable"].colors.reshape(-1, 3)[0].tolist() == list(viewer.SLACK_RGB)
    assert v.shown.load_on_ground
    shown = viewer.show(v, time=float(run.log["t"][taut_i]))
    assert not shown.slack and shown.tension > 0 and not shown.load_on_ground
    np.testing.assert_allclose(v.nodes["load"].position, run.log["load_pos"][taut_i], atol=1e-6)
