"""The Ray runner against a local Ray instance started here: chunk tasks that fail are retried, a sweep whose
tasks ran out of retries resumes, the merged results.csv equals the local runner's byte for byte, and a
float64 sweep runs in float64 on the workers (their environment sets JAX's precision, the library does not).
Skipped when ray is not installed (it is an optional extra: pip install 'quadload_jax[ray]')."""

import os
import subprocess
import sys
import warnings

import pytest

ray = pytest.importorskip("ray")

from quadload_jax.cli import main as cli_main  # noqa: E402
from quadload_jax.sweep import ray as ray_runner  # noqa: E402


def sweep_main(argv):
    return cli_main(["sweep", *argv])


ARGS = ["--controllers", "pd", "--masses", "0.005:0.5:40", "--gain-scales", "1,1e-6", "--duration", "3",
        "--chunk-size", "16", "--no-progress"]  # 80 members, half of them sinking below z = 0: 5 chunk tasks


@pytest.fixture(scope="module")
def local_ray(tmp_path_factory):
    fail_dir = tmp_path_factory.mktemp("fail-once")
    os.environ[ray_runner.FAIL_ONCE_ENV] = str(fail_dir)  # inherited by the workers started below
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=RuntimeWarning)
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        yield fail_dir
    finally:
        ray.shutdown()
        os.environ.pop(ray_runner.FAIL_ONCE_ENV, None)


def test_ray_runner_retries_and_equals_local(local_ray, tmp_path, capsys):
    env = dict(os.environ)
    env.pop(ray_runner.FAIL_ONCE_ENV, None)
    env.pop("XLA_FLAGS", None)
    # one device, as the Ray workers have (the command's default is one per core)
    local = subprocess.Popen([sys.executable, "-m", "quadload_jax.sweep", *ARGS, "--cpu-devices", "1", "--out",
                              str(tmp_path / "local")],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out = tmp_path / "ray"
    # No retries: every task's first attempt fails (the hook), the sweep reports it and keeps nothing half-done.
    assert sweep_main([*ARGS, "--runner", "ray", "--max-retries", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "5 chunk(s) failed after 0 retries" in err and "--resume" in err
    assert not (out / "results.csv").exists()
    assert sorted(os.listdir(local_ray)) == [f"pd-{k:06d}.failed" for k in range(5)]

    # Resume on Ray; a second round of injected failures is retried by Ray (max_retries 2).
    for f in os.listdir(local_ray):
        os.unlink(local_ray / f)
    assert sweep_main([*ARGS, "--runner", "ray", "--resume", "--out", str(out)]) == 0
    assert len(os.listdir(local_ray)) == 5  # each task failed once, then succeeded on its retry

    stdout, stderr = local.communicate(timeout=300)
    assert local.returncode == 0, stderr
    assert (out / "results.csv").read_text() == (tmp_path / "local" / "results.csv").read_text()
    assert "pd: 80 members" in capsys.readouterr().out


@pytest.mark.slow  # CI time (40 s); the default run checks the Ray runner's retries and rows against local
def test_ray_float64_sweep_runs_in_float64(local_ray, tmp_path, capsys):
    # x64: the tasks' runtime_env turns x64 on in the workers; the rows equal the local float64 run's
    for f in os.listdir(local_ray):
        os.unlink(local_ray / f)
    args = ["--controllers", "pd", "--masses", "0.1,0.3,0.5", "--duration", "1", "--chunk-size", "8", "--x64",
            "--no-progress"]
    assert sweep_main([*args, "--out", str(tmp_path / "local")]) == 0
    assert sweep_main([*args, "--runner", "ray", "--out", str(tmp_path / "ray")]) == 0
    # (a worker left in float32 would refuse the float64 spec: the tasks would fail and the sweep exit 2)
    assert (tmp_path / "ray" / "results.csv").read_text() == (tmp_path / "local" / "results.csv").read_text()
    assert len(os.listdir(local_ray)) == 1  # the one chunk task failed once (the hook) and was retried
    capsys.readouterr()
