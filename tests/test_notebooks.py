"""The notebooks run top to bottom, headless, and their own assertions hold.

They are executed in order in one temporary folder (``AUTOLABEL_DEMO_DIR``), so that
``02_inspect_fits`` reuses the demo dataset that ``01_quickstart`` labels. The kernel is this
interpreter (a kernelspec written for the test), whatever kernels the user has installed.
Notebooks are committed without outputs; that is checked too.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # labels or fits whole sessions

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
ORDER = ("01_quickstart.ipynb", "02_inspect_fits.ipynb", "03_calibration.ipynb")
KERNEL = "autolabel-test-python"
CELL_TIMEOUT_S = 300


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    """Provide a kernelspec for ``sys.executable`` on ``JUPYTER_PATH`` and a shared demo folder."""
    root = tmp_path_factory.mktemp("notebooks")
    spec = root / "jupyter" / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "autolabel tests", "language": "python",
    }))
    mp = pytest.MonkeyPatch()
    mp.setenv("JUPYTER_PATH", str(root / "jupyter"))
    mp.setenv("AUTOLABEL_DEMO_DIR", str(root / "demo"))
    yield root
    mp.undo()


@pytest.mark.parametrize("name", ORDER)
def test_committed_without_outputs(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, f"{name}: a cell has outputs"
    # Each notebook checks what it computed.
    assert any("assert " in c.source for c in nb.cells if c.cell_type == "code"), name


def test_notebooks_run(kernel_env):
    for name in ORDER:
        nb = nbformat.read(NOTEBOOKS / name, as_version=4)
        client = nbclient.NotebookClient(
            nb, kernel_name=KERNEL, timeout=CELL_TIMEOUT_S, resources={"metadata": {"path": str(kernel_env)}},
        )
        try:
            client.execute()
        except nbclient.exceptions.CellExecutionError as e:
            pytest.fail(f"{name}: {e}")
        errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
        assert not errors, f"{name}: {errors[0]['ename']}: {errors[0]['evalue']}"
