"""Fault injection on sweep folders: two runs into one folder (the lock), chunks that were truncated, emptied,
edited, relabelled, duplicated or replaced by binary data, a damaged manifest, a scenario sweep's damaged
chunks, spec file and changed chunk size, a folder holding the user's own results, a full disk, and a Ray
driver that is killed or whose tasks fail.  Every refusal is one line on stderr and exit code 2; a folder
that was refused is left as it was, and one that stopped on a full disk resumes byte for byte.

Each compiled sweep is built once (a module fixture) and copied per case."""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from quadload_jax import io as qio
from quadload_jax.cli import main as cli_main
from quadload_jax.sweep import scenarios as sweep_scenarios
from quadload_jax.sweep import store

# 8 members of 1 s in chunks of 2 (of 4 on a 4-device host): at least 2 chunks whatever the device count
PLAIN = ["--controllers", "pd", "--masses", "0.1:0.4:8", "--duration", "1", "--chunk-size", "2", "--no-progress"]
# a pickup of 2 masses in chunks of 1 member
SCENARIO = ["--scenario", "pickup:height=0.5", "--cable", "hybrid", "--controllers", "pd", "--masses", "0.1,0.3",
            "--climb-rates", "0.5", "--no-progress"]


LOCK = ".lock"  # OUT/.lock: flock'ed by the run that writes OUT, its pid inside


def run(capsys, *argv):
    """``quadload ARGV`` in this process: (exit code, stdout, the non-empty lines of stderr)."""
    code = cli_main(list(argv))
    out, err = capsys.readouterr()
    return code, out, [line for line in err.splitlines() if line.strip()]


def _env():
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    return env


