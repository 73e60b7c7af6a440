"""Helpers shared by the model tests (imported as a plain module: pytest puts this folder on sys.path)."""

import torch


def make_batch(meshes, T=16, seed=0, pad_to=None):
    """Stack rest meshes into a padded batch with smooth random trajectories.
    Returns dict(vertices, vertex_mask, edge_index, normals, faces)."""
    g = torch.Generator().manual_seed(seed)
    B = len(meshes)
    N = pad_to or max(len(m["v"]) for m in meshes)
    Mf = max(len(m["f"]) for m in meshes)
    verts = torch.zeros(B, T, N, 3)
    mask = torch.zeros(B, N, dtype=torch.bool)
    normals = torch.zeros(B, N, 3)
    faces = torch.full((B, Mf, 3), -1, dtype=torch.long)
    edges = []
    for b, m in enumerate(meshes):
        n = len(m["v"])
        v0 = torch.from_numpy(m["v"])
        t = torch.linspace(0, 1, T)[:, None, None]
        w = torch.randn(1, n, 3, generator=g) * 0.05
        verts[b, :, :n] = v0 + torch.sin(3 * t + v0.sum(-1, keepdim=True)) * w - torch.sin(v0.sum(-1, keepdim=True)) * w
        mask[b, :n] = True
        normals[b, :n] = torch.from_numpy(m["normals"])
        faces[b, :len(m["f"])] = torch.from_numpy(m["f"])
        edges.append(torch.from_numpy(m["edges"]) + b * N)
    return dict(vertices=verts, vertex_mask=mask, edge_index=torch.cat(edges, 1), normals=normals, faces=faces)


def randomize_zero_init(net, std=0.05, seed=123):
    """Give the zero-initialised layers (head, residual output projections) random weights,
    so that tests comparing two code paths compare non-trivial outputs."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for lin in net.zero_init_layers():
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * std)
            lin.bias.copy_(torch.randn(lin.bias.shape, generator=g) * std)
    return net
