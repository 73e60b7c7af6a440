import pytest
import torch

from amm_lightning.models.chunking import (blend_holistic, split_chunks, split_holistic, tdgw_blend,
                                           tdgw_weights)


@pytest.mark.parametrize("T", [16, 32, 48, 64])
@pytest.mark.parametrize("tdgw", [True, False])
def test_round_trip_exact(T, tdgw):
    traj = torch.randn(2, T, 7, 3)
    traj[:, 0] = 0
    chunks = split_chunks(traj)
    assert chunks.shape == (2, T // 16, 24, 7, 3)
    assert torch.equal(tdgw_blend(chunks, T, tdgw=tdgw), traj)


def test_chunk_layout_matches_paper():
    T = 48
    traj = torch.arange(T, dtype=torch.float32).view(1, T, 1, 1).expand(1, T, 2, 3)
    ch = split_chunks(traj)
    assert torch.equal(ch[0, 0, :8], torch.zeros(8, 2, 3))  # chunk_0 = concat(0, V_T[:16])
    assert torch.equal(ch[0, 0, 8:], traj[0, :16])
    for i in (1, 2):  # chunk_i = V_T[(i+1)16-24 : (i+1)16]
        assert torch.equal(ch[0, i], traj[0, (i + 1) * 16 - 24:(i + 1) * 16])


def test_non_multiple_length_is_padded_and_cropped():
    traj = torch.randn(1, 40, 5, 3)
    ch = split_chunks(traj)
    assert ch.shape[1] == 3
    assert torch.equal(tdgw_blend(ch, 40), traj)


def test_tdgw_weights_formula():
    w = tdgw_weights(8, dtype=torch.float64)
    assert torch.allclose(w, torch.tensor([(t + 1) / 9 for t in range(8)], dtype=torch.float64))


def test_tdgw_blend_formula_on_disagreeing_chunks():
    C, L_C, L_S, L_O = 3, 24, 16, 8
    chunks = torch.randn(1, C, L_C, 4, 3, dtype=torch.float64)
    out = tdgw_blend(chunks, 48)
    ref = torch.zeros(48, 4, 3, dtype=torch.float64)
    for i in range(C):  # chunk i covers global frames [16 i - 8, 16 i + 16)
        for k in range(L_O, L_C):
            ref[16 * i - 8 + k] = chunks[0, i, k]
    for i in range(C - 1):  # paper: V[t_ov] = (1 - W) chunk_i[t_ov] + W chunk_{i+1}[t]
        for t in range(L_O):
            W = (t + 1) / (L_O + 1)
            ref[16 * i + 8 + t] = (1 - W) * chunks[0, i, L_C - L_O + t] + W * chunks[0, i + 1, t]
    assert torch.allclose(out[0], ref, atol=1e-12)
    hard = tdgw_blend(chunks, 48, tdgw=False)
    for i in range(C):
        assert torch.equal(hard[0, 16 * i:16 * i + 16], chunks[0, i, 8:])


def test_holistic_round_trip():
    traj = torch.randn(2, 48, 5, 3)
    ch = split_holistic(traj, 64)
    assert ch.shape == (2, 1, 64, 5, 3)
    assert torch.equal(blend_holistic(ch, 48), traj)


def test_model_chunks_are_shard_chunks(real_meshes):
    """The chunk contract: the loader's T = 16 x num_chunks is the model's chunk count."""
    from data_prep.schema import CHUNK_FRAMES

    from amm_lightning.models.chunking import CHUNK_STRIDE
    from amm_lightning.models.dymesh_vae import DyMeshVAEFlex

    from model_helpers import make_batch

    from data_prep.schema import num_chunks

    net = DyMeshVAEFlex("tiny")
    assert net.L_S == CHUNK_STRIDE == CHUNK_FRAMES
    batch = make_batch([real_meshes["greenman"]], T=48)
    assert net.num_chunks(batch["vertices"].shape[1]) == int(batch["num_chunks"][0]) == 3
    # the shards' count (meta num_chunks) and the network's agree for every length
    assert [num_chunks(t) for t in range(1, 200)] == [net.num_chunks(t) for t in range(1, 200)]
