"""`notebooks/quickstart.ipynb` runs top to bottom on the real samples, so it cannot rot.

The notebook is executed in a fresh ``python3`` Jupyter kernel with nbclient (the ``gamdtp[notebook]``
extra), with ``GAMDTP_SAMPLE_DATA`` passed to the kernel. Any cell that raises fails the test and
the message names the cell; each cell has its own time limit.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip(
    "nbformat",
    reason="the notebook test needs nbformat: pip install 'gamdtp[notebook]'",
)
nbclient = pytest.importorskip(
    "nbclient",
    reason="the notebook test needs nbclient: pip install 'gamdtp[notebook]'",
)
pytest.importorskip(
    "ipykernel",
    reason="the notebook test needs ipykernel: pip install 'gamdtp[notebook]'",
)
pytest.importorskip("matplotlib", reason="the notebook draws plots: pip install 'gamdtp[notebook]'")
pytest.importorskip(
    "av2",
    reason="the notebook reads an Argoverse 2 scenario: pip install 'gamdtp[av2]'",
)

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "quickstart.ipynb"
SAMPLE_DATA_VARIABLE = "GAMDTP_SAMPLE_DATA"
CELL_TIMEOUT_S = 300
"""Seconds one cell may run (the slowest, training, takes about 15 s on a busy 2-core machine)."""


def _outputs_text(cell: dict) -> str:
    return "".join(
        output.get("text", "") for output in cell.get("outputs", []) if output.get("output_type") == "stream"
    )


# The renamed copy (real scenes under other scene and file names) runs the notebook's every cell on real data
# and shows it names no sample file; the samples themselves run the same cells again (GAMDTP_SLOW_TESTS=1).
ON_THE_SAMPLES_TOO = pytest.mark.skipif(
    os.environ.get("GAMDTP_SLOW_TESTS") != "1",
    reason="the renamed copy of the samples runs the same cells; GAMDTP_SLOW_TESTS=1 runs the samples as well",
)


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["renamed", pytest.param("samples", marks=ON_THE_SAMPLES_TOO)])
def test_quickstart_notebook_runs(
    layout: str, request: pytest.FixtureRequest, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On a copy of the samples with other scenes and file names (the notebook names no sample file), and on
    the samples themselves."""
    sample_layout = request.getfixturevalue("renamed_sample_data" if layout == "renamed" else "sample_data")
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    code_cells = [cell for cell in notebook.cells if cell.cell_type == "code"]
    assert code_cells, f"{NOTEBOOK} has no code cell"
    assert all(not cell.get("outputs") for cell in code_cells), "commit the notebook without outputs"

    # The kernel inherits this process's environment.
    monkeypatch.setenv(SAMPLE_DATA_VARIABLE, str(sample_layout))
    monkeypatch.delenv("MPLBACKEND", raising=False)  # ipykernel then uses its inline backend (no display needed)
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))  # small tensors: threads only cost
    monkeypatch.setenv(
        "PYTHONPATH",
        os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
    )
    client = nbclient.NotebookClient(
        notebook,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},  # the kernel's working folder
        allow_errors=False,
        shutdown_kernel="immediate",  # the kernel is killed after the last cell: a graceful exit waited 3.6 s
    )
    start = time.perf_counter()
    try:
        client.execute()
    except nbclient.exceptions.CellExecutionError as error:
        pytest.fail(f"a cell of {NOTEBOOK.name} failed:\n{error}")
    seconds = time.perf_counter() - start

    text = "\n".join(_outputs_text(cell) for cell in code_cells)
    assert "MSE: first steps" in text, "the GAMLayer toy cell printed no losses"
    images = sum(1 for cell in code_cells for output in cell.outputs if "image/png" in output.get("data", {}))
    assert images >= 3, f"expected the three figures (predictions, scenes, toy loss), got {images} images"
    print(f"{NOTEBOOK.name} executed in {seconds:.1f} s")
