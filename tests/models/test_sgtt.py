"""SGTT velocity network: padding invariance, zero-init identity, NaN safety, chunks, bf16, grads."""

import pytest
import torch

from amm_lightning.models.sgtt import SGTT, SGTT_PRESETS

D_TEXT = 24


def _net(**kw):
    torch.manual_seed(0)
    net = SGTT.from_preset("tiny", text_dim=D_TEXT, **kw)
    _perturb_zero_init(net)
    return net.eval()


def _perturb_zero_init(net, std=0.05):
    # Fresh zero-init makes every block the identity and the output 0; give the zero-initialised
    # layers random weights so the tests see the whole computation.
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for blk in net.blocks:
            for lin in (blk.mod_x[-1], blk.mod_c[-1]):
                lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * std)
                lin.bias.copy_(torch.randn(lin.bias.shape, generator=g) * std)
        for lin in (net.final.mod[-1], net.final.linear):
            lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * std)


def _sample(C, n, L, seed):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(1, C, n, 32, generator=g), torch.rand(1, generator=g),
            torch.randn(1, n, 32, generator=g), torch.randn(1, L, D_TEXT, generator=g))


@pytest.mark.parametrize("guidance,pooled", [("both", False), ("input", False), ("every_block", False),
                                             ("both", True), ("both", "sentence")])
def test_padded_batch_equals_each_sample_alone(guidance, pooled):
    net = _net(shape_guidance=guidance, text_pooled=bool(pooled),
               text_pool="sentence" if pooled == "sentence" else "layernorm")
    sizes = [(2, 7, 5), (1, 4, 3), (3, 5, 6)]  # (chunks, tokens, text length) per sample
    samples = [_sample(*s, seed=i) for i, s in enumerate(sizes)]
    Cm, nm, Lm = (max(s[i] for s in sizes) for i in range(3))
    Lm += 3  # trailing text columns that are padding in every sample (the network trims them)
    B = len(sizes)
    z = torch.full((B, Cm, nm, 32), float("nan"))  # padding holds garbage, even NaN
    shape = torch.full((B, nm, 32), 7.0)
    text = torch.full((B, Lm, D_TEXT), -3.0)
    t = torch.zeros(B)
    tm, cm, xm = (torch.zeros(B, k, dtype=torch.bool) for k in (nm, Cm, Lm))
    for b, ((C, n, L), (zs, ts, ss, xs)) in enumerate(zip(sizes, samples)):
        z[b, :C, :n], t[b], shape[b, :n], text[b, :L] = zs[0], ts[0], ss[0], xs[0]
        tm[b, :n], cm[b, :C], xm[b, :L] = True, True, True
    with torch.no_grad():
        v = net(z, t, shape, text, token_mask=tm, chunk_mask=cm, text_mask=xm)
        assert torch.isfinite(v).all()
        for b, ((C, n, L), (zs, ts, ss, xs)) in enumerate(zip(sizes, samples)):
            alone = net(zs, ts, ss, xs)
            torch.testing.assert_close(v[b, :C, :n], alone[0], atol=2e-5, rtol=1e-4)
            assert (v[b, C:] == 0).all() and (v[b, :, n:] == 0).all()


