"""Flight animations (quadload_jax.viz): the files written open with imageio, hold one frame per 1/fps s of
flight at exactly the size asked for, the vehicle is drawn where its position and ZYX Euler angles put it,
a slack cable is drawn in the slack style, the phases follow the reference and the load, and the command
line refuses bad animation options in one line with nothing written."""

from __future__ import annotations

import math

import imageio.v3 as iio
import numpy as np
import pytest

from quadload_jax.cli import main
from quadload_jax.viz import animate_run, animate_runs, scene
from quadload_jax.viz.animate import as_arrays, check_options, parse_size
from quadload_jax.viz.canvas import SLACK_COLOR, SLACK_STYLE, FlightAnimation

DT = 0.01


def synthetic_log(duration=2.0, slack=(0.8, 1.2), drift=(0.3, 0.0, 0.0)):
    """A hybrid-cable run logged at 100 Hz: the vehicle drifts along ``drift`` m/s at 1.5 m, yawing and
    tilting, the load swings 1 m below, the tension is 0 (slack) for t in ``slack`` s."""
    t = np.arange(int(round(duration / DT))) * DT
    v = np.asarray(drift, float)
    quad = np.array([0.0, 0.0, 1.5]) + t[:, None] * v
    swing = 0.2 * np.sin(2.0 * np.pi * t / 1.5)
    load = quad + np.stack([np.sin(swing), np.zeros_like(t), -np.cos(swing)], axis=-1)
    euler = np.stack([0.1 * np.sin(t), -0.2 * np.sin(t), 0.5 * t], axis=-1)
    tension = 3.0 + np.sin(3.0 * t)
    tension[(t >= slack[0]) & (t < slack[1])] = 0.0
    return {"t": t, "quad_pos": quad, "euler": euler, "load_pos": load, "ref_pos": quad,
            "ref_vel": np.tile(v, (len(t), 1)), "ref_acc": np.zeros((len(t), 3)), "cable_tension": tension,
            "cable_model": np.array("hybrid")}


def count_frames(path) -> tuple:
    """(frames, (height, width)) of a written animation, read back frame by frame."""
    shapes = [frame.shape[:2] for frame in iio.imiter(path)]
    assert len(set(shapes)) == 1
    return len(shapes), shapes[0]


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_file_has_one_frame_per_period_of_the_stated_size(tmp_path, suffix):
    path = tmp_path / f"a{suffix}"
    n = animate_run(synthetic_log(), path, fps=10, size=(160, 120))
    frames, shape = count_frames(path)
    assert frames == n and abs(n - 2.0 * 10) <= 1
    assert shape == (120, 160)
    if suffix == ".gif":
        props = iio.improps(path)
        assert props.shape == (n, 120, 160, 3)
        assert iio.immeta(path, index=1)["duration"] == pytest.approx(100.0)


def test_odd_size_gif_time_lapse_and_grid(tmp_path):
    """An odd size is kept exactly in a GIF; speed=2 halves the frames; a grid has one 3-D axes per run."""
    path = tmp_path / "g.gif"
    logs = [synthetic_log(), synthetic_log(drift=(0.0, 0.3, 0.0)), synthetic_log(duration=1.0)]
    n = animate_runs(logs, path, fps=10, size=(161, 121), layout="grid", speed=2.0, labels=["a", "b", "c"])
    assert abs(n - 10) <= 1
    assert count_frames(path) == (n, (121, 161))
    anim = FlightAnimation([as_arrays(lg) for lg in logs], fps=10, size=(161, 121), layout="grid")
    assert len(anim.axes) == 3
    assert anim.times[-1] == pytest.approx(1.9)  # the shorter run holds its last sample
    assert np.allclose(anim.frames[2].quad_pos[-1], logs[2]["quad_pos"][-1])


def test_frame_times_and_interpolation():
    times = scene.frame_times(0.0, 75.0, 20.0)
    assert len(times) == 1501 and times[1] == pytest.approx(0.05)
    log = synthetic_log()
    fr = scene.scene_frames(log, [0.005, 1.0])
    assert np.allclose(fr.quad_pos[0], [0.0015, 0.0, 1.5])  # halfway between the first two samples
    assert fr.index[1] == 100


def hand_rotation(phi, theta, psi):
    rx = np.array([[1, 0, 0], [0, math.cos(phi), -math.sin(phi)], [0, math.sin(phi), math.cos(phi)]])
    ry = np.array([[math.cos(theta), 0, math.sin(theta)], [0, 1, 0], [-math.sin(theta), 0, math.cos(theta)]])
    rz = np.array([[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0], [0, 0, 1]])
    return rz @ ry @ rx


def test_vehicle_geometry_against_a_hand_computed_rotation():
    from quadload_jax.model import dynamics

    rng = np.random.default_rng(3)
    pos = np.array([0.4, -1.0, 2.0])
    for _ in range(5):
        euler = rng.uniform(-1.0, 1.0, 3)
        tips = scene.rotor_centres(pos, euler, arm_length=0.3)
        body = 0.3 * np.array([[0, -1, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0]], float)  # rotors 1..4
        assert np.allclose(tips, pos + body @ hand_rotation(*euler).T, atol=1e-12)
        assert np.allclose(np.linalg.norm(tips - pos, axis=1), 0.3)
        model = np.array(dynamics.rotation(dynamics.euler_trig(*euler)), float)  # the plant's convention
        assert np.allclose(scene.rotation_matrices(euler), model, atol=1e-5)
    # a yaw of 90 deg turns the nose (rotor 2, body +x) to world +y; a roll of 90 deg tips body +y to +z
    assert np.allclose(scene.rotor_centres(pos, [0, 0, math.pi / 2], 1.0)[1], pos + [0, 1, 0], atol=1e-12)
    assert np.allclose(scene.rotor_centres(pos, [math.pi / 2, 0, 0], 1.0)[2], pos + [0, 0, 1], atol=1e-12)
    disc = scene.rotor_discs(pos, [0.2, -0.1, 0.4], 0.3, radius=0.1)
    centres = scene.rotor_centres(pos, [0.2, -0.1, 0.4], 0.3)
    assert np.allclose(np.linalg.norm(disc - centres[:, None, :], axis=-1), 0.1)
    normal = hand_rotation(0.2, -0.1, 0.4)[:, 2]  # each disc lies in the rotor plane (normal: thrust axis)
    assert np.allclose((disc - centres[:, None, :]) @ normal, 0.0, atol=1e-12)


