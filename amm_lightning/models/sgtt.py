"""SGTT: the Shape-Guided Text-to-Trajectory velocity network (paper Sec. "Shape-Guided
Text-to-Trajectory Model"), plain nn.Module. It predicts the rectified-flow velocity
v = Z - eps (see amm_lightning/flow) of the trajectory latents.

    z_t (B, C, n, 32)  noisy trajectory latent: C chunks of n tokens
    t (B,)             flow time, 1 = noise, 0 = data
    V0^n (B, n, 32)    deterministic shape latent of the rest pose (DyMeshVAE-Flex encoder)
    text (B, L, D)     frozen text-encoder token states (models/text_encoder.py), not a submodule
    -> v (B, C, n, 32)

    input:  x = Linear([z_t, V0^n])  (V0^n concatenated with each chunk's latent; paper: "the
            concatenated latent Z^n")                                   (B, C, n, W)
            c = t_emb (+ Linear-MLP(V0^n) per token: shape guidance in every block)   (B, 1, n|1, W)
            ctx = Linear(LayerNorm(text))                               (B, L, W)
    N_sgtt x block, each in order (AdaLN-Zero: shift/scale before, gate after, residual):
      (1) temporal self-attention across the C chunks of each token, RoPE over the chunk index
      (2) spatial self-attention across the n tokens of each chunk
      (3) MMDiT joint self-attention over [flattened C*n latent tokens ; L text tokens],
          separate qkv / q-k norms / output projections / modulation per stream
      (4) FFN (latent stream; the text stream has its own FFN)
    final: AdaLN -> Linear(W, 32)

Shape guidance switch (the paper calls Z^n "the concatenated latent" and conditions on V0^n:
concatenation at the input is the literal reading, guidance in every block an addition to measure):
    shape_guidance="input"       V0^n concatenated at the input only
    shape_guidance="every_block" V0^n added to every block's modulation condition (per token) only
    shape_guidance="both"        (default) both

Pooled text (``text_pooled``, off by default = the paper): SD3's MMDiT also adds a pooled text
vector to the timestep embedding, so the text reaches every AdaLN modulation directly and not
only through the joint attention: c = t_emb + MLP(masked mean of the normalised text states).
``text_tokens=False`` (with text_pooled; default on = the paper) hides the text states from the
joint attention, so the pooled vector is the text's only path (a measured diagnostic).
``text_pool`` says what is pooled: "layernorm" (default) averages the per-token LayerNormed states;
"sentence" averages the raw states and L2-normalises the mean (x sqrt(D): unit RMS per channel), the
sentence embedding a sentence-transformers encoder such as MiniLM was trained to place paraphrases
near each other with. ``pool_head`` is the map from the pooled vector to the width: "mlp" (default,
Linear-SiLU-Linear as SD3) or "linear", which an exported bundle gets when training fitted the MLP's
linear read-out over its training captions (models/text_readout.py: ``model.text_readout_ridge``).
``pool_calibration`` (set by export with the read-out) adds the buffers ``pool_center`` / ``pool_radius``:
at sampling, rows flagged by ``calibrate_text`` (the prompts, never the null) have their pooled embedding
moved out to the training captions' mean distance from their mean (text_readout.calibrate_pooled).

Token positions (``token_pos_bands`` > 0; 0 = the paper): each token's rest position (its FPS
vertex, token_pos (B, n, 3)) as Fourier features joins V0^n wherever V0^n goes. Why: a rigid
turn moves a token by (R_t - I) p, a function of its position p; V0^n carries p only loosely
(a linear read-out of the demo VAE's V0^n explains ~78% of its variance: bench/probe_shape_positions.py).
With positions the demo's SGTT makes the turns, twists and bends of its training shapes (32 frames:
45-49 of 63 right against 32-35; docs/BENCHMARKS.md).

Padding: token_mask (B, n), chunk_mask (B, C), text_mask (B, L), bool, True = real. Attention
uses key-padding masks; a sequence whose keys are all padding attends to everything instead
(finite garbage, never NaN) and padded positions are zeroed after every block, so a padded
batch gives each sample's own result and the output is 0 on padding.
Zero-init (all in ``initialize_weights``): every modulation and the output head start at 0, so a
fresh block is the identity and a fresh network predicts v = 0.
The last block's text stream stops after the joint attention's keys/values (as SD3): its text
output projection and FFN would feed nothing.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from amm_lightning.models.text_encoder import sentence_embedding
from amm_lightning.models.text_readout import calibrate_pooled

from .attention import MLP
from .embedding import FourierEmbed

SGTT_PRESETS: dict[str, dict] = {
    "tiny": dict(width=64, depth=2, heads=4, mlp_ratio=2.0),  # CPU tests
    "small": dict(width=256, depth=6, heads=4, mlp_ratio=4.0),
    "base": dict(width=512, depth=12, heads=8, mlp_ratio=4.0),  # paper: 12 blocks, width 512
    "large": dict(width=768, depth=16, heads=12, mlp_ratio=4.0),
}

SHAPE_GUIDANCE = ("input", "every_block", "both")
TEXT_POOLS = ("layernorm", "sentence")
POOL_HEADS = ("mlp", "linear")


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """AdaLN: x (1 + scale) + shift (fused multiply-add: these elementwise passes dominate on CPU)."""
    return torch.addcmul(shift, x, 1 + scale)


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal features of 1000 t (DiT uses integer steps 0..999; t in [0, 1] here). (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = 1000.0 * t.float()[:, None] * freqs[None]  # (B, half)
    return torch.cat([args.cos(), args.sin()], dim=-1)


class TimestepEmbedder(nn.Module):
    """t (B,) -> (B, W): sinusoidal features -> MLP."""

    def __init__(self, width: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(timestep_embedding(t, self.freq_dim).to(self.mlp[0].weight.dtype))


def rope_cos_sin(num_pos: int, head_dim: int, base: float, device) -> tuple[torch.Tensor, torch.Tensor]:
    """RoPE tables for positions 0..num_pos-1: cos, sin (num_pos, head_dim / 2), float32."""
    inv = base ** (-torch.arange(0, head_dim, 2, dtype=torch.float32, device=device) / head_dim)
    ang = torch.arange(num_pos, dtype=torch.float32, device=device)[:, None] * inv[None]  # (P, d/2)
    return ang.cos(), ang.sin()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (..., P, d) by position (half-split pairs); computed in float32."""
    x1, x2 = x.float().chunk(2, dim=-1)  # (..., P, d/2) each
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1).to(x.dtype)


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: torch.Tensor | None) -> torch.Tensor:
    """SDPA with a key-padding mask. q, k, v (S, H, L, d); key_mask (S, L) bool, True = real.

    A sequence with no real key at all attends to all keys (its outputs are padding and get
    zeroed by the caller): never an all-False softmax row, so never NaN. One key (a one-chunk
    latent's temporal attention): the softmax is exactly 1, so the output is v; q and k keep
    their (zero) gradients, as through the softmax, so no parameter goes unused under DDP."""
    if k.shape[-2] == 1:  # SDPA's CPU kernel pays per sequence: 2.7 -> 0.2 ms at 2 x 1,020 tokens
        return (v + 0.0 * (q * k).sum(-1, keepdim=True)).expand(*q.shape[:-1], v.shape[-1])
    if key_mask is None:
        return F.scaled_dot_product_attention(q, k, v)
    key_mask = key_mask | ~key_mask.any(dim=-1, keepdim=True)  # (S, L)
    if bool(key_mask.all()):
        return F.scaled_dot_product_attention(q, k, v)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask[:, None, None, :])


