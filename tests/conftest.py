import os
import sys
from pathlib import Path

import pytest

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs two pytest workers on a 2-core machine: one thread each (and in every
    # process a test starts), so the workers do not wait on each other's torch threads
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    if "torch" in sys.modules:  # a plugin imported it before this file: the variables came too late
        sys.modules["torch"].set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]


def _real_data_dir() -> Path:
    env = os.environ.get("AMM_REAL_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data_dir() -> Path:
    d = _real_data_dir()
    if not d.is_dir():
        pytest.fail(f"real sample data not found at {d} (set AMM_REAL_DATA)")
    return d


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


def pytest_collection_modifyitems(config, items):
    """Tests marked ``gpu`` run wherever CUDA is available and are skipped elsewhere."""
    gpu_tests = [item for item in items if item.get_closest_marker("gpu") is not None]
    if not gpu_tests:
        return
    import torch

    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs CUDA (marker gpu); torch.cuda.is_available() is False")
    for item in gpu_tests:
        item.add_marker(skip)


@pytest.fixture(scope="session")
def tiny_sampling_bundle(tmp_path_factory) -> Path:
    """An SGTT bundle (tiny SGTT + tiny VAE in vae/, packaged MiniLM), built once per session
    (tests/sampling_bundle.py); treat it as read-only, copy it to alter it."""
    from sampling_bundle import build_sampling_bundle

    return build_sampling_bundle(tmp_path_factory.mktemp("tiny_sampling_bundle"))