def test_fresh_blocks_are_identity_and_output_zero():
    torch.manual_seed(0)
    net = SGTT.from_preset("tiny", text_dim=D_TEXT)
    zs, ts, ss, xs = _sample(2, 6, 4, seed=3)
    x = torch.randn(1, 2, 6, net.width)
    ctx = torch.randn(1, 4, net.width)
    cond_x = torch.randn(1, 1, 6, net.width)
    cond_c = torch.randn(1, 1, net.width)
    from amm_lightning.models.sgtt import rope_cos_sin
    rope = rope_cos_sin(2, net.width // net.heads, 10000.0, "cpu")
    masks = (torch.ones(1, 6, dtype=torch.bool), torch.ones(1, 2, dtype=torch.bool), torch.ones(1, 4, dtype=torch.bool))
    for blk in net.blocks:
        x2, ctx2 = blk(x, ctx, cond_x, cond_c, rope, *masks)
        assert torch.equal(x2, x) and torch.equal(ctx2, ctx)
    assert (net(zs, ts, ss, xs) == 0).all()


def test_no_nan_with_fully_padded_rows():
    net = _net()
    B, C, n, L = 3, 2, 5, 4
    z, shape, text = torch.randn(B, C, n, 32), torch.randn(B, n, 32), torch.randn(B, L, D_TEXT)
    tm = torch.ones(B, n, dtype=torch.bool)
    cm = torch.ones(B, C, dtype=torch.bool)
    xm = torch.ones(B, L, dtype=torch.bool)
    xm[0] = False  # no text at all (a null condition may be empty)
    tm[1] = False  # a sample with no real token
    cm[2] = False  # a sample with no real chunk
    with torch.no_grad():
        v = net(z, torch.rand(B), shape, text, token_mask=tm, chunk_mask=cm, text_mask=xm)
    assert torch.isfinite(v).all()
    assert (v[1] == 0).all() and (v[2] == 0).all() and v[0].abs().sum() > 0


def test_any_number_of_chunks_and_rope_orders_chunks():
    net = _net()
    zs, ts, ss, xs = _sample(3, 6, 4, seed=5)  # 3 chunks = 48 frames, never a training length
    with torch.no_grad():
        v = net(zs, ts, ss, xs)
        assert v.shape == (1, 3, 6, 32) and torch.isfinite(v).all()
        # RoPE makes the network see chunk order: swapping chunks does not just swap outputs
        v_swapped = net(zs[:, [1, 0, 2]], ts, ss, xs)
    assert not torch.allclose(v_swapped[:, [1, 0, 2]], v, atol=1e-5)


def test_bf16_autocast_cpu():
    net = _net()
    zs, ts, ss, xs = _sample(2, 6, 4, seed=6)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        v = net(zs, ts, ss, xs, token_mask=torch.tensor([[True] * 5 + [False]]))
    assert torch.isfinite(v.float()).all()
    ref = net(zs, ts, ss, xs, token_mask=torch.tensor([[True] * 5 + [False]])).detach()
    assert (v.float() - ref).abs().max() < 0.1 * ref.abs().max() + 1e-3
    net.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):  # training under autocast: finite fp32 grads
        net(zs, ts, ss, xs).float().square().mean().backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 and torch.isfinite(p.grad).all()
               for p in net.parameters())


@pytest.mark.parametrize("ckpt,pooled", [(False, False), (True, False), (False, True)])
def test_gradient_reaches_every_parameter(ckpt, pooled):
    net = _net(grad_checkpoint=ckpt, text_pooled=pooled).train()
    zs, ts, ss, xs = _sample(2, 6, 4, seed=7)
    net(zs, ts, ss, xs).square().mean().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_pooled_text_reaches_the_modulation_without_attention():
    # text_pooled: the text changes the output even where the joint attention cannot carry it
    # (a text stream whose keys and values are zeroed); without it, such a network ignores the text.
    outs = {}
    for pooled in (False, True):
        net = _net(text_pooled=pooled)
        with torch.no_grad():
            for blk in net.blocks:
                kv = 2 * net.width  # the key and value rows of the text stream ([q,] k, v)
                blk.qkv_c.qkv.weight[-kv:].zero_()
                blk.qkv_c.qkv.bias[-kv:].zero_()
            zs, ts, ss, xs = _sample(2, 6, 4, seed=3)
            other = torch.randn(xs.shape, generator=torch.Generator().manual_seed(4))  # another caption
            outs[pooled] = (net(zs, ts, ss, xs) - net(zs, ts, ss, other)).abs().max().item()
    assert outs[False] < 1e-5 < 1e-3 < outs[True], outs


def test_text_tokens_off_leaves_the_pooled_text_alone():
    # text_tokens=False: the joint attention sees no text keys, so only the masked mean of the
    # text states matters: [a, b] and [a, b, a, b] have the same mean; with the tokens in the
    # joint attention the doubled keys change its weights.
    zs, ts, ss, xs = _sample(2, 6, 2, seed=5)
    twice = torch.cat([xs, xs], dim=1)  # (1, 4, D)
    gaps = {}
    for tokens in (True, False):
        net = _net(text_pooled=True, text_tokens=tokens)
        with torch.no_grad():
            gaps[tokens] = (net(zs, ts, ss, xs) - net(zs, ts, ss, twice)).abs().max().item()
            other = torch.randn(xs.shape, generator=torch.Generator().manual_seed(6))
            assert (net(zs, ts, ss, xs) - net(zs, ts, ss, other)).abs().max() > 1e-3  # the text still counts
    assert gaps[False] < 1e-5 < 1e-3 < gaps[True], gaps
    with pytest.raises(ValueError, match="text_pooled"):
        SGTT.from_preset("tiny", text_dim=D_TEXT, text_tokens=False)