class QKV(nn.Module):
    """Linear to q, k, v with per-head RMS q/k norms (computed in float32: stable logits in bf16).
    ``with_q=False`` gives keys and values only (the last block's text stream)."""

    def __init__(self, width: int, heads: int, with_q: bool = True):
        super().__init__()
        self.heads, self.head_dim, self.with_q = heads, width // heads, with_q
        self.qkv = nn.Linear(width, (3 if with_q else 2) * width)
        if with_q:
            self.q_norm = nn.RMSNorm(self.head_dim, eps=1e-6)
        self.k_norm = nn.RMSNorm(self.head_dim, eps=1e-6)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
        # x (S, L, W) -> q (or None), k, v (S, H, L, d)
        S, L, _ = x.shape
        parts = self.qkv(x).view(S, L, -1, self.heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        v = parts[-1]
        k = self.k_norm(parts[-2].float()).to(v.dtype)
        q = self.q_norm(parts[0].float()).to(v.dtype) if self.with_q else None
        return q, k, v


def merge(o: torch.Tensor) -> torch.Tensor:
    # (S, H, L, d) -> (S, L, H*d)
    S, H, L, d = o.shape
    return o.transpose(1, 2).reshape(S, L, H * d)


class SelfAttention(nn.Module):
    """Self-attention over (S, L, W) sequences with a key-padding mask, optional RoPE."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.qkv = QKV(width, heads)
        self.proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None,
                rope: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        q, k, v = self.qkv(x)  # (S, H, L, d)
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        return self.proj(merge(attend(q, k, v, key_mask)))


class SGTTBlock(nn.Module):
    """Temporal attn -> spatial attn -> joint (MMDiT) attn -> FFN, each AdaLN-Zero modulated."""

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0, text_out: bool = True):
        super().__init__()
        self.text_out = text_out
        norm = lambda: nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)  # noqa: E731
        self.norm_t, self.attn_t = norm(), SelfAttention(width, heads)
        self.norm_s, self.attn_s = norm(), SelfAttention(width, heads)
        self.norm_jx, self.qkv_x, self.proj_x = norm(), QKV(width, heads), nn.Linear(width, width)
        self.norm_jc, self.qkv_c = norm(), QKV(width, heads, with_q=text_out)
        self.norm_f, self.mlp = norm(), MLP(width, mlp_ratio)
        if text_out:
            self.proj_c = nn.Linear(width, width)
            self.norm_fc, self.mlp_c = norm(), MLP(width, mlp_ratio)
        # latent: (shift, scale, gate) x (temporal, spatial, joint, ffn); text: (shift, scale[, gate]) x (joint[, ffn])
        self.mod_x = nn.Sequential(nn.SiLU(), nn.Linear(width, 12 * width))
        self.mod_c = nn.Sequential(nn.SiLU(), nn.Linear(width, (6 if text_out else 2) * width))

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, cond_x: torch.Tensor, cond_c: torch.Tensor,
                rope: tuple[torch.Tensor, torch.Tensor], token_mask: torch.Tensor, chunk_mask: torch.Tensor,
                text_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, C, n, W), ctx (B, L, W), cond_x (B, 1, n|1, W), cond_c (B, 1, W); masks (B, n), (B, C), (B, L)."""
        B, C, n, W = x.shape
        (sh_t, sc_t, g_t, sh_s, sc_s, g_s, sh_j, sc_j, g_j, sh_f, sc_f, g_f) = self.mod_x(cond_x).chunk(12, dim=-1)
        mc = self.mod_c(cond_c).chunk(6 if self.text_out else 2, dim=-1)  # each (B, 1, W)

        # (1) temporal: each token's C chunks form one sequence; RoPE over the chunk index
        h = modulate(self.norm_t(x), sh_t, sc_t).transpose(1, 2).reshape(B * n, C, W)  # (B n, C, W)
        km = chunk_mask[:, None, :].expand(B, n, C).reshape(B * n, C)
        h = self.attn_t(h, km, rope).view(B, n, C, W).transpose(1, 2)  # (B, C, n, W)
        x = torch.addcmul(x, g_t, h)

        # (2) spatial: the n tokens of each chunk
        h = modulate(self.norm_s(x), sh_s, sc_s).reshape(B * C, n, W)  # (B C, n, W)
        km = token_mask[:, None, :].expand(B, C, n).reshape(B * C, n)
        x = torch.addcmul(x, g_s, self.attn_s(h, km).view(B, C, n, W))

        # (3) joint: [latent tokens ; text tokens], one softmax, separate weights per stream
        hx = modulate(self.norm_jx(x), sh_j, sc_j).reshape(B, C * n, W)  # (B, C n, W)
        hc = modulate(self.norm_jc(ctx), mc[0], mc[1])  # (B, L, W)
        qx, kx, vx = self.qkv_x(hx)  # (B, H, C n, d)
        qc, kc, vc = self.qkv_c(hc)  # (B, H, L, d); qc is None in the last block
        km = torch.cat([(chunk_mask[:, :, None] & token_mask[:, None, :]).reshape(B, C * n), text_mask], dim=1)
        if self.text_out:
            o = merge(attend(torch.cat([qx, qc], 2), torch.cat([kx, kc], 2), torch.cat([vx, vc], 2), km))
            ox, oc = o[:, :C * n], o[:, C * n:]  # (B, C n, W), (B, L, W)
            ctx = torch.addcmul(ctx, mc[2], self.proj_c(oc))
        else:  # last block: text only provides keys/values
            ox = merge(attend(qx, torch.cat([kx, kc], 2), torch.cat([vx, vc], 2), km))
        x = torch.addcmul(x, g_j, self.proj_x(ox).view(B, C, n, W))

        # (4) FFN per stream
        x = torch.addcmul(x, g_f, self.mlp(modulate(self.norm_f(x), sh_f, sc_f)))
        if self.text_out:
            ctx = torch.addcmul(ctx, mc[5], self.mlp_c(modulate(self.norm_fc(ctx), mc[3], mc[4])))

        # keep padding at exactly 0 (finite, and no garbage carried into the next block)
        real = chunk_mask[:, :, None, None] & token_mask[:, None, :, None]  # (B, C, n, 1)
        x = torch.where(real, x, torch.zeros((), dtype=x.dtype, device=x.device))
        ctx = torch.where(text_mask[:, :, None], ctx, torch.zeros((), dtype=ctx.dtype, device=ctx.device))
        return x, ctx


class FinalLayer(nn.Module):
    """AdaLN (shift, scale) -> Linear to the latent channels."""

    def __init__(self, width: int, out_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mod = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.linear = nn.Linear(width, out_dim)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        shift, scale = self.mod(cond).chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))


