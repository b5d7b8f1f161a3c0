"""The three notebooks in ``notebooks/`` run top to bottom in their small setting (QUADLOAD_NOTEBOOK_SMALL=1),
executed with nbclient as CI does; they are stored without outputs.

Each takes about a minute on two CPU cores (mostly compilation); the default run executes the paper
reproduction, the other two are ``slow``.  Set QUADLOAD_SKIP_NOTEBOOKS=1 to skip them
locally.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib
import time

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = pathlib.Path(__file__).resolve().parent.parent / "notebooks"

#: notebook -> files it must leave in its output directory
EXPECTED = {
    "critical_mass_surfaces.ipynb": ("analytic_surfaces.png", "critical_mass_surface.csv", "critical_mass_surface.png",
                                     "critical_mass_lines.png", "fig12.csv", "fig12.png", "fig12_a3.png",
                                     "recovery.csv", "recovery.png"),
    "paper_reproduction.ipynb": ("results.csv", "tables_3_4.png", "fig05_position.png", "fig11_paths.png",
                                 "fig12.png"),
    "autotuning.ipynb": ("tuning_history.png", "before_after.csv", "before_after.png"),
}

skip_all = pytest.mark.skipif(os.environ.get("QUADLOAD_SKIP_NOTEBOOKS", "") not in ("", "0"),
                              reason="QUADLOAD_SKIP_NOTEBOOKS is set")


def _needs(name):
    if name == "autotuning.ipynb" and importlib.util.find_spec("quadload_jax.tune") is None:
        return pytest.mark.skip(reason="quadload_jax.tune is not available")
    return []


#: Run by default (the notebook machinery, on the paper's study); the others are ``slow`` (a minute each).
DEFAULT_RUN = "paper_reproduction.ipynb"


def _run_marks(name):
    marks = _needs(name)
    return marks if name == DEFAULT_RUN else [*([marks] if marks else []), pytest.mark.slow]


@pytest.mark.parametrize("name", [pytest.param(n, marks=_needs(n)) for n in EXPECTED])
def test_notebook_is_stored_clean(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.get("outputs") and cell.get("execution_count") is None, f"{name} has stored outputs"
    src = "\n".join(c.source for c in nb.cells)
    assert "QUADLOAD_NOTEBOOK_SMALL" in src


@skip_all
@pytest.mark.parametrize("name", [pytest.param(n, marks=_run_marks(n)) for n in EXPECTED])
def test_notebook_runs_small(name, tmp_path, monkeypatch):
    out = tmp_path / "out"
    monkeypatch.setenv("QUADLOAD_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("QUADLOAD_NOTEBOOK_OUT", str(out))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError on the first failing cell
    elapsed = time.perf_counter() - t0
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    images = sum(1 for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
                 if "image/png" in o.get("data", {}))
    assert images >= 2, f"{name} displayed only {images} figures"
    for f in EXPECTED[name]:
        assert (out / f).is_file() and (out / f).stat().st_size > 100, f"{name} did not write {f}"
    print(f"{name}: {elapsed:.1f} s")