def test_sentence_pool_is_the_normalised_mean_of_the_raw_states():
    # text_pool="sentence": the masked mean of the raw token states, L2-normalised, x sqrt(D) -- against
    # the formula; padding rows (even NaN) stay out, and an empty caption pools to 0. The "layernorm" pool
    # averages per-token LayerNormed states, so a caption whose tokens differ only in scale pools alike
    # there but not here.
    net = _net(text_pooled=True, text_pool="sentence")
    g = torch.Generator().manual_seed(7)
    text = torch.randn(2, 5, D_TEXT, generator=g)
    mask = torch.tensor([[True, True, True, False, False], [True] * 5])
    text[0, 3:] = float("nan")
    text_n = net.text_norm(torch.where(mask[..., None], text, torch.zeros(())))
    got = net.pool_text(torch.where(mask[..., None], text, torch.zeros(())), text_n, mask)
    for b, k in ((0, 3), (1, 5)):
        mean = text[b, :k].mean(0)
        torch.testing.assert_close(got[b], mean / mean.norm() * D_TEXT ** 0.5)
    empty = torch.zeros(1, 5, dtype=torch.bool)
    assert net.pool_text(torch.zeros(1, 5, D_TEXT), torch.zeros(1, 5, D_TEXT), empty).abs().max() == 0
    scaled = torch.stack([text[1, 0], 10 * text[1, 1]])[None]  # two tokens, one ten times louder
    two = torch.ones(1, 2, dtype=torch.bool)
    ln = _net(text_pooled=True)
    plain = text[1:, :2]

    def pools(m):  # (the louder caption's pool, the plain one's)
        return m.pool_text(scaled, m.text_norm(scaled), two), m.pool_text(plain, m.text_norm(plain), two)

    (a, b), (a_ln, b_ln) = pools(net), pools(ln)
    assert (a - b).abs().max() > 1e-2 and (a_ln - b_ln).abs().max() < 1e-4
    with pytest.raises(ValueError, match="text_pool"):
        SGTT.from_preset("tiny", text_dim=D_TEXT, text_pool="max")


def test_token_positions_reach_the_output_and_padding_stays_out():
    # token_pos_bands > 0: each token's rest position joins V0^n. The output depends on the
    # positions, a padded batch (NaN positions on padding) equals each sample alone, it trains
    # (gradients reach the position path), and a call without positions is refused.
    net = _net(token_pos_bands=3)
    sizes = [(2, 7, 5), (1, 4, 3)]
    samples = [_sample(*s, seed=10 + i) for i, s in enumerate(sizes)]
    pos = [torch.rand(1, n, 3, generator=torch.Generator().manual_seed(20 + i)) - 0.5
           for i, (_, n, _) in enumerate(sizes)]
    with torch.no_grad():
        zs, ts, ss, xs = samples[0]
        base = net(zs, ts, ss, xs, token_pos=pos[0])
        moved = net(zs, ts, ss, xs, token_pos=pos[0].roll(1, dims=1))  # same points, other tokens
        assert (base - moved).abs().max() > 1e-3
        B, Cm, nm, Lm = 2, 2, 7, 5
        z, shape, text = torch.zeros(B, Cm, nm, 32), torch.zeros(B, nm, 32), torch.zeros(B, Lm, D_TEXT)
        tp, t = torch.full((B, nm, 3), float("nan")), torch.zeros(B)
        tm, cm, xm = (torch.zeros(B, k, dtype=torch.bool) for k in (nm, Cm, Lm))
        for b, ((C, n, L), (zb, tb, sb, xb)) in enumerate(zip(sizes, samples)):
            z[b, :C, :n], t[b], shape[b, :n], text[b, :L], tp[b, :n] = zb[0], tb[0], sb[0], xb[0], pos[b][0]
            tm[b, :n], cm[b, :C], xm[b, :L] = True, True, True
        v = net(z, t, shape, text, token_mask=tm, chunk_mask=cm, text_mask=xm, token_pos=tp)
        assert torch.isfinite(v).all()
        for b, ((C, n, L), (zb, tb, sb, xb)) in enumerate(zip(sizes, samples)):
            torch.testing.assert_close(v[b, :C, :n], net(zb, tb, sb, xb, token_pos=pos[b])[0], atol=2e-5, rtol=1e-4)
    net.train()
    net(zs, ts, ss, xs, token_pos=pos[0]).square().mean().backward()
    assert net.x_embed.weight.grad[:, -net.pos_embed.out_dim:].abs().sum() > 0
    with pytest.raises(ValueError, match="token_pos"):
        net(zs, ts, ss, xs)
    with pytest.raises(ValueError, match="token_pos"):
        net(zs, ts, ss, xs, token_pos=pos[0][:, :3])
    with pytest.raises(ValueError, match="token_pos_bands"):
        SGTT.from_preset("tiny", text_dim=D_TEXT, token_pos_bands=-1)


