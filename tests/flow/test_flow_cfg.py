"""Classifier-free guidance: dropout and the one-call guided velocity."""

import torch

from amm_lightning.flow import cfg_dropout, guided_velocity


class CountingNet(torch.nn.Module):
    """Velocity depends on text (masked mean), shape latent and t; counts calls."""

    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, z_t, t, shape_latent=None, text=None, token_mask=None, chunk_mask=None, text_mask=None):
        self.calls += 1
        m = text_mask.float().unsqueeze(-1)
        pooled = (text * m).sum(1) / m.sum(1).clamp_min(1)  # (B, D)
        return z_t * t.view(-1, 1, 1, 1) + pooled[:, None, None, :4] + shape_latent[:, None, :, :]


def _inputs(B=3, L=5, D=8):
    g = torch.Generator().manual_seed(0)
    z = torch.randn(B, 2, 6, 4, generator=g)
    shape = torch.randn(B, 6, 4, generator=g)
    text = torch.randn(B, L, D, generator=g)
    mask = torch.ones(B, L, dtype=torch.bool)
    null, null_mask = torch.zeros(1, 2, D), torch.ones(1, 2, dtype=torch.bool)  # shorter than L
    return z, shape, text, mask, null, null_mask


def test_scale_one_equals_conditional_and_one_call():
    z, shape, text, mask, null, null_mask = _inputs()
    net, t = CountingNet(), torch.full((3,), 0.4)
    v = guided_velocity(net, z, t, text, mask, null, null_mask, scale=1.0, shape_latent=shape)
    assert net.calls == 1
    v_c = net(z, t, shape_latent=shape, text=text, text_mask=mask)
    torch.testing.assert_close(v, v_c)


def test_guidance_formula():
    z, shape, text, mask, null, null_mask = _inputs()
    net, t = CountingNet(), torch.full((3,), 0.7)
    v = guided_velocity(net, z, t, text, mask, null, null_mask, scale=3.0, shape_latent=shape)
    v_c = net(z, t, shape_latent=shape, text=text, text_mask=mask)
    v_u = net(z, t, shape_latent=shape, text=null.expand(3, -1, -1), text_mask=null_mask.expand(3, -1))
    torch.testing.assert_close(v, v_u + 3.0 * (v_c - v_u))
    torch.testing.assert_close(guided_velocity(net, z, t, text, mask, null, null_mask, scale=0.0,
                                               shape_latent=shape), v_u)


class BatchNet(CountingNet):
    """CountingNet that also records the batch size of every call."""

    def forward(self, z_t, t, **kw):
        self.batches = getattr(self, "batches", []) + [z_t.shape[0]]
        return super().forward(z_t, t, **kw)


def test_guidance_interval_conditional_alone_above_max_t():
    """max_t: for t > max_t the velocity is the conditional one, from one call on the B
    conditional samples only (half the work); at t <= max_t the guided formula; t = max_t is
    guided; per-sample t on both sides of it mixes the two exactly."""
    z, shape, text, mask, null, null_mask = _inputs()
    net = BatchNet()
    ref = CountingNet()

    def branches(t):
        v_c = ref(z, t, shape_latent=shape, text=text, text_mask=mask)
        v_u = ref(z, t, shape_latent=shape, text=null.expand(3, -1, -1), text_mask=null_mask.expand(3, -1))
        return v_c, v_u

    t_hi = torch.full((3,), 0.9)
    v = guided_velocity(net, z, t_hi, text, mask, null, null_mask, scale=3.0, max_t=0.8, shape_latent=shape)
    assert net.batches == [3]  # one call, the conditional batch alone
    torch.testing.assert_close(v, branches(t_hi)[0])
    for t in (torch.full((3,), 0.8), torch.full((3,), 0.2)):
        v = guided_velocity(net, z, t, text, mask, null, null_mask, scale=3.0, max_t=0.8, shape_latent=shape)
        v_c, v_u = branches(t)
        torch.testing.assert_close(v, v_u + 3.0 * (v_c - v_u))
    assert net.batches[1:] == [6, 6]
    t_mix = torch.tensor([0.95, 0.5, 0.81])
    v = guided_velocity(net, z, t_mix, text, mask, null, null_mask, scale=3.0, max_t=0.8, shape_latent=shape)
    v_c, v_u = branches(t_mix)
    want = torch.stack([v_c[0], (v_u + 3.0 * (v_c - v_u))[1], v_c[2]])
    torch.testing.assert_close(v, want)
    # the default (1.0) is the paper's: guided at every t, even t = 1
    one = torch.ones(3)
    v_c, v_u = branches(one)
    torch.testing.assert_close(guided_velocity(net, z, one, text, mask, null, null_mask, scale=3.0,
                                               shape_latent=shape), v_u + 3.0 * (v_c - v_u))


