import pytest

from data_prep.readers import read_any


@pytest.fixture(scope="session")
def real_clips(real_data_dir):
    """Every glTF file of the real set read once: {relative path: [AnimatedMesh]}."""
    out = {}
    for p in sorted(real_data_dir.rglob("*.gl*")):
        out[str(p.relative_to(real_data_dir))] = read_any(p)
    return out
