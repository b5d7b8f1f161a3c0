"""Real flights as ground truth (quadload_jax.flight, `quadload flight`): a synthetic flight with a known
attachment offset, cable and drag, written in both formats, loaded back, its load path and parameters
recovered; stalls and stale rows found; the fit's gradients against central differences; the command's
refusals.  The real flights run where the shared folder ``shared/realflight`` beside the checkout exists."""

import gzip
import json
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.cli import main
from quadload_jax.flight import evaluate, identify, phases, synthetic
from quadload_jax.flight.record import FlightError, read_flight
from quadload_jax.flight.rollout import flight_params, rig_params
from quadload_jax.flight.study import START
from quadload_jax.flight.windows import build_windows

TRUE = dict(offset=(0.012, -0.006, -0.09), cable_length=3.05, drag_quadratic=0.02)
GEOMETRY = ("offset", "cable_length", "drag_quadratic", "drag_linear")
REAL = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "realflight"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A 60 s synthetic flight (1 mm noise) written in both formats: (record, gz path, simple CSV path)."""
    d = tmp_path_factory.mktemp("flight")
    record = synthetic.synthetic_flight(flight_params(**TRUE), 60.0, noise_m=0.001)
    gz, simple = d / "dataset.csv.gz", d / "flight.csv"
    synthetic.write_upstream(str(gz), record)
    synthetic.write_simple(str(simple), record)
    return record, gz, simple


@pytest.fixture(scope="module")
def problem(files):
    record = read_flight(str(files[1]))
    windows, vehicle, euler = build_windows([record], (10.0,))
    batch = evaluate.make_batch(windows, vehicle, euler)
    prob, n = identify.make_problem(windows, batch, 10.0)
    return windows, batch, prob, n


def test_both_formats_load_back_the_flight(files):
    record, gz, simple = files
    a, b = read_flight(str(gz)), read_flight(str(simple))
    for r in (a, b):
        np.testing.assert_allclose(r.vehicle_pos, record.vehicle_pos, atol=1e-12)
        np.testing.assert_allclose(r.load_pos, record.load_pos, atol=1e-12)
        np.testing.assert_allclose(r.vehicle_quat, record.vehicle_quat, atol=1e-12)
        assert r.valid.all() and r.segment.max() == 0 and r.rate == pytest.approx(30.0)
    assert a.duration() == pytest.approx(60.0)


def test_stalls_split_the_record_and_stale_rows_are_masked(files, tmp_path):
    record, _, _ = files
    table = synthetic.upstream_table(record)
    speed = np.linalg.norm(np.diff(record.load_pos, axis=0), axis=1) * 30
    gap = 600 + int(np.argmax(speed[600:1200]))  # a fast moment: 3 rows lost there
    stale = 1500
    table[stale] = table[stale - 1]  # a stale row: the previous one repeated
    table = np.delete(table, range(gap, gap + 3), axis=0)
    path = tmp_path / "stalled.csv"
    synthetic.write_upstream(str(path), record, table)
    r = read_flight(str(path))
    starts = np.where(np.diff(r.segment))[0] + 1
    assert list(starts) == [gap] and speed[gap] > 1.0
    assert list(np.where(~r.valid)[0]) == [stale - 3]
    windows, _, _ = build_windows([r], (10.0,))
    assert not np.any((windows.start_tick < gap) & (windows.start_tick + 300 >= gap))  # none crosses the stall


def test_the_true_parameters_recover_the_load_path(problem):
    windows, batch, _, _ = problem
    rig = rig_params()
    results = {}
    for name, fp in (("true", flight_params(**TRUE)), ("nominal", flight_params())):
        pos, t_min = evaluate.predict(rig, fp, batch, windows)
        results[name] = evaluate.summary(windows, evaluate.window_metrics(windows, pos))["windows"]["10"]
        assert t_min.min() > 2.0  # the cable stays taut
    null = evaluate.summary(windows, evaluate.window_metrics(windows, evaluate.null_prediction(windows)))["windows"]["10"]
    # smoothing 1 mm noise, splining the 30 Hz record and projecting the start lose a few mm
    assert results["true"]["median_rms_m"] < 0.005 and results["true"]["swing_rms_deg"] < 0.1
    assert results["nominal"]["median_rms_m"] > 20 * results["true"]["median_rms_m"]
    assert null["median_rms_m"] > 2 * results["nominal"]["median_rms_m"]
    assert results["true"]["windows"] == 21


def _adam(problem):
    windows, _, prob, n = problem
    args = (rig_params(), flight_params(**START), prob, 1, n, windows.substeps, windows.rate)
    return identify.fit(*args, names=GEOMETRY, steps=150), args


def test_the_fit_recovers_the_offset_length_and_drag(problem):
    adam, _ = _adam(problem)
    np.testing.assert_allclose(adam.params.offset, TRUE["offset"], atol=2e-3)
    assert adam.params.cable_length == pytest.approx(TRUE["cable_length"], abs=2e-3)
    assert adam.params.drag_quadratic == pytest.approx(TRUE["drag_quadratic"], abs=2e-3)
    assert adam.params.drag_linear < 2e-3 and adam.losses[-1] < 0.02 * adam.losses[0]


@pytest.mark.slow
def test_least_squares_without_gradients_finds_the_same_fit(problem):
    adam, args = _adam(problem)
    ls, res = identify.least_squares_fit(*args, names=GEOMETRY)
    np.testing.assert_allclose(ls.params.offset, TRUE["offset"], atol=2e-3)
    np.testing.assert_allclose(ls.params.offset, adam.params.offset, atol=2e-3)
    assert ls.params.cable_length == pytest.approx(float(adam.params.cable_length), abs=2e-3)
    assert ls.loss == pytest.approx(adam.loss, rel=0.2) and res.success


@pytest.mark.x64
def test_the_fit_gradient_matches_central_differences(files):
    record = files[0]
    windows, vehicle, euler = build_windows([record], (5.0,))
    windows = windows.subset(np.arange(8))
    batch = evaluate.make_batch(windows, vehicle, euler, jnp.float64)
    prob, n = identify.make_problem(windows, batch, 5.0, jnp.float64)
    start = flight_params(cable_length=3.1, drag_quadratic=0.01, drag_linear=0.02, wake=(0.2, 0.3), dtype=jnp.float64)
    theta = {k: v + 0.1 for k, v in identify.initial_theta(identify.FIT_NAMES, start, 1).items()}
    f = jax.jit(lambda th: identify.loss(th, rig_params(jnp.float64), start, prob, 1, n, windows.substeps, windows.rate))
    grad = jax.grad(f)(theta)
    eps = 1e-5
    for name, g in grad.items():
        for j in np.ndindex(np.shape(g)):
            up = dict(theta, **{name: theta[name].at[j].add(eps) if np.ndim(g) else theta[name] + eps})
            dn = dict(theta, **{name: theta[name].at[j].add(-eps) if np.ndim(g) else theta[name] - eps})
            fd = (float(f(up)) - float(f(dn))) / (2 * eps)
            assert float(np.asarray(g)[j]) == pytest.approx(fd, rel=1e-5, abs=1e-10), (name, j)


def test_the_phase_rule():
    rate = 30.0
    speed = np.r_[np.full(90, 1.0), np.full(180, 0.1), np.full(600, 1.0), np.full(120, 0.1)]
    label = phases.tick_phases(speed, rate)
    assert (label[90:270] == phases.HOLD).all() and (label[270:630] == phases.STOP).all()
    assert (label[630:870] == phases.TRANSIT).all() and (label[:90] == phases.TRANSIT).all()
    assert (label[870:] == phases.TRANSIT).all()  # 4 s slow: too short for a hold


def test_the_command_judges_fits_and_reads_its_fit_back(files, tmp_path, capsys):
    _, gz, simple = files
    assert main(["flight", "--data", str(gz), "--json"]) == 0
    nominal = json.loads(capsys.readouterr().out)
    assert set(nominal["windows"]) == {"5", "10", "30"} and set(nominal["by_phase"]) == set(phases.PHASES)
    assert set(nominal["windows"]["10"]) == set(evaluate.SUMMARY_FIELDS)
    fit = tmp_path / "fit.json"
    assert main(["flight", "--fit", str(gz), "--out", str(fit), "--steps", "60"]) == 0
    doc = json.loads(fit.read_text())
    assert doc["flights"][0].endswith("dataset.csv.gz") and set(doc["spread"]) == set(doc["parameters"])
    assert main(["flight", "--data", str(simple), "--params", str(fit), "--json", "--plot", str(tmp_path / "w.png")]) == 0
    fitted = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert fitted["model"] == "fitted"
    again = fitted["baselines"]["nominal"]["windows"]["10"]["median_rms_m"]  # the simple CSV: the same flight
    assert again == pytest.approx(nominal["windows"]["10"]["median_rms_m"], rel=1e-5)
    assert fitted["windows"]["10"]["median_rms_m"] < 0.25 * nominal["windows"]["10"]["median_rms_m"]
    assert (tmp_path / "w.png").read_bytes()[:4] == b"\x89PNG"


def _bad_files(tmp):
    (tmp / "junk.csv").write_text("hello, world\n1,2\n")
    (tmp / "short.csv").write_text("\n".join(",".join(["0"] * 24) for _ in range(5)))
    quat = "\n".join(",".join(["0", "0", "3", "0", "0", "0", "2"] + ["0"] * 17) for _ in range(40))
    (tmp / "quat.csv").write_text(quat)
    packed = gzip.compress(b"1,2,3\n" * 1000)
    (tmp / "corrupt.csv.gz").write_bytes(packed[:20] + bytes(b ^ 0x55 for b in packed[20:60]) + packed[60:])
    (tmp / "nojson.json").write_text("{not json")
    (tmp / "other.json").write_text('{"format": "something else"}')


@pytest.mark.parametrize("args,needle", [
    (["--data", "missing.csv"], "does not exist"),
    (["--data", "junk.csv"], "not a table"),
    (["--data", "short.csv"], "fewer than"),
    (["--data", "quat.csv"], "unit quaternions"),
    (["--data", "corrupt.csv.gz"], "cannot read flight file"),
    (["--data", "@gz", "--windows", "0"], "outside"),
    (["--data", "@gz", "--windows", "abc"], "not a number"),
    (["--data", "@gz", "--windows", "5,5"], "repeats"),
    (["--data", "@gz", "--windows", ""], "comma list"),
    (["--data", "@gz", "--params", "nojson.json"], "not JSON"),
    (["--data", "@gz", "--params", "other.json"], "not a quadload-flight-fit"),
    (["--data", "@gz", "--params", "missing.json"], "cannot read"),
    (["--data", "@gz", "--plot", "w.txt"], ".png"),
    (["--fit", "@gz"], "--out"),
    (["--fit", "@gz", "--out", "fit.txt"], ".json"),
    (["--data", "@gz", "--fit", "@gz"], "one of them"),
    ([], "one of them"),
])
def test_bad_input_exit_2_one_line_nothing_written(args, needle, files, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    _bad_files(tmp_path)
    before = sorted(os.listdir(tmp_path))
    args = [str(files[1]) if a == "@gz" else a for a in args]
    code = main(["flight", *args])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and needle in lines[0], err
    assert "Traceback" not in err and sorted(os.listdir(tmp_path)) == before


@pytest.mark.parametrize("change,needle", [
    (lambda p: p.pop("wake"), "missing parameter 'wake'"),
    (lambda p: p.update(cable_length=float("nan")), "not JSON"),
    (lambda p: p.update(cable_length=-3), "must lie in"),
    (lambda p: p.update(offset=[0, 0]), "list of 3"),
    (lambda p: p.update(spin=1), "unknown parameter"),
])
def test_a_bad_fit_file_is_refused(change, needle, files, tmp_path, capsys):
    from quadload_jax.flight.fitfile import params_dict

    params = params_dict(flight_params())
    change(params)
    path = tmp_path / "fit.json"
    path.write_text(json.dumps({"format": "quadload-flight-fit", "version": 1, "parameters": params}))
    code = main(["flight", "--data", str(files[1]), "--params", str(path)])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err


def test_not_a_record_raises_a_flight_error(tmp_path):
    (tmp_path / "h.csv").write_text("t,x,y\n0,1,2\n")
    with pytest.raises(FlightError, match="simple CSV has 11 columns"):
        read_flight(str(tmp_path / "h.csv"))


@pytest.mark.skipif(not REAL.is_dir(), reason="the real flights (shared/realflight beside the checkout) are absent")
def test_the_real_flights():
    from quadload_jax.flight.study import judge

    records = [read_flight(str(REAL / f"rosbag_{i}" / "dataset.csv.gz")) for i in (15, 16, 17, 18)]
    for r in records:
        assert 215 < r.duration() < 285 and r.segment.max() >= 2  # upstream: 217-282 s, stalls in each
        d = np.linalg.norm(r.load_pos - r.vehicle_pos, axis=1)
        assert 3.14 < np.percentile(d, 1) and np.percentile(d, 99) < 3.17  # taut: marker to marker ~3.155 m
    result, _ = judge(records[:1], None, (10.0,))
    nominal, null = result["windows"]["10"], result["baselines"]["null"]["windows"]["10"]
    assert 0.2 < nominal["median_rms_m"] < 0.35 and null["median_rms_m"] > 0.5
    assert result["by_phase"]["hold"]["10"]["windows"] > 10 and result["smallest_tension_n"] > 2.0