def test_swing_angle():
    assert scene.swing_angle_deg([0, 0, 1], [0, 0, 0]) == pytest.approx(0.0)
    assert scene.swing_angle_deg([0, 0, 1], [1, 1, 1 - math.sqrt(2)]) == pytest.approx(45.0)


def test_slack_frames_are_drawn_in_the_slack_style():
    log = as_arrays(synthetic_log())
    anim = FlightAnimation([log], fps=10, size=(160, 120))
    cable = anim.runs[0].cable
    anim.frame(10)  # t = 1.0 s: slack
    assert cable.get_linestyle() == SLACK_STYLE and cable.get_color() == SLACK_COLOR
    slack_img = anim.frame(10)
    taut_img = anim.frame(5)  # t = 0.5 s: taut, coloured by the tension
    assert cable.get_linestyle() == "-"
    assert np.allclose(cable.get_color(), anim.cmap(anim.norm(log["cable_tension"][50])))
    assert not np.array_equal(slack_img, taut_img)
    rigid = dict(log, cable_model=np.array("rigid"))  # a rigid cable never goes slack
    assert not scene.slack_mask(rigid).any() and scene.slack_mask(log).sum() == 40


def test_phases_of_the_square_and_of_a_pickup():
    t = np.arange(0.0, 75.0, 0.05)
    ref = np.zeros((len(t), 3)) + [0.0, 0.0, 1.5]
    vel = np.zeros_like(ref)
    for k, d in enumerate(([1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0])):  # constant-speed edges of 15 s
        on = (t > 15 * k) & (t < 15 * (k + 1))
        vel[on] = d
    ref = ref + np.cumsum(vel, axis=0) * 0.05 / 15.0
    log = {"t": t, "ref_pos": ref, "ref_vel": vel / 15.0, "quad_pos": ref, "load_pos": ref - [0, 0, 1],
           "euler": np.zeros_like(ref)}
    labels = scene.phase_labels(log)
    assert labels[int(7.0 / 0.05)].startswith("edge 1/4 (+x)") and labels[int(20.0 / 0.05)].startswith("edge 2/4 (+y)")
    assert labels[int(40.0 / 0.05)].startswith("edge 3/4 (-x)") and labels[int(50.0 / 0.05)].startswith("edge 4/4 (-y)")
    assert labels[-1] == "hover"
    # a pickup: resting, pulled on the ground while climbing, airborne and carried, then slack in the air
    z_load = np.array([0.0, 0.0, 0.3, 0.5, 0.5])
    tension = np.array([0.0, 4.0, 3.0, 3.0, 0.0])
    climb = np.array([0.0, 0.5, 0.5, 0.0, 0.0])
    pick = {"t": np.arange(5.0), "ref_pos": np.zeros((5, 3)), "ref_vel": np.stack([0 * climb, 0 * climb, climb], -1),
            "load_pos": np.stack([0 * z_load, 0 * z_load, z_load], -1), "quad_pos": np.zeros((5, 3)),
            "euler": np.zeros((5, 3)), "cable_tension": tension, "cable_model": np.array("hybrid")}
    assert scene.load_states(pick) == ["on the ground", "lifting", "lifting", "carried", "slack"]
    assert scene.has_ground(pick) and not scene.has_ground(log)


@pytest.mark.parametrize("call", [
    lambda p: check_options(p / "a.png", 20, (800, 600)),
    lambda p: check_options(p / "a.gif", 0, (800, 600)),
    lambda p: check_options(p / "a.gif", 121, (800, 600)),
    lambda p: check_options(p / "a.mp4", 20, (801, 600)),
    lambda p: check_options(p / "a.gif", 20, (8, 600)),
    lambda p: animate_runs([synthetic_log()], p / "a.gif", layout="stack"),
    lambda p: animate_runs([{"t": np.zeros(3)}], p / "a.gif"),
    lambda p: parse_size("800x"),
])
def test_bad_options_are_refused(tmp_path, call):
    with pytest.raises(ValueError):
        call(tmp_path)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args", [
    ["--animate", "{tmp}/a.png"],
    ["--animate", "{tmp}/a.gif", "--fps", "0"],
    ["--animate", "{tmp}/a.gif", "--size", "800x"],
    ["--animate", "{tmp}/a.mp4", "--size", "801x600"],
    ["--fps", "10"],
])
def test_cli_refuses_bad_animation_options(tmp_path, capsys, args):
    code = main(["simulate", "--duration", "1", *[a.format(tmp=tmp_path) for a in args]])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "error" in err
    assert list(tmp_path.iterdir()) == []


def test_cli_animates_a_real_rollout(tmp_path, capsys):
    path = tmp_path / "a.gif"
    assert main(["simulate", "--duration", "2", "--animate", str(path), "--fps", "10", "--size", "160x120"]) == 0
    frames, shape = count_frames(path)
    assert abs(frames - 20) <= 1 and shape == (120, 160)
