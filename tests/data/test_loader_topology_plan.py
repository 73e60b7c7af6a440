"""Loader workers build the PLTA topology plan next to the batch (issue 9: the training
step must not wait on a new mesh); the network gives the same output with it as without."""

from types import SimpleNamespace

import pytest
import torch

from amm_lightning.data.datamodule import MeshDataModule
from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
from amm_lightning.models.topology import TopologyPlan
from amm_lightning.models.vae_batch import run_vae


def _net():
    torch.manual_seed(0)
    return DyMeshVAEFlex(preset="tiny", width=32, num_heads=2, plta_heads=2, dec_blocks=1, l_hop=2,
                         min_tokens=8, zero_init="none").eval()


def _dm(root, plan, **kw):
    return MeshDataModule(stages=[dict(name="16f", train="DM_4096v_16f_train", val="DM_4096v_16f_val",
                                       frames=16, steps=None, batch_size=2)],
                          data_dir=str(root), epoch_steps=2, vertex_buckets=(512, 1024, 2048, 4096),
                          shuffle_buffer=4, num_workers=0, plan_topology=plan, **kw)


@pytest.mark.parametrize("workers", [0, 1])
def test_batch_plan_gives_the_same_output(shard_root, workers):
    net = _net()
    dm = _dm(shard_root, net.plan_options(), max_vertices=400)
    dm.setup("fit")
    batch = next(iter(dm.loader(dm.eval_stream("val"), workers)))
    plan = batch["topology_plan"]
    assert isinstance(plan, TopologyPlan)
    without = {k: v for k, v in batch.items() if k != "topology_plan"}
    with torch.no_grad():
        a = run_vae(net, batch, sample_posterior=False)
        b = run_vae(net, without, sample_posterior=False)
    torch.testing.assert_close(a.vertices_rec, b.vertices_rec, rtol=0, atol=0)
    torch.testing.assert_close(a.mu, b.mu, rtol=0, atol=0)
    assert a.vertices_rec.abs().sum() > 0
    # latent encoding maps the batch to the encoder the way run_vae maps it to the full pass
    # (one mapping, models/vae_batch.vae_inputs): the same posterior mean on every real slot
    from amm_lightning.models.vae_batch import encode_mesh_batch

    lat = encode_mesh_batch(net, batch)
    real = (lat["chunk_mask"][:, :, None] & lat["token_mask"][:, None, :])[..., None]
    torch.testing.assert_close(lat["mu"], a.mu * real, rtol=0, atol=0)
    torch.testing.assert_close(lat["shape_latent"], a.v0_latent * lat["token_mask"][..., None], rtol=0, atol=0)


def test_auto_takes_the_options_of_the_trainers_network(shard_root):
    net = _net()
    dm = _dm(shard_root, "auto")
    assert dm.train_stream(0).spec.topology_plan is None  # no trainer: no network to ask
    module = torch.nn.Module()
    module.net = net
    dm.trainer = SimpleNamespace(global_step=0, current_epoch=0, accumulate_grad_batches=1, overfit_batches=0,
                                 global_rank=0, world_size=1, lightning_module=module)
    dm.setup("fit")
    stream = dm.train_dataloader().dataset
    assert stream.spec.topology_plan == net.plan_options()
    assert "topology_plan" in next(iter(stream))
    assert _dm(shard_root, None).train_stream(0).spec.topology_plan is None
    with pytest.raises(ValueError, match="plan_topology"):
        _dm(shard_root, "yes")