def test_cfg_dropout_rate_and_seed():
    B, L, D = 4000, 3, 2
    text, mask = torch.ones(B, L, D), torch.ones(B, L, dtype=torch.bool)
    null, null_mask = torch.zeros(1, 4, D), torch.tensor([[True, True, False, False]])
    tok, m, dropped = cfg_dropout(text, mask, null, null_mask, p=0.1, generator=torch.Generator().manual_seed(0))
    assert tok.shape == (B, 4, D) and m.shape == (B, 4)
    assert abs(dropped.float().mean().item() - 0.1) < 0.02
    assert (tok[dropped] == 0).all() and (tok[~dropped][:, :3] == 1).all()
    assert torch.equal(m[dropped][0], null_mask[0]) and not m[~dropped][:, 3].any()
    _, _, again = cfg_dropout(text, mask, null, null_mask, p=0.1, generator=torch.Generator().manual_seed(0))
    assert torch.equal(dropped, again)
    _, _, none = cfg_dropout(text, mask, null, null_mask, p=0.0)
    assert not none.any()


def test_guided_velocity_with_sgtt_matches_separate_calls():
    # The real network, a padded token mask and text/null of different real lengths: the one
    # batched call gives exactly the two separate branches.
    from amm_lightning.models.sgtt import SGTT

    torch.manual_seed(0)
    net = SGTT.from_preset("tiny", text_dim=8).eval()
    with torch.no_grad():
        for blk in net.blocks:
            blk.mod_x[-1].weight.normal_(std=0.05)
            blk.mod_c[-1].weight.normal_(std=0.05)
        net.final.linear.weight.normal_(std=0.05)
    g = torch.Generator().manual_seed(1)
    z, shape = torch.randn(2, 3, 5, 32, generator=g), torch.randn(2, 5, 32, generator=g)
    tm = torch.tensor([[True] * 5, [True] * 3 + [False] * 2])
    text, mask = torch.randn(2, 6, 8, generator=g), torch.tensor([[True] * 6, [True] * 2 + [False] * 4])
    null, null_mask = torch.zeros(1, 1, 8), torch.ones(1, 1, dtype=torch.bool)
    t = torch.tensor([0.3, 0.8])
    with torch.no_grad():
        v = guided_velocity(net, z, t, text, mask, null, null_mask, scale=3.0, shape_latent=shape, token_mask=tm)
        v_c = net(z, t, shape, text, token_mask=tm, text_mask=mask)
        v_u = net(z, t, shape, null.expand(2, -1, -1), token_mask=tm, text_mask=null_mask.expand(2, -1))
    torch.testing.assert_close(v, v_u + 3.0 * (v_c - v_u), atol=1e-5, rtol=1e-4)


def test_calibrate_text_flags_the_conditional_rows_only():
    """guided_velocity(calibrate_text=True) tells the model which rows are prompts (True) and which the null
    (False), in the batched call and in the conditional-only one; without it the model gets no such keyword."""
    seen = []

    class Flagged(CountingNet):
        def forward(self, z_t, t, calibrate_text=None, **kw):
            seen.append(None if calibrate_text is None else calibrate_text.tolist())
            return super().forward(z_t, t, **kw)

    z, shape, text, mask, null, null_mask = _inputs(B=2)
    net = Flagged()
    guided_velocity(net, z, torch.full((2,), 0.5), text, mask, null, null_mask, scale=3.0, calibrate_text=True,
                    shape_latent=shape)
    guided_velocity(net, z, torch.full((2,), 0.9), text, mask, null, null_mask, scale=3.0, max_t=0.8,
                    calibrate_text=True, shape_latent=shape)
    guided_velocity(net, z, torch.full((2,), 0.5), text, mask, null, null_mask, scale=3.0, shape_latent=shape)
    assert seen == [[True, True, False, False], [True, True], None]