def test_fresh_model_trains_output_head():
    torch.manual_seed(0)
    net = SGTT.from_preset("tiny", text_dim=D_TEXT)
    zs, ts, ss, xs = _sample(1, 6, 4, seed=8)
    (net(zs, ts, ss, xs) - 1).square().mean().backward()
    assert net.final.linear.weight.grad.abs().sum() > 0


def test_fresh_model_fits_a_fixed_batch():
    # From the zero-init start the whole stack learns: the flow loss on one fixed batch falls.
    from amm_lightning.flow import flow_loss, interpolate, velocity_target

    torch.manual_seed(0)
    net = SGTT.from_preset("tiny", text_dim=D_TEXT).train()
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    z, shape, text = torch.randn(2, 2, 8, 32, generator=g), torch.randn(2, 8, 32, generator=g), \
        torch.randn(2, 3, D_TEXT, generator=g)
    eps, t = torch.randn(z.shape, generator=g), torch.rand(2, generator=g)
    losses = []
    for _ in range(15):
        loss = flow_loss(net(interpolate(z, eps, t), t, shape, text), velocity_target(z, eps))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0], losses[::5]


def test_config_rebuilds_same_architecture():
    net = SGTT.from_preset("tiny", text_dim=D_TEXT, shape_guidance="input")
    import json
    again = SGTT(**json.loads(json.dumps(net.config())))
    assert again.load_state_dict(net.state_dict(), strict=True) is not None
    assert again.config() == net.config()


def test_presets_and_bad_inputs():
    assert SGTT_PRESETS["base"]["depth"] == 12 and SGTT_PRESETS["base"]["width"] == 512
    with pytest.raises(ValueError, match="preset"):
        SGTT.from_preset("huge")
    with pytest.raises(ValueError, match="shape_guidance"):
        SGTT.from_preset("tiny", shape_guidance="nowhere")
    net = SGTT.from_preset("tiny", text_dim=D_TEXT)
    zs, ts, ss, xs = _sample(1, 6, 4, seed=9)
    with pytest.raises(ValueError, match="shape_latent"):
        net(zs, ts, ss[:, :5], xs)
    with pytest.raises(ValueError, match="text"):
        net(zs, ts, ss, xs[..., :10])


@pytest.mark.parametrize("keys", [1, 2, 5, 8, 9, 40])
def test_attend_matches_sdpa_for_every_key_count(keys):
    """attend() takes a shortcut for one key (the softmax is 1: v itself, q and k zero gradients):
    the same values and gradients as SDPA with the same padding rule, masked or not, including a
    sequence with no real key (it attends to all)."""
    import torch.nn.functional as F

    from amm_lightning.models.sgtt import attend

    g = torch.Generator().manual_seed(keys)
    q, k, v = (torch.randn(6, 4, keys, 16, generator=g, dtype=torch.float64).requires_grad_() for _ in range(3))
    mask = torch.rand(6, keys, generator=g) > 0.4
    mask[0] = False
    for m in (mask, None, torch.ones(6, keys, dtype=torch.bool)):
        ref_mask = None if m is None else (m | ~m.any(-1, keepdim=True))[:, None, None, :]
        ref = F.scaled_dot_product_attention(q, k, v, attn_mask=ref_mask)
        out = attend(q, k, v, m)
        torch.testing.assert_close(out, ref)
        w = torch.randn(out.shape, generator=g, dtype=torch.float64)
        for a, b in zip(torch.autograd.grad((out * w).sum(), (q, k, v)),
                        torch.autograd.grad((ref * w).sum(), (q, k, v))):
            torch.testing.assert_close(a, b)


def test_one_chunk_latents_give_every_parameter_a_gradient():
    # a 16-frame latent is one chunk: the temporal attention's shortcut must still give its q / k
    # norms a (zero) gradient, as the softmax did, or DDP (find_unused_parameters=False) stops
    net = _net().train()
    zs, ts, ss, xs = _sample(1, 6, 4, seed=3)
    net(zs, ts, ss, xs).square().mean().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
