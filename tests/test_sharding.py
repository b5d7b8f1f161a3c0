"""The batch axis sharded over 4 local devices (XLA_FLAGS=--xla_force_host_platform_device_count=4, in a
subprocess) gives the single-device results.

Not bitwise: XLA compiles the 4-partition program differently (other fusion and vectorisation decisions),
so float32 results agree to rounding (measured: <= 2e-6 absolute on metrics of order 1, statuses equal),
float64 to ~5e-15.  Within one device count the results are bitwise reproducible (test_bigsweep.py).
The partitioned program has no collectives (the members are independent).
"""

import csv
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

ARGS = ["--controllers", "pd", "--masses", "0.005:0.5:30", "--cable-lengths", "0.5,0.8", "--duration", "3",
        "--chunk-size", "16", "--no-progress"]  # 60 members: 4 chunks of 16, the last one padded

_DRIVER = textwrap.dedent("""
    import json, sys
    import jax
    from quadload_jax.cli import standalone_main
    from quadload_jax.sweep import ChunkRunner, SweepSpec

    code = standalone_main("sweep", sys.argv[1:])
    spec = SweepSpec.from_json(json.load(open(sys.argv[sys.argv.index("--out") + 1] + "/manifest.json"))["spec"])
    r = ChunkRunner(spec, "pd", 16)
    r.compile()  # the program of the sweep (cached in this process)
    params_b, gains, mission, s0, _ = r.inputs(0, 5)
    hlo = r.executable.as_text()
    print("INFO " + json.dumps({
        "devices": len(jax.devices()),
        "sharding": str(getattr(params_b.load_mass.sharding, "spec", None)),
        "shard_shapes": sorted({tuple(s.data.shape) for s in params_b.load_mass.addressable_shards}),
        "collectives": [w for w in ("all-reduce", "all-gather", "all-to-all", "collective-permute") if w in hlo],
    }))
    sys.exit(code)
""")


def _run(tmp_path, name, devices, extra=()):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    if devices > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    out = tmp_path / name
    cmd = [sys.executable, "-c", _DRIVER, *ARGS, *extra, "--out", str(out)]
    return out, subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _load(out):
    with open(out / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    metric_cols = [k for k in rows[0] if k.endswith(("_m", "_deg", "_s"))]
    return rows, np.array([[float(r[k]) for k in metric_cols] for r in rows])


@pytest.mark.slow  # CI time (32 s); by default the subprocess sweeps of tests/test_bigsweep.py run sharded over
# this machine's cores (a SIGKILL and resume equal an uninterrupted run), and the device default is checked below
def test_four_devices_equal_one(tmp_path):
    runs = {d: _run(tmp_path, f"d{d}", d, ["--cpu-devices", "1"] if d == 1 else []) for d in (1, 4)}
    infos = {}
    for key, (out, proc) in runs.items():
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr
        infos[key] = json.loads(next(line[5:] for line in stdout.splitlines() if line.startswith("INFO ")))
    assert infos[4] == {"devices": 4, "sharding": "P('batch',)", "shard_shapes": [[4]],
                        "collectives": []}
    assert infos[1]["devices"] == 1 and infos[1]["shard_shapes"] == [[16]]
    one_rows, one = _load(runs[1][0])
    four_rows, four = _load(runs[4][0])
    assert [int(r["member_id"]) for r in four_rows] == list(range(60))  # padding dropped
    assert [r["status"] for r in four_rows] == [r["status"] for r in one_rows]
    np.testing.assert_allclose(four, one, rtol=1e-4, atol=1e-5)
    man = json.loads((runs[4][0] / "manifest.json").read_text())
    assert man["controllers"]["pd"]["devices"] == 4 and man["controllers"]["pd"]["batch_shape"] == 16


def test_commands_default_to_one_cpu_device_per_core():
    """The command boundary's default: one JAX CPU device per usable core in a fresh process; quietly the
    devices JAX already has once it has run (a command called from Python); an explicit count then refused."""
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    probe = ("import jax\nfrom quadload_jax.commands.common import set_cpu_devices, usable_cores\n"
             "n = set_cpu_devices(None)\nprint(n, len(jax.devices()), usable_cores())\n"
             "print(set_cpu_devices(None))\n"
             "try:\n    set_cpu_devices('1')\nexcept Exception as e:\n    print(type(e).__name__, e)\n")
    res = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    first, again, explicit = res.stdout.strip().splitlines()
    n, devices, cores = (None if v == "None" else int(v) for v in first.split())
    if cores >= 2:
        assert n == cores and devices == cores
    else:
        assert n is None and devices == 1
    assert again in ("None", str(n))  # JAX has run: the default keeps its devices, never an error
    assert explicit.startswith("CLIError") and "before JAX" in explicit


def test_importing_the_command_line_starts_no_jax_backend():
    """The device count can only be set before JAX's backends start: no module may run a JAX operation at
    import (e.g. a jnp array as a NamedTuple default), or ``--cpu-devices`` could never be applied."""
    probe = ("import jax\nimport quadload_jax.cli, quadload_jax.tune, quadload_jax.sweep, quadload_jax.critical_mass\n"
             "jax.config.update('jax_num_cpu_devices', 3)\nprint(len(jax.devices()))\n")
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    res = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "3", res.stderr[-500:]