def _copy(src, tmp_path, name="case"):
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def _snapshot(folder):
    """Every file of a folder (the lock file aside) and its bytes."""
    out = {}
    for root, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(root, f)
            if f != LOCK:
                out[os.path.relpath(p, folder)] = open(p, "rb").read()
    return out


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """A finished plain sweep (PLAIN), built once."""
    out = tmp_path_factory.mktemp("plain") / "out"
    assert cli_main(["sweep", *PLAIN, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    """A finished scenario sweep (SCENARIO, chunks of 1), built once."""
    out = tmp_path_factory.mktemp("scenario") / "out"
    assert cli_main(["sweep", *SCENARIO, "--chunk-size", "1", "--out", str(out)]) == 0
    return out


# ---------------------------------------------------------------------------------------------------------
# One sweep per folder.

_PAUSED = textwrap.dedent("""
    import sys, time
    from quadload_jax.cli import standalone_main
    from quadload_jax.sweep import store

    orig = store.record_chunk

    def record(*args, **kw):
        orig(*args, **kw)
        print("PAUSED", flush=True)  # one chunk written: wait here, holding the folder
        time.sleep(300)

    store.record_chunk = record
    sys.exit(standalone_main("sweep", sys.argv[1:]))
""")


def test_a_second_sweep_into_a_folder_in_use_is_refused_and_the_lock_ends_with_its_holder(tmp_path, capsys):
    out = tmp_path / "shared"
    first = subprocess.Popen([sys.executable, "-c", _PAUSED, *PLAIN, "--cpu-devices", "1", "--out", str(out)],
                             env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in first.stdout:
            if "PAUSED" in line:
                break
        assert first.poll() is None, first.stderr.read()
        before = _snapshot(out)
        # other settings (discarding the running sweep), and the same sweep resumed beside it: refused, naming
        # the folder and the pid
        for argv in ([*PLAIN[:3], "0.5", *PLAIN[4:], "--restart", "--out", str(out)],
                     [*PLAIN, "--resume", "--out", str(out)]):
            code, _, err = run(capsys, "sweep", *argv)
            assert code == 2 and len(err) == 1, err
            assert str(out) in err[0] and f"pid {first.pid}" in err[0], err
        assert _snapshot(out) == before
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(30)
    # the operating system released the lock with the killed process: the sweep resumes
    code, _, err = run(capsys, "sweep", *PLAIN, "--resume", "--out", str(out))
    assert code == 0, err
    man = json.loads((out / "manifest.json").read_text())
    assert man["complete"] and len(man["chunks"]) == len(man["chunks_done"]) >= 2
    assert [int(r.split(",")[1]) for r in (out / "results.csv").read_text().splitlines()[1:]] == list(range(8))


def test_a_scenario_sweep_into_a_folder_in_use_is_refused(tmp_path, capsys):
    out = tmp_path / "held"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent("""
        import fcntl, os, sys, time
        fd = os.open(os.path.join(sys.argv[1], ".lock"), os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, str(os.getpid()).encode())
        print("HELD", flush=True)
        time.sleep(300)
    """), str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert "HELD" in holder.stdout.readline()
        code, _, err = run(capsys, "sweep", *SCENARIO, "--out", str(out))
        assert code == 2 and len(err) == 1 and str(out) in err[0] and f"pid {holder.pid}" in err[0], err
        assert sorted(os.listdir(out)) == [LOCK]
    finally:
        holder.kill()
        holder.wait(30)


# ---------------------------------------------------------------------------------------------------------
# Plain sweeps: every chunk is checked against the manifest.


def _edit_value(text):
    """Change the last digit of the first row's e_max_m (still a number of the same form)."""
    lines = text.splitlines(keepends=True)
    col = lines[0].strip().split(",").index("e_max_m")
    cells = lines[1].split(",")
    cells[col] = cells[col][:-1] + ("1" if cells[col][-1] != "1" else "2")
    lines[1] = ",".join(cells)
    return "".join(lines)


def _relabel(text):
    """Swap the member ids of the first two rows (the chunk still holds its members once each)."""
    lines = text.splitlines(keepends=True)
    a, b = lines[1].split(",", 2), lines[2].split(",", 2)
    a[1], b[1] = b[1], a[1]
    lines[1], lines[2] = ",".join(a), ",".join(b)
    return "".join(lines)


CORRUPTIONS = {
    "truncated": ("pd-000001", lambda d, c0: d[: len(d) // 2]),
    "emptied": ("pd-000001", lambda d, c0: b""),
    "edited value": ("pd-000001", lambda d, c0: _edit_value(d.decode()).encode()),
    "relabelled rows": ("pd-000000", lambda d, c0: _relabel(d.decode()).encode()),
    "duplicated": ("pd-000001", lambda d, c0: c0),
    "binary": ("pd-000001", lambda d, c0: bytes(range(256)) * 4),
}


@pytest.mark.parametrize("case", sorted(CORRUPTIONS))
def test_a_chunk_that_does_not_match_the_manifest_is_named_with_the_remedy(plain, tmp_path, capsys, case):
    out = _copy(plain, tmp_path)
    cid, corrupt = CORRUPTIONS[case]
    path = out / "chunks" / f"{cid}.csv"
    path.write_bytes(corrupt(path.read_bytes(), (out / "chunks" / "pd-000000.csv").read_bytes()))
    before = _snapshot(out)
    code, _, err = run(capsys, "sweep", *PLAIN, "--resume", "--out", str(out))
    assert code == 2 and len(err) == 1, err
    assert cid in err[0] and "--restart" in err[0], err
    assert _snapshot(out) == before  # nothing written, results.csv as it was


def test_a_chunk_changed_while_the_sweep_runs_is_caught_before_results_csv(plain, tmp_path, capsys, monkeypatch):
    out = _copy(plain, tmp_path)
    man = json.loads((out / "manifest.json").read_text())
    man["chunks_done"], man["complete"] = ["pd-000000"], False
    (out / "manifest.json").write_text(json.dumps(man))
    for name in ("results.csv", "results.json"):
        os.unlink(out / name)
    orig = store.record_chunk
    edited = []

    def record(out_dir, manifest, res, cols, **kw):
        orig(out_dir, manifest, res, cols, **kw)
        if not edited:  # chunk 0 passed the resume's check; now it changes on disk
            p = os.path.join(out_dir, "chunks", "pd-000000.csv")
            with open(p, "rb") as fh:
                data = fh.read()
            with open(p, "wb") as fh:
                fh.write(_edit_value(data.decode()).encode())
            edited.append(p)

    monkeypatch.setattr(store, "record_chunk", record)
    code, _, err = run(capsys, "sweep", *PLAIN, "--resume", "--out", str(out))
    assert code == 2 and "pd-000000" in err[-1] and "--restart" in err[-1], err
    assert not (out / "results.csv").exists()


def test_a_manifest_without_chunks_done_is_one_line_and_restart_recovers(plain, tmp_path, capsys):
    out = _copy(plain, tmp_path)
    man = json.loads((out / "manifest.json").read_text())
    del man["chunks_done"]
    (out / "manifest.json").write_text(json.dumps(man))
    for extra in (["--resume"], []):
        code, _, err = run(capsys, "sweep", *PLAIN, *extra, "--out", str(out))
        assert code == 2 and len(err) == 1 and "chunks_done" in err[0] and "--restart" in err[0], err
    code, _, err = run(capsys, "sweep", *PLAIN, "--restart", "--out", str(out))
    assert code == 0, err
    assert (out / "results.csv").read_bytes() == (plain / "results.csv").read_bytes()


def test_a_manifest_that_is_not_json_is_one_line(plain, tmp_path, capsys):
    out = _copy(plain, tmp_path)
    (out / "manifest.json").write_bytes(b"\xff\xfe{")
    code, _, err = run(capsys, "sweep", *PLAIN, "--resume", "--out", str(out))
    assert code == 2 and len(err) == 1 and "manifest" in err[0] and "--restart" in err[0], err


def test_a_manifest_listing_a_path_outside_chunks_removes_nothing(plain, tmp_path, capsys):
    out = _copy(plain, tmp_path)
    victim = tmp_path / "victim.csv"
    victim.write_text("mine\n")
    man = json.loads((out / "manifest.json").read_text())
    man["chunks_done"].append("../../victim")
    (out / "manifest.json").write_text(json.dumps(man))
    code, _, err = run(capsys, "sweep", *PLAIN, "--resume", "--out", str(out))
    assert code == 2 and len(err) == 1 and "--restart" in err[0], err
    assert run(capsys, "sweep", *PLAIN, "--restart", "--out", str(out))[0] == 0
    assert victim.read_text() == "mine\n"


# ---------------------------------------------------------------------------------------------------------
# The user's own files.


@pytest.mark.parametrize("kind", ["plain", "scenario"])
def test_a_folder_holding_the_users_results_is_refused_and_left_untouched(tmp_path, capsys, kind):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "results.csv").write_text("my,own\n1,2\n")
    (out / "results.json").write_text("[1]\n")
    before = _snapshot(out)
    argv = PLAIN if kind == "plain" else SCENARIO
    for extra in ([], ["--restart"], ["--resume"]):
        code, _, err = run(capsys, "sweep", *argv, *extra, "--out", str(out))
        assert code == 2 and len(err) == 1 and "results.csv" in err[0], err
        assert _snapshot(out) == before and sorted(os.listdir(out)) == ["results.csv", "results.json"]


def test_a_restart_removes_only_what_the_manifest_lists(scenario, tmp_path, capsys):
    out = _copy(scenario, tmp_path)
    (out / "chunks" / "notes.txt").write_text("mine")
    (out / "figure.png").write_bytes(b"png")
    code, _, err = run(capsys, "sweep", *SCENARIO, "--chunk-size", "1", "--restart", "--out", str(out))
    assert code == 0, err
    assert (out / "chunks" / "notes.txt").read_text() == "mine" and (out / "figure.png").exists()
    assert (out / "results.csv").read_bytes() == (scenario / "results.csv").read_bytes()


# ---------------------------------------------------------------------------------------------------------
# A full disk: one line, the folder consistent, and it resumes byte for byte.


def _enospc_on(monkeypatch, target, nth=1):
    """Make the ``nth`` atomic write of the file named ``target`` fail with ENOSPC half-way (through the real
    atomic_write, so its temporary file is cleaned up as on a real full disk)."""
    real = qio.atomic_write
    seen = []

    def write(path, data):
        if os.path.basename(os.fspath(path)) != target:
            return real(path, data)
        seen.append(path)
        if len(seen) != nth:
            return real(path, data)

        def partial(fh):
            fh.write(b"controller,member")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        return real(path, partial)

    monkeypatch.setattr(store, "atomic_write", write)


# the first chunk after the first; the results; the manifest listing the second chunk (the chunk is on disk)
@pytest.mark.parametrize("target,nth", [("pd-000001.csv", 1), ("results.csv", 1), ("manifest.json", 4)])
def test_a_full_disk_is_one_line_and_the_folder_resumes_byte_identical(plain, tmp_path, capsys, monkeypatch,
                                                                       target, nth):
    out = tmp_path / "full"
    with monkeypatch.context() as m:
        _enospc_on(m, target, nth)
        code, _, err = run(capsys, "sweep", *PLAIN, "--out", str(out))
    assert code == 2 and len(err) == 1 and "No space left on device" in err[0] and "--resume" in err[0], err
    assert not [f for d in (out, out / "chunks") for f in os.listdir(d) if f.startswith(qio.TMP_PREFIX)]
    assert not (out / "results.csv").exists()
    code, _, err = run(capsys, "sweep", *PLAIN, "--resume", "--out", str(out))
    assert code == 0, err
    for name in ("results.csv", "results.json"):
        assert (out / name).read_bytes() == (plain / name).read_bytes()


def test_a_chunk_that_keeps_failing_is_one_line(tmp_path, capsys, monkeypatch):
    from quadload_jax.sweep import runner

    def rows(self, start, stop, index=0):
        raise RuntimeError("XLA said no\n  at line 1\n  at line 2")

    monkeypatch.setattr(runner.ChunkRunner, "rows", rows)
    code, _, err = run(capsys, "sweep", *PLAIN, "--max-retries", "0", "--out", str(tmp_path / "out"))
    assert code == 2 and len(err) == 1, err
    assert "pd-000000" in err[0] and "RuntimeError: XLA said no" in err[0] and "--resume" in err[0], err


# ---------------------------------------------------------------------------------------------------------
# Scenario sweeps.


@pytest.mark.parametrize("case", ["truncated", "emptied", "edited value"])
def test_a_scenario_chunk_that_does_not_match_is_named_never_a_short_results_csv(scenario, tmp_path, capsys,
                                                                                 case):
    out = _copy(scenario, tmp_path)
    path = out / "chunks" / "pd-00001.csv"
    data = path.read_bytes()
    path.write_bytes({"truncated": data[:-40], "emptied": b"",
                      "edited value": _edit_value(data.decode()).encode()}[case])
    before = _snapshot(out)
    code, _, err = run(capsys, "sweep", *SCENARIO, "--chunk-size", "1", "--resume", "--out", str(out))
    assert code == 2 and len(err) == 1 and "pd-00001" in err[0] and "--restart" in err[0], err
    assert _snapshot(out) == before


def test_a_scenario_sweep_resumed_with_another_chunk_size_keeps_its_own(scenario, tmp_path, capsys):
    out = _copy(scenario, tmp_path)
    os.unlink(out / "chunks" / "pd-00001.csv")  # killed before its last chunk
    os.unlink(out / "results.csv")
    code, _, err = run(capsys, "sweep", *SCENARIO, "--chunk-size", "2", "--resume", "--out", str(out))
    assert code == 0, err
    assert any("chunk size 1" in line for line in err), err
    assert (out / "results.csv").read_bytes() == (scenario / "results.csv").read_bytes()


@pytest.mark.parametrize("manifest", [True, False])
def test_a_bad_scenario_spec_file_is_one_line(scenario, tmp_path, capsys, manifest):
    out = _copy(scenario, tmp_path)
    (out / sweep_scenarios.SPEC_FILE).write_bytes(b'{"scenario": "pickup", \x00')
    if not manifest:  # a folder without the manifest (an older version's)
        (out / "scenario_manifest.json").unlink(missing_ok=True)
    before = _snapshot(out)
    for extra in (["--resume"], []):
        code, _, err = run(capsys, "sweep", *SCENARIO, "--chunk-size", "1", *extra, "--out", str(out))
        assert code == 2 and len(err) == 1 and "--restart" in err[0], err
    assert _snapshot(out) == before


def test_a_scenario_manifest_without_its_chunk_size_is_one_line(scenario, tmp_path, capsys):
    out = _copy(scenario, tmp_path)
    man = json.loads((out / "scenario_manifest.json").read_text())
    del man["chunk_size"]
    (out / "scenario_manifest.json").write_text(json.dumps(man))
    code, _, err = run(capsys, "sweep", *SCENARIO, "--chunk-size", "1", "--resume", "--out", str(out))
    assert code == 2 and len(err) == 1 and "chunk_size" in err[0] and "--restart" in err[0], err
    code, _, err = run(capsys, "sweep", *SCENARIO, "--chunk-size", "1", "--restart", "--out", str(out))
    assert code == 0, err
    assert (out / "results.csv").read_bytes() == (scenario / "results.csv").read_bytes()


def test_a_full_disk_in_a_scenario_sweep_is_one_line_and_resumes_byte_identical(scenario, tmp_path, capsys,
                                                                               monkeypatch):
    out = tmp_path / "full"
    with monkeypatch.context() as m:
        _enospc_on(m, "pd-00001.csv")
        code, _, err = run(capsys, "sweep", *SCENARIO, "--chunk-size", "1", "--out", str(out))
    assert code == 2 and len(err) == 1 and "No space left on device" in err[0], err
    assert not [f for f in os.listdir(out / "chunks") if f.startswith(qio.TMP_PREFIX)]
    code, _, err = run(capsys, "sweep", *SCENARIO, "--chunk-size", "1", "--resume", "--out", str(out))
    assert code == 0, err
    assert (out / "results.csv").read_bytes() == (scenario / "results.csv").read_bytes()


# ---------------------------------------------------------------------------------------------------------
# Ray: a killed driver takes its local instance with it; a failed task is one plain line.


def _children(pid):
    """(pid, start time) of the processes whose parent is ``pid``."""
    out = []
    for name in os.listdir("/proc"):
        try:
            fields = open(f"/proc/{name}/stat", "rb").read().rsplit(b")", 1)[1].split() if name.isdigit() else ()
            if fields and int(fields[1]) == pid:
                out.append((int(name), int(fields[19])))
        except (OSError, ValueError, IndexError):
            pass
    return out


def _alive(pid, start):
    try:
        fields = open(f"/proc/{pid}/stat", "rb").read().rsplit(b")", 1)[1].split()
    except OSError:
        return False
    return int(fields[19]) == start and fields[0] != b"Z"


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads /proc")
def test_the_ray_instance_of_a_killed_driver_ends_with_it(tmp_path):
    pytest.importorskip("ray")
    with open(tmp_path / "stderr", "w") as err:
        driver = subprocess.Popen([sys.executable, "-m", "quadload_jax.sweep", *PLAIN, "--cpu-devices", "1", "--runner",
                                   "ray", "--out", str(tmp_path / "out")], env=_env(), stdout=subprocess.PIPE,
                                  stderr=err, text=True)
    try:
        for line in driver.stdout:
            if "chunk tasks" in line:
                break
        assert driver.poll() is None, (tmp_path / "stderr").read_text()
        raylet = [p for p, _ in _children(driver.pid) if b"raylet" in open(f"/proc/{p}/cmdline", "rb").read()
                  .split(b"\0")[0].rsplit(b"/", 1)[-1]]
        assert raylet
        agents = _children(raylet[0])  # the dashboard and runtime-env agents, the workers
        assert agents
    finally:
        driver.send_signal(signal.SIGKILL)
        driver.wait(30)
    deadline = time.time() + 15  # Ray's own agents linger about 60 s
    while time.time() < deadline and any(_alive(*a) for a in agents):
        time.sleep(0.2)
    assert not [a for a in agents if _alive(*a)]


def test_a_failed_ray_task_is_one_line_without_colour_codes(tmp_path, capsys, monkeypatch):
    ray = pytest.importorskip("ray")
    from quadload_jax.sweep import ray as ray_runner

    if ray.is_initialized():
        pytest.skip("a Ray instance of another test is running in this process")
    fail = tmp_path / "fail"
    fail.mkdir()
    monkeypatch.setenv(ray_runner.FAIL_ONCE_ENV, str(fail))  # every task's first attempt fails
    code, _, err = run(capsys, "sweep", *PLAIN, "--runner", "ray", "--max-retries", "0", "--out",
                       str(tmp_path / "out"))
    assert code == 2, err
    assert [line for line in err if "\x1b" in line] == []
    mine = [line for line in err if line.startswith("quadload:")]
    assert len(mine) == 1 and "RuntimeError: injected failure of chunk pd-" in mine[0], err


def test_a_chunk_size_beyond_the_grid_is_reduced_to_what_the_sweep_needs(capsys, tmp_path):
    """``--chunk-size`` larger than the grid would pad every call to that many members (and allocate for
    them): a new sweep's chunk holds at most the members it needs, rounded to the devices' lanes."""
    import jax

    from quadload_jax.sweep.runner import LANES, round_up

    argv = [a if a != "2" else "100000" for a in PLAIN]
    code, out, err = run(capsys, "sweep", *argv, "--out", str(tmp_path / "o"))
    assert code == 0, err
    n_dev = len(jax.local_devices())
    need = n_dev * round_up(-(-8 // n_dev), LANES)
    assert f"in chunks of {need} " in out, out
    assert len((tmp_path / "o" / "results.csv").read_text().splitlines()) == 9
