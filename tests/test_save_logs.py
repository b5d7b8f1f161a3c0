"""``quadload sweep --save-logs``: the results are byte-identical with and without it, each chunk's log file
holds the trajectories of its rows (rows, grid values and load mass matching results.csv) decimated to the
asked interval, a resumed sweep writes the logs of the chunks it runs only, a log file that does not match
the manifest is refused with one line, and ``--animate DIR`` writes one animation per controller."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil

import numpy as np
import pytest

from quadload_jax.cli import main
from quadload_jax.simulation import logfiles
from sweep_logs_case import CHUNKS, N_MEMBERS, SWEEP, run_sweep


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """The sweep without logs and with them (the default interval, 0.05 s)."""
    base = tmp_path_factory.mktemp("save_logs")
    assert run_sweep(base / "plain") == 0
    assert run_sweep(base / "logged", "--save-logs") == 0
    return base / "plain", base / "logged"


def _rows(folder):
    with open(folder / "results.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert err.startswith("quadload: error:") and "\n" not in err and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    return err


def _copy(src, dst):
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".lock"))
    return dst


def test_results_are_byte_identical_with_and_without_logs(folders):
    plain, logged = folders
    assert (plain / "results.csv").read_bytes() == (logged / "results.csv").read_bytes()
    for cid in CHUNKS:
        assert (plain / "chunks" / f"{cid}.csv").read_bytes() == (logged / "chunks" / f"{cid}.csv").read_bytes()
    assert not (plain / "logs").exists()
    assert sorted(os.listdir(logged / "logs")) == [f"{c}.npz" for c in CHUNKS]


def test_each_log_holds_the_trajectories_of_its_rows(folders):
    _, logged = folders
    rows = _rows(logged)
    seen = []
    for cid in CHUNKS:
        with np.load(logged / "logs" / f"{cid}.npz", allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        names = [str(n) for n in d["grid_names"]]
        for i, r in enumerate(d["row"]):
            row = rows[int(r)]
            assert row["controller"] == str(d["controller"]) == "pd"
            assert int(row["member_id"]) == int(d["member_id"][i])
            for j, name in enumerate(names):
                assert float(row[name]) == pytest.approx(d["grid_values"][i, j], rel=1e-12)
            # the trajectory is that member's: its logged load mass is the row's
            np.testing.assert_allclose(d["load_mass"][i], float(row["load_mass_kg"]), rtol=1e-6)
            # and it flew: its horizontal tracking error stays within the row's largest (online, every step)
            err = np.linalg.norm(d["quad_pos"][i, :, :2] - d["ref_pos"][i, :, :2], axis=-1)
            assert 0.0 < err.max() <= float(row["e_max_m"]) * (1 + 1e-5) + 1e-7
            seen.append(int(r))
    assert sorted(seen) == list(range(N_MEMBERS))
    runs = logfiles.folder_runs(str(logged))
    assert [r.row for r in runs] == list(range(N_MEMBERS))
    assert [r.values["load_mass_kg"] for r in runs] == [float(r["load_mass_kg"]) for r in rows]
    assert runs[3].metrics["e_max_m"] == rows[3]["e_max_m"]


def test_the_saved_samples_are_every_nth_of_the_sweeps_log(folders, tmp_path, capsys):
    """0.05 s keeps every 5th of the 0.01 s log: the same samples as an undecimated save (--log-interval
    0.01, the same program), bit for bit."""
    _, logged = folders
    assert run_sweep(tmp_path / "full", "--save-logs", "--log-interval", "0.01") == 0
    for cid in CHUNKS:
        with np.load(logged / "logs" / f"{cid}.npz") as z, np.load(tmp_path / "full" / "logs" / f"{cid}.npz") as f:
            assert float(z["log_interval"]) == pytest.approx(0.05) and float(f["log_interval"]) == pytest.approx(0.01)
            np.testing.assert_allclose(np.diff(z["t"], axis=1), 0.05, atol=1e-6)
            assert z["t"].shape[1] == 20 and f["t"].shape[1] == 100  # 1 s: 0 .. 0.95 s, 0 .. 0.99 s
            for k in ("t", "quad_pos", "euler", "load_pos", "cable_tension", "ref_pos", "status"):
                np.testing.assert_array_equal(z[k], f[k][:, ::5])
    assert (tmp_path / "full" / "results.csv").read_bytes() == (logged / "results.csv").read_bytes()
    capsys.readouterr()
    assert run_sweep(tmp_path / "bad", "--save-logs", "--log-interval", "0.015") == 2
    _one_line_error(capsys, "--log-interval", "multiple")
    assert run_sweep(tmp_path / "bad", "--log-interval", "0.05") == 2
    _one_line_error(capsys, "--log-interval needs --save-logs")
    assert run_sweep(tmp_path / "bad", "--save-logs", "--runner", "ray") == 2
    _one_line_error(capsys, "local runner")
    assert not (tmp_path / "bad").exists()


def test_decimation_joins_the_per_interval_series():
    log = {"t": np.arange(7.0)[None], "cable_tension_peak": np.array([[1.0, 5.0, 2.0, 0.0, 3.0, 1.0, 9.0]]),
           "cable_impulse": np.array([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]]), "wind": None}
    out = logfiles.decimate(log, 3)
    assert out["t"].tolist() == [[0.0, 3.0, 6.0]]
    assert out["cable_tension_peak"].tolist() == [[5.0, 3.0, 9.0]]  # the largest of each joined interval
    assert out["cable_impulse"].tolist() == [[6.0, 15.0, 7.0]]  # their impulses summed
    assert "wind" not in out
    with pytest.raises(ValueError, match="multiple"):
        logfiles.decimation(0.025, 0.01)
    assert logfiles.decimation(0.05, 0.01) == 5


def _unfinish(folder, cid):
    """``folder`` as if the sweep had been killed before chunk ``cid`` was written."""
    path = folder / "manifest.json"
    m = json.loads(path.read_text())
    m["chunks_done"].remove(cid)
    m["chunks"].pop(cid)
    m["complete"] = False
    path.write_text(json.dumps(m))
    (folder / "chunks" / f"{cid}.csv").unlink()
    if (folder / "logs" / f"{cid}.npz").exists():
        (folder / "logs" / f"{cid}.npz").unlink()


def test_a_resumed_sweep_writes_the_logs_of_the_chunks_it_runs(folders, tmp_path, capsys):
    plain, logged = folders
    case = _copy(logged, tmp_path / "case")
    original = (logged / "logs" / "pd-000002.npz").read_bytes()
    _unfinish(case, "pd-000002")
    before = {c: os.stat(case / "logs" / f"{c}.npz") for c in CHUNKS if c != "pd-000002"}
    capsys.readouterr()
    assert run_sweep(case, "--resume") == 2  # the folder saves logs: not resumed without
    _one_line_error(capsys, "started with --save-logs")
    assert run_sweep(case, "--resume", "--save-logs", "--log-interval", "0.01") == 2
    _one_line_error(capsys, "other intervals")
    assert run_sweep(case, "--resume", "--save-logs") == 0
    for c, st in before.items():  # the finished chunks' logs untouched
        now = os.stat(case / "logs" / f"{c}.npz")
        assert (now.st_ino, now.st_mtime_ns) == (st.st_ino, st.st_mtime_ns)
    assert (case / "logs" / "pd-000002.npz").read_bytes() == original
    assert (case / "results.csv").read_bytes() == (logged / "results.csv").read_bytes()
    # a folder started without logs is not resumed with them (its finished chunks have none)
    bare = _copy(plain, tmp_path / "bare")
    _unfinish(bare, "pd-000001")
    capsys.readouterr()
    assert run_sweep(bare, "--resume", "--save-logs") == 2
    _one_line_error(capsys, "started without --save-logs", "--restart")
    assert not (bare / "logs").exists()


def _tamper(folder, how):
    path = folder / "logs" / "pd-000001.npz"
    data = bytearray(path.read_bytes())
    if how == "edited":
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    elif how == "foreign":  # another chunk's (valid) log file in its place
        shutil.copy(folder / "logs" / "pd-000003.npz", path)
    else:  # a pickled object, listed with its own SHA-256: refused without unpickling it
        with open(path, "wb") as fh:
            np.savez(fh, t=np.array([object()], dtype=object))
        m = json.loads((folder / "manifest.json").read_text())
        raw = path.read_bytes()
        m["chunks"]["pd-000001"]["log"].update(sha256=hashlib.sha256(raw).hexdigest(), bytes=len(raw))
        (folder / "manifest.json").write_text(json.dumps(m))
    return path


@pytest.mark.parametrize("how", ["edited", "foreign", "pickled"])
def test_a_log_file_that_does_not_match_is_refused_with_one_line(folders, tmp_path, capsys, how):
    _, logged = folders
    case = _copy(logged, tmp_path / how)
    _tamper(case, how)
    with pytest.raises(logfiles.LogFileError, match="pd-000001.npz") as e:
        logfiles.folder_runs(str(case))
    assert "\n" not in str(e.value)
    assert ("not a log file" in str(e.value)) == (how == "pickled")
    capsys.readouterr()
    assert main(["view", str(case)]) == 2
    _one_line_error(capsys, "pd-000001.npz")
    if how != "pickled":  # the sweep checks the bytes against the manifest when it resumes
        _unfinish(case, "pd-000003")
        assert run_sweep(case, "--resume", "--save-logs") == 2
        _one_line_error(capsys, "chunk pd-000001", "SHA-256")


def test_animate_writes_one_animation_per_controller(folders, tmp_path, capsys):
    pytest.importorskip("imageio_ffmpeg")
    import imageio_ffmpeg

    anim = tmp_path / "sweep" / "anim"  # (in --out, which the sweep creates)
    capsys.readouterr()
    assert run_sweep(tmp_path / "sweep", "--animate", anim, "--fps", "10", "--size", "320x240") == 0
    out = capsys.readouterr().out
    assert sorted(os.listdir(anim)) == ["pd.mp4"]
    assert (tmp_path / "sweep" / "logs").is_dir()  # --animate keeps the logs
    t = logfiles.folder_runs(str(tmp_path / "sweep"))[0].log["t"].astype(float)
    frames = int(np.floor((t[-1] - t[0]) * 10 + 1e-9)) + 1  # 10 frames per flight second, both ends
    assert f"({frames} frames, {N_MEMBERS} runs)" in out
    assert imageio_ffmpeg.count_frames_and_secs(str(anim / "pd.mp4"))[0] == frames
    assert run_sweep(tmp_path / "x", "--fps", "10") == 2
    _one_line_error(capsys, "--fps needs --animate")
    assert run_sweep(tmp_path / "x", "--animate", anim, "--size", "321x240") == 2
    _one_line_error(capsys, "--size", "even")
    assert run_sweep(tmp_path / "x", "--animate", anim, "--animate-layout", "mosaic") == 2
    _one_line_error(capsys, "--animate-layout")
    assert run_sweep(tmp_path / "x", "--animate", tmp_path / "no" / "such" / "dir") == 2
    _one_line_error(capsys, "cannot create output directory")
    assert not (tmp_path / "x").exists()


def test_the_chunk_sizing_counts_the_kept_log():
    from quadload_jax.commands.sweep import add_arguments, spec_from_args
    from quadload_jax.commands.common import Parser
    from quadload_jax.sweep.runner import ChunkRunner
    from quadload_jax.sweep.sizing import log_bytes

    p = Parser()
    add_arguments(p)
    spec = spec_from_args(p.parse_args(["--controllers", "pd", "--masses", "0.1:0.4:4096", "--out", "unused"]))
    budget = 200e6  # bytes per device
    bare = ChunkRunner(spec, "pd", memory_budget=budget)
    kept = ChunkRunner(spec, "pd", memory_budget=budget, save_every=5)
    n_log = kept.config.n_steps() // kept.config.log_every  # 75 s at 0.01 s
    assert kept.estimate_member_bytes() - bare.estimate_member_bytes() == log_bytes(n_log, np.float32)
    assert log_bytes(n_log, np.float32) == 2 * n_log * logfiles.FLOATS_PER_SAMPLE * 4
    per_dev = kept.batch_shape // kept.n_dev
    assert per_dev * kept.estimate_member_bytes() <= budget < bare.batch_shape // bare.n_dev * kept.estimate_member_bytes()


def test_more_than_sixteen_runs_are_thinned_to_evenly_spaced_rows():
    from quadload_jax.commands.sweep_logs import MAX_ANIMATED_RUNS, pick_rows

    assert pick_rows(11) == list(range(11))  # the paper's masses: all of them
    rows = pick_rows(100)
    assert len(rows) == MAX_ANIMATED_RUNS == 16 and rows[0] == 0 and rows[-1] == 99
    gaps = np.diff(rows)
    assert gaps.min() >= 6 and gaps.max() <= 7  # 99 / 15 = 6.6 rows apart


@pytest.mark.slow
def test_animate_two_controllers_in_small_multiples(tmp_path, capsys):
    import imageio_ffmpeg

    anim = tmp_path / "anim"
    code = main(["sweep", "--controllers", "pd,smc", "--masses", "0.1:0.4:20", "--duration", "1", "--no-progress",
                 "--out", str(tmp_path / "s"), "--animate", str(anim), "--animate-layout", "grid", "--fps", "5",
                 "--size", "640x480"])
    assert code == 0
    out = capsys.readouterr().out
    assert sorted(os.listdir(anim)) == ["pd.mp4", "smc.mp4"]
    assert out.count("frames, 16 runs)") == 2  # 20 rows each, 16 drawn
    for name in ("pd", "smc"):
        assert imageio_ffmpeg.count_frames_and_secs(str(anim / f"{name}.mp4"))[0] == 5  # 0 .. 0.95 s at 5 fps
