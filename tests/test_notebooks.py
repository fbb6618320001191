"""The notebooks in notebooks/: each runs end to end in its short form, and the committed
copies are clean (executed, no errors, public API only).

Every notebook's first code cell is tagged `parameters` and defines `SHORT = False`
(the full experiment, whose outputs are committed). The test executes a copy in memory
with a cell `SHORT = True` injected after it, as papermill does, so the committed file
is never rewritten. The kernels share a JAX persistent compilation cache, so notebooks
that compile the same closed-loop tick compile it once.
"""

import hashlib
import re
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
SHORT_CELL = "# injected by tests/test_notebooks.py\nSHORT = True"
TIMEOUT = 600  # [s] per cell, a hang guard; the short runs take well under a minute each
# a private name (of dash_jax or anything else) used through an attribute or an import;
# NamedTuple's _replace, _asdict and _fields are public
PRIVATE = re.compile(r"(\.\s*_(?!replace\b|asdict\b|fields\b)[A-Za-z]\w*"
                     r"|import\s+_[A-Za-z]\w*|import\s.*,\s*_[A-Za-z])")


def _code(nb):
    return [c for c in nb.cells if c.cell_type == "code"]


def _parameters_index(nb) -> int:
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            if "parameters" not in cell.metadata.get("tags", []):
                raise AssertionError("the first code cell must be tagged 'parameters'")
            if not re.search(r"^SHORT\s*=\s*False\b", cell.source, re.M):
                raise AssertionError("the parameters cell must set SHORT = False")
            return i
    raise AssertionError("no code cell")


@pytest.fixture(scope="session")
def compilation_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("jax_cache")


def test_found_notebooks():
    assert len(NOTEBOOKS) >= 6, [p.name for p in NOTEBOOKS]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_committed_notebook_is_clean(path):
    """Executed in order with outputs, no error output, no private names."""
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    _parameters_index(nb)
    cells = _code(nb)
    counts = [c.execution_count for c in cells]
    assert all(n is not None for n in counts), f"{path.name}: unexecuted cells"
    assert counts == sorted(counts), f"{path.name}: cells executed out of order {counts}"
    for cell in cells:
        for out in cell.outputs:
            assert out.output_type != "error", f"{path.name}: {out.ename}: {out.evalue}"
        match = PRIVATE.search(cell.source)
        assert match is None, f"{path.name}: private name {match.group(0)!r}"
    assert any("image/png" in out.get("data", {}) for c in cells for out in c.outputs), \
        f"{path.name}: no figure"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_short(path, compilation_cache, tmp_path, monkeypatch):
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    nb = nbformat.read(path, as_version=4)
    nb.cells.insert(_parameters_index(nb) + 1, nbformat.v4.new_code_cell(SHORT_CELL))
    # the kernel inherits this process's environment
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(compilation_cache))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    monkeypatch.delenv("MPLBACKEND", raising=False)
    client = nbclient.NotebookClient(nb, timeout=TIMEOUT, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError on the first failing cell
    assert hashlib.sha256(path.read_bytes()).hexdigest() == digest