@dataclass
class SGTTConfig:
    """Every switch of the SGTT (module docstring). ``shape_dim`` None means latent_dim (filled
    in at construction, as are the checks). A bundle's ``net.kwargs`` (and a Hydra ``net:``
    block) is a subset of these fields; bundles/registry.py admits exactly these names, typed by the
    annotations below. The presets (SGTT_PRESETS) are sizes: ``SGTTConfig.from_preset``."""

    latent_dim: int = 32
    width: int = 512
    depth: int = 12
    heads: int = 8
    text_dim: int = 384
    mlp_ratio: float = 4.0
    shape_dim: int | None = None
    shape_guidance: str = "both"
    rope_base: float = 10000.0
    grad_checkpoint: bool = False
    text_pooled: bool = False
    text_tokens: bool = True
    text_pool: str = "layernorm"
    pool_head: str = "mlp"
    pool_calibration: bool = False
    token_pos_bands: int = 0

    def __post_init__(self):
        if self.shape_guidance not in SHAPE_GUIDANCE:
            raise ValueError(f"SGTT: shape_guidance must be one of {SHAPE_GUIDANCE}, got {self.shape_guidance!r}")
        if self.width % self.heads or (self.width // self.heads) % 2:
            raise ValueError(f"SGTT: width {self.width} must split into {self.heads} heads of even size (RoPE)")
        if not self.text_tokens and not self.text_pooled:
            raise ValueError("SGTT: text_tokens=False needs text_pooled=True (else the text reaches nothing)")
        if self.text_pool not in TEXT_POOLS:
            raise ValueError(f"SGTT: text_pool must be one of {TEXT_POOLS}, got {self.text_pool!r}")
        if self.pool_head not in POOL_HEADS:
            raise ValueError(f"SGTT: pool_head must be one of {POOL_HEADS}, got {self.pool_head!r}")
        if self.pool_calibration and not self.text_pooled:
            raise ValueError("SGTT: pool_calibration needs the pooled text path (text_pooled=True)")
        if isinstance(self.token_pos_bands, bool) or int(self.token_pos_bands) != self.token_pos_bands \
                or self.token_pos_bands < 0:
            raise ValueError(f"SGTT: token_pos_bands must be a whole number >= 0, got {self.token_pos_bands!r}")
        self.shape_dim = self.shape_dim or self.latent_dim
        self.mlp_ratio = float(self.mlp_ratio)
        self.token_pos_bands = int(self.token_pos_bands)

    @classmethod
    def from_preset(cls, name: str, **overrides) -> "SGTTConfig":
        if name not in SGTT_PRESETS:
            raise ValueError(f"unknown SGTT preset {name!r}; expected one of {sorted(SGTT_PRESETS)}")
        return cls(**{**SGTT_PRESETS[name], **overrides})

    @classmethod
    def from_dict(cls, d: dict) -> "SGTTConfig":
        """A bundle's ``net.kwargs`` / a Hydra ``net:`` block (minus ``_target_``) -> config."""
        return cls(**d)

    def to_dict(self) -> dict:
        """Every field as plain JSON: ``from_dict(to_dict())`` builds the same network."""
        return asdict(self)


class SGTT(nn.Module):
    """The velocity network v_theta(Z_t; V0^n, c_text, t)."""

    config_class = SGTTConfig  # bundles/registry.py: the keywords a bundle may pass are its fields

    def __init__(self, config: SGTTConfig | None = None, **kwargs):
        """``SGTT(SGTTConfig(...))`` or the keywords (Hydra, bundles): ``SGTT(width=64, depth=2)``."""
        super().__init__()
        if config is not None and kwargs:
            raise TypeError(f"SGTT: pass an SGTTConfig or keywords, not both ({sorted(kwargs)})")
        cfg = self.cfg = config if config is not None else SGTTConfig(**kwargs)
        self.latent_dim, self.width, self.depth, self.heads = cfg.latent_dim, cfg.width, cfg.depth, cfg.heads
        self.text_dim, self.shape_dim, self.mlp_ratio = cfg.text_dim, cfg.shape_dim, cfg.mlp_ratio
        self.shape_guidance, self.rope_base = cfg.shape_guidance, cfg.rope_base
        self.grad_checkpoint = cfg.grad_checkpoint  # may be switched on a built network
        self.shape_at_input = cfg.shape_guidance in ("input", "both")
        self.shape_in_blocks = cfg.shape_guidance in ("every_block", "both")
        width, text_dim = cfg.width, cfg.text_dim
        self.pos_embed = FourierEmbed(3, cfg.token_pos_bands) if cfg.token_pos_bands else None
        shape_in = self.shape_dim + (self.pos_embed.out_dim if self.pos_embed is not None else 0)

        self.x_embed = nn.Linear(cfg.latent_dim + (shape_in if self.shape_at_input else 0), width)
        self.t_embed = TimestepEmbedder(width)
        if self.shape_in_blocks:
            self.shape_embed = nn.Sequential(nn.Linear(shape_in, width), nn.SiLU(), nn.Linear(width, width))
        self.text_norm = nn.LayerNorm(text_dim, elementwise_affine=False, eps=1e-6)  # encoders differ in scale
        self.text_embed = nn.Linear(text_dim, width)
        self.text_pooled, self.text_tokens, self.text_pool = cfg.text_pooled, cfg.text_tokens, cfg.text_pool
        if cfg.text_pooled:
            self.pool_embed = (nn.Linear(text_dim, width) if cfg.pool_head == "linear" else
                               nn.Sequential(nn.Linear(text_dim, width), nn.SiLU(), nn.Linear(width, width)))
        if cfg.pool_calibration:  # filled by export (bundles/sgtt.py); radius 0 leaves every prompt as it is
            self.register_buffer("pool_center", torch.zeros(width))
            self.register_buffer("pool_radius", torch.zeros(()))
        self.blocks = nn.ModuleList(SGTTBlock(width, cfg.heads, cfg.mlp_ratio, text_out=i < cfg.depth - 1)
                                    for i in range(cfg.depth))
        self.final = FinalLayer(width, cfg.latent_dim)
        self.initialize_weights()

    @classmethod
    def from_preset(cls, name: str, **overrides) -> "SGTT":
        return cls(SGTTConfig.from_preset(name, **overrides))

    def pool_text(self, text: torch.Tensor, text_n: torch.Tensor, text_mask: torch.Tensor) -> torch.Tensor:
        """Masked mean of the text states (B, L, D) -> (B, D); a caption with no real token gives 0."""
        if self.text_pool == "sentence":  # the encoder's sentence embedding, unit RMS per channel
            return sentence_embedding(text, text_mask).to(text.dtype) * math.sqrt(text.shape[-1])
        m = text_mask[:, :, None].to(text_n.dtype)
        return (text_n * m).sum(1) / m.sum(1).clamp(min=1.0)

    def config(self) -> dict:
        """The constructor keywords (JSON values): ``SGTT(**net.config())`` rebuilds the architecture."""
        return dict(self.cfg.to_dict(), grad_checkpoint=self.grad_checkpoint)

    def initialize_weights(self) -> None:
        """DiT init: Xavier linears, N(0, 0.02) timestep MLP, and every AdaLN modulation and the
        output head at zero (fresh blocks are the identity, a fresh network outputs 0)."""
        if self.x_embed.weight.is_meta:  # built to receive loaded weights (bundle.py): nothing to fill,
            return  # and normal_ on meta tensors imports torch._dynamo (~1 s on the sampling path)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        for lin in (self.t_embed.mlp[0], self.t_embed.mlp[2]):
            nn.init.normal_(lin.weight, std=0.02)
        zero = [self.final.mod[-1], self.final.linear]
        for blk in self.blocks:
            zero += [blk.mod_x[-1], blk.mod_c[-1]]
        for lin in zero:
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def _check(self, z_t, t, shape_latent, text, token_mask, chunk_mask, text_mask, token_pos):
        if z_t.dim() != 4 or z_t.shape[-1] != self.latent_dim:
            raise ValueError(f"SGTT: z_t must be (B, C, n, {self.latent_dim}), got {tuple(z_t.shape)}")
        B, C, n, _ = z_t.shape
        if self.pos_embed is not None and token_pos is None:
            raise ValueError("SGTT: this network (token_pos_bands > 0) needs token_pos (B, n, 3): the rest "
                             "position of each token (latents encoded before token positions were stored "
                             "lack them: re-encode with python -m amm_lightning.encode_latents)")
        want = {"t": (t, (B,)), "shape_latent": (shape_latent, (B, n, self.shape_dim)),
                "token_mask": (token_mask, (B, n)), "chunk_mask": (chunk_mask, (B, C)),
                "token_pos": (token_pos if self.pos_embed is not None else None, (B, n, 3))}
        if text.dim() != 3 or text.shape[0] != B or text.shape[2] != self.text_dim:
            raise ValueError(f"SGTT: text must be (B={B}, L, {self.text_dim}), got {tuple(text.shape)}")
        want["text_mask"] = (text_mask, (B, text.shape[1]))
        for name, (x, shape) in want.items():
            if x is not None and tuple(x.shape) != shape:
                raise ValueError(f"SGTT: {name} must be {shape}, got {tuple(x.shape)}")

    def forward(self, z_t: torch.Tensor, t: torch.Tensor, shape_latent: torch.Tensor, text: torch.Tensor,
                token_mask: torch.Tensor | None = None, chunk_mask: torch.Tensor | None = None,
                text_mask: torch.Tensor | None = None, token_pos: torch.Tensor | None = None,
                calibrate_text: torch.Tensor | None = None) -> torch.Tensor:
        """z_t (B, C, n, 32), t (B,), shape_latent (B, n, 32), text (B, L, D) -> v (B, C, n, 32).
        token_pos (B, n, 3): the tokens' rest positions (needed with token_pos_bands > 0, else unused).
        calibrate_text (B,) bool: the rows whose pooled text is calibrated (needs pool_calibration)."""
        t = t.expand(z_t.shape[0]) if t.dim() == 0 else t
        if calibrate_text is not None and (not self.cfg.pool_calibration or tuple(calibrate_text.shape) != t.shape):
            raise ValueError(f"SGTT: calibrate_text needs pool_calibration=True and shape ({z_t.shape[0]},), got "
                             f"pool_calibration={self.cfg.pool_calibration}, {tuple(calibrate_text.shape)}")
        self._check(z_t, t, shape_latent, text, token_mask, chunk_mask, text_mask, token_pos)
        B, C, n, _ = z_t.shape
        dev = z_t.device
        token_mask = torch.ones(B, n, dtype=torch.bool, device=dev) if token_mask is None else token_mask.bool()
        chunk_mask = torch.ones(B, C, dtype=torch.bool, device=dev) if chunk_mask is None else chunk_mask.bool()
        text_mask = (torch.ones(B, text.shape[1], dtype=torch.bool, device=dev) if text_mask is None
                     else text_mask.bool())
        L_used = int(text_mask.any(0).nonzero().max()) + 1 if bool(text_mask.any()) else 1
        if L_used < text.shape[1]:  # drop trailing columns that are padding in every sample (same result)
            text, text_mask = text[:, :L_used], text_mask[:, :L_used]
        real = chunk_mask[:, :, None, None] & token_mask[:, None, :, None]  # (B, C, n, 1)
        zero = torch.zeros((), dtype=z_t.dtype, device=dev)
        z_t = torch.where(real, z_t, zero)  # padding may hold anything (even NaN) on input
        shape_latent = torch.where(token_mask[:, :, None], shape_latent, zero.to(shape_latent.dtype))
        if self.pos_embed is not None:  # V0^n with the tokens' positions: (B, n, 32 + 3 (1 + 2 bands))
            pos = torch.where(token_mask[:, :, None], token_pos.to(shape_latent.dtype), zero.to(shape_latent.dtype))
            shape_latent = torch.cat([shape_latent, self.pos_embed(pos.float()).to(shape_latent.dtype)], dim=-1)
        text = torch.where(text_mask[:, :, None], text, torch.zeros((), dtype=text.dtype, device=dev))

        if self.shape_at_input:  # V0^n joins every chunk's latent: (B, C, n, 32 + 32)
            x = torch.cat([z_t, shape_latent[:, None].expand(B, C, n, -1).to(z_t.dtype)], dim=-1)
        else:
            x = z_t
        x = torch.where(real, self.x_embed(x), zero.to(self.x_embed.weight.dtype))  # (B, C, n, W)
        temb = self.t_embed(t)  # (B, W)
        text_n = self.text_norm(text)  # (B, L, D)
        if self.text_pooled:  # masked mean over the real text tokens -> (B, D) -> (B, W)
            pooled = self.pool_embed(self.pool_text(text, text_n, text_mask).to(temb.dtype))
            if calibrate_text is not None:
                pooled = calibrate_pooled(pooled, self.pool_center, self.pool_radius, calibrate_text)
            temb = temb + pooled
        cond_x = temb[:, None, None, :]  # (B, 1, 1, W)
        if self.shape_in_blocks:
            cond_x = cond_x + self.shape_embed(shape_latent.to(temb.dtype))[:, None]  # (B, 1, n, W)
        cond_c = temb[:, None, :]  # (B, 1, W)
        ctx = self.text_embed(text_n)  # (B, L, W)
        ctx = torch.where(text_mask[:, :, None], ctx, torch.zeros((), dtype=ctx.dtype, device=dev))
        rope = rope_cos_sin(C, self.width // self.heads, self.rope_base, dev)

        if not self.text_tokens:  # the joint attention sees no text keys: the pooled path alone
            text_mask = torch.zeros_like(text_mask)
        for blk in self.blocks:
            args = (x, ctx, cond_x, cond_c, rope, token_mask, chunk_mask, text_mask)
            if self.grad_checkpoint and self.training and torch.is_grad_enabled():
                x, ctx = checkpoint(blk, *args, use_reentrant=False)
            else:
                x, ctx = blk(*args)
        v = self.final(x, cond_x)  # (B, C, n, 32)
        return torch.where(real, v, torch.zeros((), dtype=v.dtype, device=dev))

    def extra_repr(self) -> str:
        return (f"latent_dim={self.latent_dim}, width={self.width}, depth={self.depth}, heads={self.heads}, "
                f"text_dim={self.text_dim}, shape_guidance={self.shape_guidance!r}, text_pooled={self.text_pooled}, "
                f"token_pos_bands={self.cfg.token_pos_bands}")
