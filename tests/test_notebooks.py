"""Every notebook runs top to bottom (a broken notebook fails the suite)."""

import os
import pathlib
import tempfile

import jax
import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((pathlib.Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert len(NOTEBOOKS) >= 4


# Every notebook is a study (``-m study``: 20-50 s each, most of it their kernels' compiles; .ci/run
# runs them): notebook 01 (20-30 s) left the quick tier when it outgrew its 8 minutes, where the demo
# command's test keeps the paper's sphere example.
@pytest.mark.study
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, tmp_path, monkeypatch):
    # the kernel shares the suite's persistent compilation cache (see conftest.py)
    cache = jax.config.jax_compilation_cache_dir or os.path.join(tempfile.gettempdir(), "rvplan-test-jax-cache")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", cache)
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    monkeypatch.setenv("RVPLAN_NOTEBOOK_QUICK", "1")  # notebooks with a full-size run shrink it here
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
