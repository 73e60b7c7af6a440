import pickle

import pytest
import torch

from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
from amm_lightning.models.topology import TOPOLOGY_CACHE, TopologyPlan, build_plan, plan_topology

from model_helpers import make_batch, randomize_zero_init


def run(net, batch, **kw):
    return net(batch["vertices"], batch["vertex_mask"], batch["edge_index"], normals=batch["normals"],
               sample_posterior=False, **kw)


@pytest.fixture(scope="module")
def batch(real_meshes):
    return make_batch([real_meshes["RiggedFigure"], real_meshes["greenman"]], T=16)


def _plan_for(net, batch):
    B, N = batch["vertex_mask"].shape
    return plan_topology(batch["edge_index"], B * N, vertex_mask=batch["vertex_mask"], **net.plan_options())


@pytest.mark.parametrize("impl", ["dense", "sparse"])
def test_plan_given_equals_plan_computed(batch, impl):
    """A plan built outside the network (as a loader worker does) gives the same output as
    the network's own planning, also after a pickle round trip (worker -> main process)."""
    torch.manual_seed(0)
    net = randomize_zero_init(DyMeshVAEFlex("tiny", plta_impl=impl, plta_block=64, min_tokens=0)).eval()
    plan = _plan_for(net, batch)
    assert isinstance(plan, TopologyPlan) and plan.mode == impl
    again = pickle.loads(pickle.dumps(plan))
    with torch.no_grad():
        ref = run(net, batch)
        a = run(net, batch, plan=plan)
        b = run(net, batch, plan=again)
        enc = net.encode(batch["vertices"], batch["vertex_mask"], batch["edge_index"], batch["normals"], plan=again)
        shape = net.encode_shape(batch["vertices"][:, 0], batch["vertex_mask"], batch["edge_index"], batch["normals"],
                                 plan=again)
    assert torch.equal(ref.traj_rec, a.traj_rec) and torch.equal(ref.traj_rec, b.traj_rec)
    assert torch.equal(enc.mu, ref.mu) and torch.equal(shape.v0_latent, ref.v0_latent)


def test_plan_holds_plain_data_only(batch):
    """Tensors, ints, strings and int tuples: nothing a DataLoader worker could not send."""
    net = DyMeshVAEFlex("tiny", plta_impl="sparse", plta_block=64)
    plan = _plan_for(net, batch)
    for name, value in vars(plan).items():
        assert isinstance(value, (torch.Tensor, int, str, bool, tuple, type(None))), name
        if isinstance(value, tuple):
            assert all(type(x) is int for x in value), name
    assert plan.to("cpu") is plan  # already there: no copy


def test_plan_crosses_dataloader_worker(batch):
    """Plans built in a DataLoader worker process arrive whole and drive the network."""
    net = randomize_zero_init(DyMeshVAEFlex("tiny", plta_impl="sparse", plta_block=64, min_tokens=0)).eval()
    opts = net.plan_options()

    def collate(items):
        b = dict(items[0])
        B, N = b["vertex_mask"].shape
        b["topology_plan"] = plan_topology(b["edge_index"], B * N, vertex_mask=b["vertex_mask"], **opts)
        return b

    loader = torch.utils.data.DataLoader([batch], batch_size=1, num_workers=1, collate_fn=collate)
    got = next(iter(loader))
    with torch.no_grad():
        assert torch.equal(run(net, got, plan=got["topology_plan"]).traj_rec, run(net, batch).traj_rec)


def test_lightning_moves_plan_with_batch(batch):
    from lightning.fabric.utilities.apply_func import move_data_to_device

    net = DyMeshVAEFlex("tiny")
    moved = move_data_to_device({"topology_plan": _plan_for(net, batch)}, torch.device("cpu"))
    assert isinstance(moved["topology_plan"], TopologyPlan)


def test_wrong_plan_is_a_clear_error(batch, real_meshes):
    net = DyMeshVAEFlex("tiny")
    B, N = batch["vertex_mask"].shape
    wrong_hop = plan_topology(batch["edge_index"], B * N, 2, batch["vertex_mask"])
    with pytest.raises(ValueError, match="l_hop=2, the network needs l_hop=4"):
        run(net, batch, plan=wrong_hop)
    other = make_batch([real_meshes["greenman"]])
    with pytest.raises(ValueError, match="another batch layout"):
        run(net, other, plan=_plan_for(net, batch))
    with pytest.raises(ValueError, match="num_slots"):
        plan_topology(batch["edge_index"], B * N + 1, 4, batch["vertex_mask"])
    with pytest.raises(ValueError, match="PLTA mode"):
        plan_topology(batch["edge_index"], B * N, 4, batch["vertex_mask"], mode="fast")


@pytest.mark.parametrize("mode", ["dense", "sparse"])
def test_cached_plan_equals_uncached(batch, mode):
    """Through TOPOLOGY_CACHE (per sample) or from the batch's bands (build_plan): one plan."""
    B, N = batch["vertex_mask"].shape
    TOPOLOGY_CACHE.clear()
    cached = plan_topology(batch["edge_index"], B * N, 4, batch["vertex_mask"], mode=mode, block_size=64)
    hits = TOPOLOGY_CACHE.hits
    again = plan_topology(batch["edge_index"], B * N, 4, batch["vertex_mask"], mode=mode, block_size=64)
    plain = plan_topology(batch["edge_index"], B * N, 4, batch["vertex_mask"], mode=mode, block_size=64, cache=None)
    assert TOPOLOGY_CACHE.hits == hits + B
    for p in (again, plain):
        for name, value in vars(cached).items():
            other = getattr(p, name)
            assert torch.equal(value, other) if isinstance(value, torch.Tensor) else value == other, name
    from amm_lightning.models.hop_bands import hop_bands

    direct = build_plan(hop_bands(batch["edge_index"], B * N, 4), batch["vertex_mask"], mode, 64)
    assert direct.mode == mode and direct.work == cached.work


def test_auto_policy_by_measured_cost():
    """"auto" picks dense when sparse work exceeds DENSE_WORK_RATIO of dense and the
    (B, N, N) bias fits the memory budget; sparse for large meshes / batches."""
    from amm_lightning.models.topology import DENSE_MAX_ELEMS, DENSE_WORK_RATIO, prefers_dense

    assert not prefers_dense(2, 4096, int(0.28 * 2 * 4096 ** 2))  # measured: sparse 0.53 s vs dense 0.71 s
    assert prefers_dense(2, 4096, int(0.5 * 2 * 4096 ** 2))
    assert not prefers_dense(1, 8192, 8192 ** 2)  # over the memory budget whatever the work
    assert not prefers_dense(1, 4096, int(0.9 * DENSE_WORK_RATIO * 4096 ** 2))
    assert prefers_dense(1, 4096, int(1.1 * DENSE_WORK_RATIO * 4096 ** 2))
    assert DENSE_MAX_ELEMS == 2 * 4096 ** 2


def test_auto_plan_on_real_mesh_is_dense(real_meshes):
    m = real_meshes["CesiumMan"]
    n = len(m["v"])
    plan = plan_topology(torch.from_numpy(m["edges"]), n, 4)
    assert plan.mode == "dense"  # sparse blocks would do 0.47 of the dense work
    r = real_meshes["robot"]  # many small parts: sparse work 0.07 of dense
    assert plan_topology(torch.from_numpy(r["edges"]), len(r["v"]), 4).mode == "sparse"
