import numpy as np
import pytest

from mesh_shards import write_subset


@pytest.fixture(scope="session")
def shard_root(tmp_path_factory):
    """Small synthetic subsets: 16/32/64-frame train + val, varied N and T."""
    root = tmp_path_factory.mktemp("shards")
    rng = np.random.default_rng(0)
    for frames, extra_t in ((16, (16, 24)), (32, (20, 32, 40)), (64, (48, 64, 80))):
        sizes = [(int(rng.integers(60, 2500)), int(rng.choice(extra_t))) for _ in range(36)]
        write_subset(root, f"DM_4096v_{frames}f_train", sizes, per_shard=6, seed=frames)
        vsizes = [(int(rng.integers(60, 2500)), int(rng.choice(extra_t))) for _ in range(13)]
        write_subset(root, f"DM_4096v_{frames}f_val", vsizes, per_shard=3, seed=frames + 1)
    return root
