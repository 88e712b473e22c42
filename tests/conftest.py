"""Shared test fixtures.

Tests that need the real dataset samples take the ``sample_data`` fixture: it reads the folder from
``GAMDTP_SAMPLE_DATA`` and skips, with the reason, when the variable is unset or wrong. Such tests
derive every expected count from the raw files themselves, never from these particular samples.
"""

from __future__ import annotations

import gc
import os
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
import torch

if TYPE_CHECKING:
    from clean_fork import CleanForks

SAMPLE_DATA_VARIABLE = "GAMDTP_SAMPLE_DATA"

# The tests use small tensors, for which intra-op threads cost more than they give (and on a busy
# 2-core machine oversubscription makes them many times slower).
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed_and_threads() -> None:
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def sample_data() -> Path:
    """The root of the real dataset samples (``av2/``, ``argoverse1/``, ``interaction/``)."""
    value = os.environ.get(SAMPLE_DATA_VARIABLE)
    if not value:
        pytest.skip(f"{SAMPLE_DATA_VARIABLE} is not set: the real-sample tests need the dataset samples")
    root = Path(value).expanduser().resolve()
    if not root.is_dir():
        pytest.skip(f"{SAMPLE_DATA_VARIABLE}={value} is not a folder")
    return root


@pytest.fixture(scope="session")
def renamed_sample_data(sample_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the samples laid out the same way with other scenes and file names (``renamed_samples``)."""
    from renamed_samples import write_renamed_samples

    root = tmp_path_factory.mktemp("renamed") / "data"
    write_renamed_samples(sample_data, root)
    return root


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint of a tiny GAMDTPModule (random weights, ``tests.test_export.EXPORT_NET``): what the export
    tests export."""
    import lightning

    from gamdtp.model import GAMDTPModule
    from tests.test_export import EXPORT_NET

    torch.manual_seed(0)
    module = GAMDTPModule(dataset="interaction", **EXPORT_NET)
    ckpt = tmp_path_factory.mktemp("export") / "tiny.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": dict(module.hparams),
            "pytorch-lightning_version": lightning.__version__,
        },
        ckpt,
    )
    return ckpt


@pytest.fixture(params=["samples", "renamed"])
def sample_layout(request: pytest.FixtureRequest) -> Path:
    """The samples, then their renamed copy: for tests that must find their files from the layout."""
    return request.getfixturevalue("sample_data" if request.param == "samples" else "renamed_sample_data")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tests marked ``slow`` first, each group in its collection order: under pytest-xdist the long tests start
    early and the short ones fill the workers at the end, instead of one long test keeping a worker busy alone."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


CLEAN_FORKS = pytest.StashKey["CleanForks"]()


def pytest_collection_finish(session: pytest.Session) -> None:
    """Where a collected test takes ``clean_forks``, fork its server now: the modules imported, no test run yet."""
    if hasattr(os, "fork") and any("clean_forks" in getattr(item, "fixturenames", ()) for item in session.items):
        from clean_fork import CleanForks

        session.config.stash[CLEAN_FORKS] = CleanForks()


@pytest.fixture(scope="session")
def clean_forks(request: pytest.FixtureRequest) -> CleanForks:
    """Children forked from a copy of this process taken before any test ran (:mod:`clean_fork`; skips without
    ``os.fork``)."""
    forks = request.config.stash.get(CLEAN_FORKS, None)
    if forks is None:
        pytest.skip("forking a clean child needs os.fork (not on this platform)")
    return forks


def pytest_unconfigure(config: pytest.Config) -> None:
    """Leave the test process's heap to the operating system at exit. A worker that ran hundreds of tests holds
    millions of objects in reference cycles (traced graphs, symbolic shapes); the collection that Python runs as
    it shuts down walked them for 6-7 s per process (measured), and pytest-xdist waits for every worker to exit.
    Frozen objects are left out of every later collection; nothing after this point needs their memory back."""
    gc.freeze()
    forks = config.stash.get(CLEAN_FORKS, None)
    if forks is not None:
        forks.close()
