"""The Ray runner against a local Ray instance started here: chunk tasks that fail are retried, a sweep whose
tasks ran out of retries resumes, and the merged results.csv equals the local runner's byte for byte.
Skipped when ray is not installed (it is an optional extra: pip install 'quadload_jax[ray]')."""

import os
import subprocess
import sys
import warnings

import pytest

ray = pytest.importorskip("ray")

from quadload_jax import bigsweep, ray_runner  # noqa: E402

ARGS = ["--controllers", "pd", "--masses", "0.005:0.5:40", "--gain-scales", "1,-1", "--duration", "3",
        "--chunk-size", "16", "--no-progress"]  # 80 members, half of them unstable: 5 chunk tasks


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
    local = subprocess.Popen([sys.executable, "-m", "quadload_jax.bigsweep", *ARGS, "--out", str(tmp_path / "local")],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out = tmp_path / "ray"
    # No retries: every task's first attempt fails (the hook), the sweep reports it and keeps nothing half-done.
    assert bigsweep.main([*ARGS, "--runner", "ray", "--max-retries", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "5 chunk(s) failed after 0 retries" in err and "--resume" in err
    assert not (out / "results.csv").exists()
    assert sorted(os.listdir(local_ray)) == [f"pd-{k:06d}.failed" for k in range(5)]

    # Resume on Ray; a second round of injected failures is retried by Ray (max_retries 2).
    for f in os.listdir(local_ray):
        os.unlink(local_ray / f)
    assert bigsweep.main([*ARGS, "--runner", "ray", "--resume", "--out", str(out)]) == 0
    assert len(os.listdir(local_ray)) == 5  # each task failed once, then succeeded on its retry

    stdout, stderr = local.communicate(timeout=300)
    assert local.returncode == 0, stderr
    assert (out / "results.csv").read_text() == (tmp_path / "local" / "results.csv").read_text()
    assert "pd: 80 members" in capsys.readouterr().out
