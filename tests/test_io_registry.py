"""The shared pieces: atomic file writes, CSV, output checks (quadload_jax.io) and the controller registry."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax import io
from quadload_jax.controllers import registry
from quadload_jax.controllers.common import Controller


def test_atomic_write_replaces_the_file_and_leaves_no_temporaries(tmp_path):
    p = tmp_path / "a.txt"
    io.atomic_write(p, "old")
    io.atomic_write(p, b"new")
    assert p.read_text() == "new"
    io.atomic_write(p, lambda fh: fh.write(b"by callable"))
    assert p.read_text() == "by callable"
    assert os.listdir(tmp_path) == ["a.txt"]
    mask = os.umask(0o022)
    os.umask(mask)
    assert os.stat(p).st_mode & 0o777 == 0o666 & ~mask  # an ordinary file's mode, not mkstemp's 0600


def test_a_failed_write_keeps_the_old_file_and_cleans_up(tmp_path):
    p = tmp_path / "a.csv"
    io.atomic_write(p, "complete")

    def half(fh):
        fh.write(b"half of a fi")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        io.atomic_write(p, half)
    assert p.read_text() == "complete"
    assert os.listdir(tmp_path) == ["a.csv"]


def test_stale_temporaries_of_a_killed_write_are_swept(tmp_path):
    (tmp_path / (io.TMP_PREFIX + "x.csv")).write_text("partial")
    (tmp_path / "keep.csv").write_text("done")
    assert io.remove_stale_temporaries(tmp_path) == 1
    assert os.listdir(tmp_path) == ["keep.csv"]


def test_csv_formats_and_round_trip(tmp_path):
    rows = [{"name": "pd", "x": 0.1 + 0.2, "n": 3, "extra": "ignored"}, {"name": "smc", "x": 1e-7}]
    text = io.csv_text(rows, ("name", "x", "n"), float_format=".6g", lineterminator="\n")
    assert text == "name,x,n\npd,0.3,3\nsmc,1e-07,\n"
    default = io.csv_text(rows[:1], ("name", "x"))
    assert default == "name,x\r\npd,0.30000000000000004\r\n"  # str(): the shortest exact repr
    path = io.write_csv(tmp_path / "r.csv", rows, ("name", "x", "n"))
    back = io.read_csv(path)
    assert [r["name"] for r in back] == ["pd", "smc"] and float(back[0]["x"]) == 0.1 + 0.2


def test_output_checks_refuse_what_cannot_be_written(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(io.OutputError, match="not a directory"):
        io.check_output_dir(f)
    with pytest.raises(io.OutputError, match="cannot create"):
        io.check_output_dir(f / "sub")  # parent is a file: not even root can create it
    assert io.check_output_dir(tmp_path / "new") == str(tmp_path / "new")
    with pytest.raises(io.OutputError, match="does not exist"):
        io.check_output_file(tmp_path / "missing" / "a.npz")
    with pytest.raises(io.OutputError, match="must end with"):
        io.check_output_file(tmp_path / "a.txt", "output", (".npz",))
    with pytest.raises(io.OutputError, match="is a directory"):
        io.check_output_file(tmp_path)
    with pytest.raises(io.OutputError, match="file is not a directory"):
        io.check_output_file(f / "a.npz")


@pytest.mark.parametrize("name", registry.controller_names())
def test_every_registered_controller_builds_and_its_entry_matches_its_gains(name):
    ctrl, gains = registry.get_controller(name, dtype=jnp.float32)
    e = registry.entry(name)
    assert isinstance(ctrl, Controller) and ctrl.control_every >= 1
    assert isinstance(gains, e.gains_type)
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(gains))
    # (a None field is solved from the gains before a call, not a gain: MPCGains.trans_predictor_gain)
    fields = {f for f in gains._fields if getattr(gains, f) is not None}
    assert set(e.scalable) <= fields and not set(e.scalable) & set(registry.KNOWLEDGE_FIELDS)
    if e.file_fields is not None:
        assert set(e.file_fields) == fields
        for f, (shape, kind) in e.file_fields.items():
            assert np.shape(getattr(gains, f)) == shape and kind in ("pos", "nonneg", "fraction")
    for p in e.tunable:
        leaf = np.asarray(getattr(gains, p.field))
        assert leaf.ndim == 1 and all(0 <= i < leaf.shape[0] for i in p.indices), p
    names = [p.name for p in e.tunable]
    assert len(set(names)) == len(names)
    for members in e.param_sets.values():
        assert set(members) <= set(names)


def test_variants_differ_from_their_family_only_in_factory_options():
    assert registry.controller_family("smc-sat") == "smc"
    assert registry.controller_options("smc-sat", switching="tanh") == {"switching": "sat"}  # a variant fixes it
    assert registry.controller_options("smc", switching="tanh") == {"switching": "tanh"}
    assert registry.controller_options("pd", physics_dt=0.002, switching="sat") == {}
    assert registry.controller_options("mpc-plain", physics_dt=0.002) == {"estimator": "plain", "physics_dt": 0.002}
    with pytest.raises(ValueError, match="unknown controller"):
        registry.controller_family("lqr")
    # the state sensor's delay reaches only a controller that predicts over it; the mocap-imu estimator's is its own
    assert registry.controller_options("mpc-actuated", latency=0.02)["latency"] == 0.02
    assert "latency" not in registry.controller_options("pd", latency=0.02)
    from quadload_jax.presets import preset, state_latency
    assert state_latency(preset("realistic")) == 0.0 and state_latency(preset("realistic")._replace(sensors="state")) == 0.01
    families = tuple(registry.REGISTRY)
    assert families[:3] == ("pd", "smc", "mpc") and {"mpc-actuated", "pid-antiswing", "smc-adaptive"} <= set(families)
    assert registry.file_families() == families and registry.tunable_families() == families
