"""DyMeshVAE-Flex (paper Sec. "DyMeshVAE-Flex"), plain nn.Module.

    vertices (B, T, N, 3) -> V0 = vertices[:, 0], relative trajectory V_T = vertices - V0
    V_T -> overlapping 24-frame chunks (B, K, 24, N, 3)            [chunking.py]
    V0 (+ normals) -> Fourier PE -> linear -> 2 x PLTA block -> V0bar (B, N, C)   [embedding, plta]
    FPS on V0bar -> n = min(N, max(min_tokens, N/8)) tokens (or fps_count)   [fps.py]
    Sync cross-attention (map from V0bar, applied to V0bar and every chunk's PE(V_T))
    -> v0_latent (B, n, 32) deterministic, mu / logvar (B, K, n, 32)
    decode: 8 Sync self-attention blocks -> cross-attention with all N vertex features
    as queries -> linear head 24 x 3 per chunk -> TDGW blend -> (B, T, N, 3)

Ablation switches (paper Tab. ablation_hybrid / plta / chunk / normal_pe):
    chunking="chunk" | "holistic" (+ holistic_frames, width) ........ (a) Flex
    neighbourhood="plta" | "one_ring" (conference 1-ring mask) | "none"  (b) PLTA
    l_hop=0..5, gamma=0.3/0.5/0.7/1.0, gamma_learnable=True ........ Tab. plta
    normal_mode="enc2" | "enc1" | "enc3" | "none" ................... (c) V_nor
    tdgw=True | False ............................................. (d) TDGW

Where the implementation adds to the paper, a switch gives the paper's form (defaults:
what learned best, the additions on):
    plta_mlp ............ MLP after each PLTA attention (paper: attention + residual only)
    dec_cross_residual .. residual around the decoder's final cross-attention
    kl_head_norm / v0_latent_norm / out_head_norm .. LayerNorm before the KL head (mu,
                          logvar), the vertex-latent head and the output head
    fps_count | min_tokens + fps_ratio .. token-count rule: a fixed count, or
                          min(N, max(min_tokens, ratio N)) (paper: "1/8 of N"; min_tokens=0)
    global_affine ....... off (paper): besides the per-vertex offsets, the decoder predicts one
                          affine map per frame from its pooled token features and adds
                          (A_t - I) V0 + b_t, A_t = I + zero-init head: a motion every vertex
                          shares (translation, rigid turn, uniform stretch) is then 12 numbers
                          per frame instead of N x 3 offsets that must all agree (a spin
                          otherwise crumples; bench/vae_ladder.py measures it)
    mls_head ............ off (paper): the decoder also predicts each token's offsets and moves
                          them to the vertices by moving least squares over the mls_neighbours
                          nearest tokens (models/mls.py), exact for any affine motion
    chunk_role .......... off (paper): the decoder is told which chunk is the first (a learned
                          first / later embedding on its chunk tokens) and frame 0 is pinned to
                          the rest pose. Why: the first chunk's frame at local index L_O is
                          frame 0, always zero, and most training chunks are first chunks, so
                          without it the decoder returns every chunk to the rest pose there
                          (frames 16, 32, 48 of a long clip)
    logvar_init ......... bias of the posterior's log-variance at init (0: unit noise)
    traj_freq ........... 1 (paper): trajectory bands sin/cos(traj_freq 2^k pi x); offsets span [-1, 1],
                          where sin(pi x) folds back past |x| = 0.5 (large motions alias): 0.25 does not

Every switch is a field of ``DyMeshVAEConfig`` (sizes from PRESETS, checks, the bundle's JSON);
``DyMeshVAEFlex(config)`` or, as Hydra and bundles call it, ``DyMeshVAEFlex(preset=..., **fields)``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch
import torch.nn as nn
from torch.utils.checkpoint import checkpoint

from ..geometry import vertex_normals
from .attention import norm_linear
from .chunking import (CHUNK_SIZE, CHUNK_STRIDE, blend_holistic, num_chunks_for, split_chunks, split_holistic,
                       tdgw_blend)
from .embedding import PointEmbed, VertexEmbed
from .fps import farthest_point_sampling
from .hop_bands import HopBands, hop_bands
from .mls import mls_apply, mls_matrix, mls_weights
from .plta import PLTABlock
from .sync_attention import SyncCrossAttention, SyncDecodeCross, SyncSelfBlock
from .topology import DENSE_MAX_ELEMS, TopologyPlan, build_plan, plan_topology


PRESETS: dict[str, dict] = {
    "tiny": dict(width=32, num_heads=2, plta_heads=1, dec_blocks=2, mlp_ratio=2.0),
    "small": dict(width=128, num_heads=4, plta_heads=1, dec_blocks=4, mlp_ratio=4.0),
    "paper": dict(width=256, num_heads=8, plta_heads=1, dec_blocks=8, mlp_ratio=4.0),
}


def _norm_or_id(width: int, on: bool) -> nn.Module:
    return nn.LayerNorm(width) if on else nn.Identity()


@dataclass
class ShapeEncoding:
    """Everything the decoder needs from the rest pose (SGTT calls ``encode_shape``)."""

    v0_feat: torch.Tensor  # (B, N, C) PLTA output features (decoder queries)
    vertex_mask: torch.Tensor  # (B, N) bool
    token_idx: torch.Tensor  # (B, n) long, FPS picks (always valid vertices)
    token_mask: torch.Tensor  # (B, n) bool
    v0_latent: torch.Tensor | None = None  # (B, n, latent) deterministic shape latent
    rest: torch.Tensor | None = None  # (B, N, 3) rest-pose coordinates (the global affine map acts on them)


@dataclass
class EncoderOutput:
    shape: ShapeEncoding
    mu: torch.Tensor  # (B, K, n, latent)
    logvar: torch.Tensor  # (B, K, n, latent)
    chunk_mask: torch.Tensor  # (B, K) bool, chunks holding at least one valid frame
    num_frames: int


@dataclass
class VAEOutput:
    traj_rec: torch.Tensor  # (B, T, N, 3)
    vertices_rec: torch.Tensor  # (B, T, N, 3)
    mu: torch.Tensor  # (B, K, n, 32)
    logvar: torch.Tensor  # (B, K, n, 32)
    z: torch.Tensor  # (B, K, n, 32)
    v0_latent: torch.Tensor  # (B, n, 32)
    token_mask: torch.Tensor  # (B, n)
    token_idx: torch.Tensor | None = None  # (B, n)
    chunk_mask: torch.Tensor | None = None  # (B, K)


@dataclass
class DyMeshVAEConfig:
    """Every switch of DyMeshVAE-Flex (module docstring). The size fields (width, num_heads,
    plta_heads, dec_blocks, mlp_ratio) left None take the preset's value at construction;
    the checks run there too, so a config that exists is one the network can be built from.
    A bundle's ``net.kwargs`` (and a Hydra ``net:`` block) is a subset of these fields;
    bundles/registry.py admits exactly these names, typed by the annotations below. (``replace`` keeps
    the filled-in sizes: to change the preset, build a new config.)"""

    preset: str = "paper"
    width: int | None = None
    num_heads: int | None = None
    plta_heads: int | None = None
    dec_blocks: int | None = None
    mlp_ratio: float | None = None
    latent_dim: int = 32
    v0_bands: int = 8
    traj_bands: int = 10
    traj_freq: float = 1.0
    chunking: str = "chunk"
    chunk_size: int = CHUNK_SIZE
    chunk_stride: int = CHUNK_STRIDE
    holistic_frames: int = 64
    tdgw: bool = True
    normal_mode: str = "enc2"
    neighbourhood: str = "plta"
    plta_layers: int = 2
    plta_mlp: bool = True
    dec_cross_residual: bool = True
    kl_head_norm: bool = True
    v0_latent_norm: bool = True
    out_head_norm: bool = True
    l_hop: int = 4
    gamma: float = 0.5
    gamma_learnable: bool = False
    plta_impl: str = "auto"
    plta_block: int = 128
    plta_skip_far: bool = True
    plta_dense_max_elems: int = DENSE_MAX_ELEMS
    fps_ratio: float = 0.125
    fps_count: int | None = None
    min_tokens: int = 512
    global_affine: bool = False
    mls_head: bool = False
    chunk_role: bool = False
    mls_neighbours: int = 12
    logvar_init: float = 0.0
    grad_checkpoint: bool | str = False
    zero_init: str = "head"
    attn_max_elems: int = 1 << 26
    eps: float = 1e-9

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {list(PRESETS)}, got {self.preset!r}")
        for k, v in PRESETS[self.preset].items():
            if getattr(self, k) is None:
                setattr(self, k, v)
        self._check()
        self.min_tokens = int(self.min_tokens)

    def _check(self) -> None:
        if self.chunking not in ("chunk", "holistic"):
            raise ValueError(f"chunking must be 'chunk' or 'holistic', got {self.chunking!r}")
        if not self.gamma > 0:
            raise ValueError(f"gamma must be > 0 (band weight gamma^l), got {self.gamma!r}")
        if self.neighbourhood not in ("plta", "one_ring", "none"):
            raise ValueError(f"neighbourhood must be 'plta', 'one_ring' or 'none', got {self.neighbourhood!r}")
        for k in ("width", "num_heads", "plta_heads", "dec_blocks"):
            v = getattr(self, k)
            if not isinstance(v, int) or isinstance(v, bool) or v < (0 if k == "dec_blocks" else 1):
                raise ValueError(f"{k} must be a positive integer, got {v!r}")
        for k in ("num_heads", "plta_heads"):  # every head gets width / heads channels
            if self.width % getattr(self, k):
                raise ValueError(f"width={self.width} is not divisible by {k}={getattr(self, k)} (preset "
                                 f"{self.preset!r}; set width and {k} so that width % {k} == 0)")
        if self.fps_count is not None and int(self.fps_count) < 1:
            raise ValueError(f"fps_count must be >= 1 (or null for the ratio rule), got {self.fps_count!r}")
        if int(self.min_tokens) < 0 or not self.fps_ratio > 0:
            raise ValueError(f"need fps_ratio > 0 and min_tokens >= 0, got fps_ratio={self.fps_ratio!r}, "
                             f"min_tokens={self.min_tokens!r}")
        if isinstance(self.mls_neighbours, bool) or not isinstance(self.mls_neighbours, int) or self.mls_neighbours < 1:
            raise ValueError(f"mls_neighbours must be an integer >= 1 (tokens per vertex in the MLS fit), "
                             f"got {self.mls_neighbours!r}")
        if not (isinstance(self.traj_freq, (int, float)) and not isinstance(self.traj_freq, bool)
                and math.isfinite(self.traj_freq) and self.traj_freq > 0):
            raise ValueError(f"traj_freq must be a finite number > 0 (the trajectory bands' base frequency), "
                             f"got {self.traj_freq!r}")
        if self.zero_init not in ("head", "residual", "none"):
            raise ValueError(f"zero_init must be 'head', 'residual' or 'none', got {self.zero_init!r}")

    @classmethod
    def build(cls, config: "DyMeshVAEConfig | str | None" = None, **kwargs) -> "DyMeshVAEConfig":
        """What DyMeshVAEFlex accepts: a config, or (the old keywords) a preset name and/or fields."""
        if isinstance(config, cls):
            if kwargs:
                raise TypeError(f"DyMeshVAEFlex: pass a DyMeshVAEConfig or keywords, not both ({sorted(kwargs)})")
            return config
        return cls(**kwargs) if config is None else cls(preset=config, **kwargs)

    @classmethod
    def from_dict(cls, d: dict) -> "DyMeshVAEConfig":
        """A bundle's ``net.kwargs`` / a Hydra ``net:`` block (minus ``_target_``) -> config."""
        return cls(**d)

    def to_dict(self) -> dict:
        """Every field as plain JSON: ``from_dict(to_dict())`` builds the same network."""
        return asdict(self)

    def summary(self) -> dict:
        """The architecture switches, as the network's ``config`` dict (what hparams logs show)."""
        keys = ("preset", *PRESETS[self.preset], "latent_dim", "chunking", "tdgw", "normal_mode",
                "neighbourhood", "l_hop", "gamma", "gamma_learnable", "fps_ratio", "fps_count", "min_tokens",
                "plta_mlp", "dec_cross_residual", "kl_head_norm", "v0_latent_norm", "out_head_norm")
        return {k: getattr(self, k) for k in keys}


class DyMeshVAEFlex(nn.Module):
    config_class = DyMeshVAEConfig  # bundles/registry.py: the keywords a bundle may pass are its fields

    def __init__(self, config: DyMeshVAEConfig | str | None = None, **kwargs):
        """``DyMeshVAEFlex(DyMeshVAEConfig(...))``, or the keywords (Hydra, bundles, tests):
        ``DyMeshVAEFlex("tiny", width=48)`` == ``DyMeshVAEFlex(preset="tiny", width=48)``."""
        super().__init__()
        cfg = self.cfg = DyMeshVAEConfig.build(config, **kwargs)
        C = self.width = cfg.width
        self.latent_dim, self.chunking, self.tdgw = cfg.latent_dim, cfg.chunking, cfg.tdgw
        self.L_S, self.L_C = ((cfg.chunk_stride, cfg.chunk_size) if cfg.chunking == "chunk"
                              else (cfg.holistic_frames, cfg.holistic_frames))
        self.holistic_frames = cfg.holistic_frames
        self.neighbourhood, self.l_hop = cfg.neighbourhood, (0 if cfg.neighbourhood == "one_ring" else cfg.l_hop)
        self.plta_impl, self.plta_block, self.plta_skip_far = cfg.plta_impl, cfg.plta_block, cfg.plta_skip_far
        self.plta_dense_max_elems = cfg.plta_dense_max_elems
        # tokens per sample: fps_count if given, else min(N, max(min_tokens, round(fps_ratio * N)))
        self.fps_ratio, self.fps_count, self.min_tokens = cfg.fps_ratio, cfg.fps_count, cfg.min_tokens
        self.grad_checkpoint, self.zero_init = cfg.grad_checkpoint, cfg.zero_init
        self._build_encoder(cfg, C)
        self._build_decoder(cfg, C)
        self.config = cfg.summary()
        self.initialize_weights()

    def _build_encoder(self, cfg: DyMeshVAEConfig, C: int) -> None:
        self.vertex_embed = VertexEmbed(C, cfg.v0_bands, cfg.normal_mode)  # (B, N, 3) -> (B, N, C)
        self.traj_embed = PointEmbed(self.L_C * 3, cfg.traj_bands, C, cfg.traj_freq)  # (B,K,N,L_C*3) -> (B,K,N,C)
        n_plta = cfg.plta_layers if cfg.neighbourhood != "none" else 0
        self.plta = nn.ModuleList([
            PLTABlock(C, cfg.mlp_ratio, num_heads=cfg.plta_heads, l_hop=self.l_hop, gamma=cfg.gamma,
                      gamma_learnable=cfg.gamma_learnable, neighbourhood=cfg.neighbourhood, eps=cfg.eps,
                      mlp=cfg.plta_mlp)
            for _ in range(n_plta)])
        self.sync_enc = SyncCrossAttention(C, cfg.num_heads, cfg.mlp_ratio, cfg.attn_max_elems)
        self.v0_norm, self.traj_norm = _norm_or_id(C, cfg.v0_latent_norm), _norm_or_id(C, cfg.kl_head_norm)
        self.to_v0_latent = nn.Linear(C, cfg.latent_dim)
        self.to_moments = nn.Linear(C, 2 * cfg.latent_dim)

    def _build_decoder(self, cfg: DyMeshVAEConfig, C: int) -> None:
        self.from_v0_latent, self.from_z = nn.Linear(cfg.latent_dim, C), nn.Linear(cfg.latent_dim, C)
        self.dec = nn.ModuleList([SyncSelfBlock(C, cfg.num_heads, cfg.mlp_ratio, cfg.attn_max_elems)
                                  for _ in range(cfg.dec_blocks)])
        self.dec_cross = SyncDecodeCross(C, cfg.num_heads, cfg.attn_max_elems, residual=cfg.dec_cross_residual)
        self.head_norm = _norm_or_id(C, cfg.out_head_norm)
        self.head = nn.Linear(C, self.L_C * 3)  # 24 x 3 offsets per chunk and vertex
        self.global_affine = cfg.global_affine
        if cfg.global_affine:  # pooled chunk features -> 24 frames x (3 x 3 linear part - I, 3 shift)
            self.affine_norm = nn.LayerNorm(C)
            self.affine_head = nn.Linear(C, self.L_C * 12)
        self.chunk_role = cfg.chunk_role
        if cfg.chunk_role:  # first chunk / every later chunk, added to the decoder's chunk tokens
            self.chunk_role_embed = nn.Parameter(torch.zeros(2, C))
        self.use_mls, self.mls_neighbours = cfg.mls_head, cfg.mls_neighbours
        if cfg.mls_head:  # chunk tokens -> 24 x 3 offsets per token, moved to the vertices by MLS
            self.mls_norm = _norm_or_id(C, cfg.out_head_norm)
            self.mls_head = nn.Linear(C, self.L_C * 3)

    def zero_init_layers(self) -> list[nn.Linear]:
        """Layers initialised to zero. "head" (default): the output head, so the untrained
        decoder predicts no motion, i.e. the rest pose (a tiny model then starts at the
        "no motion" error instead of ~30x it). "residual": also every residual branch's
        output projection (DiT style, blocks start as the identity); on the real-shard test
        (tiny, 300 steps) it reached AVE 0.0280 (EMA) vs 0.0251 for "head", so it is opt-in."""
        if self.zero_init == "none":
            return []
        layers = ([self.head] + ([self.affine_head] if self.global_affine else [])
                  + ([self.mls_head] if self.use_mls else []))
        if self.zero_init == "head":
            return layers
        for blk in self.plta:
            layers += [blk.attn.proj] + ([blk.mlp.fc2] if blk.mlp is not None else [])
        se = self.sync_enc
        layers += [se.proj, se.proj_t, se.mlp.fc2, se.mlp_t.fc2]
        for blk in self.dec:
            layers += [blk.proj, blk.proj_t, blk.mlp.fc2, blk.mlp_t.fc2]
        return layers

    # all initialisation in one place
    def initialize_weights(self):
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.zeros_(self.to_moments.bias)
        if self.chunk_role:  # starts as the paper's decoder
            nn.init.zeros_(self.chunk_role_embed)
        # logvar_init < 0: the posterior starts narrow (std exp(logvar_init / 2)) instead of
        # unit noise on latents of unit scale, which hides the signal until the KL head learns it
        nn.init.constant_(self.to_moments.bias[self.latent_dim:], float(self.cfg.logvar_init))
        for lin in self.zero_init_layers():
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def _ckpt(self, fn, *args, part: str = ""):
        """grad_checkpoint: True = every block; "decoder" = the decoder's self-attention
        blocks only (their activations are the largest share at n = N/8 tokens x (K + 1)
        streams; recomputing them costs ~10% of a step)."""
        on = self.grad_checkpoint is True or (self.grad_checkpoint == "decoder" and part == "dec")
        if on and self.training and torch.is_grad_enabled():
            return checkpoint(fn, *args, use_reentrant=False)
        return fn(*args)

    # ---------------------------------------------------------------- encoder
    def compute_hop_bands(self, edge_index: torch.Tensor, num_slots: int) -> HopBands:
        """Bands on the flattened batch graph (the ``hop=`` input; ``plan=`` supersedes it)."""
        return hop_bands(edge_index, num_slots, self.l_hop)

    def plan_options(self) -> dict:
        """Keyword arguments of ``topology.plan_topology`` matching this network: a data
        loader builds plans with ``plan_topology(edge_index, B * N, vertex_mask=vm, **opts)``."""
        return dict(l_hop=self.l_hop, mode=self.plta_impl, block_size=self.plta_block,
                    skip_far=self.plta_skip_far, dense_max_elems=self.plta_dense_max_elems)

    def plta_plan(self, vertex_mask: torch.Tensor, edge_index: torch.Tensor,
                  hop: HopBands | None = None) -> TopologyPlan:
        """The batch's TopologyPlan: from precomputed bands ``hop`` (uncached), else through
        plan_topology (per-sample analysis cached in topology.TOPOLOGY_CACHE)."""
        B, N = vertex_mask.shape
        opts = self.plan_options()
        if hop is not None:
            return build_plan(hop, vertex_mask, opts["mode"], opts["block_size"], opts["skip_far"],
                              opts["dense_max_elems"])
        return plan_topology(edge_index, B * N, vertex_mask=vertex_mask, **opts)

    def _shape_features(self, v0, vertex_mask, edge_index, normals, faces, hop, plan):
        B, N, _ = v0.shape
        if self.vertex_embed.needs_normals and normals is None:
            if faces is None:
                raise ValueError("normal injection needs normals= or faces=")
            normals = vertex_normals(v0.float(), faces).to(v0.dtype)
        feat = self.vertex_embed(v0, normals)  # (B, N, C)
        if len(self.plta):
            if plan is None:
                plan = self.plta_plan(vertex_mask, edge_index, hop)
            else:
                plan.check(vertex_mask, self.l_hop)
                plan = plan.to(vertex_mask.device)
            for blk in self.plta:
                feat = self._ckpt(blk, feat, plan)
        feat = self.vertex_embed.fuse_after(feat, normals)
        feat = feat.masked_fill(~vertex_mask[..., None], 0.0)  # (B, N, C)
        idx, tmask = farthest_point_sampling(feat, vertex_mask, self.fps_ratio, self.fps_count, self.min_tokens)
        return ShapeEncoding(feat, vertex_mask, idx, tmask, rest=v0)

    def _chunk(self, traj: torch.Tensor) -> torch.Tensor:
        # (B, T, N, 3) -> (B, K, L_C, N, 3)
        if self.chunking == "holistic":
            return split_holistic(traj, self.holistic_frames)
        return split_chunks(traj, self.L_S, self.L_C)

    def _sync(self, shape: ShapeEncoding, traj_feat: torch.Tensor):
        B = shape.v0_feat.shape[0]
        ar = torch.arange(B, device=shape.v0_feat.device)[:, None]
        tok = shape.v0_feat[ar, shape.token_idx]  # (B, n, C)
        tok_traj = traj_feat[ar[:, :, None], torch.arange(traj_feat.shape[1], device=tok.device)[None, :, None],
                             shape.token_idx[:, None, :]]  # (B, K, n, C)
        return self._ckpt(self.sync_enc, tok, shape.v0_feat, tok_traj, traj_feat, shape.vertex_mask)

    def encode_shape(self, v0, vertex_mask, edge_index, normals=None, faces=None, hop=None,
                     plan: TopologyPlan | None = None) -> ShapeEncoding:
        """Rest pose only (B, N, 3) -> ShapeEncoding with v0_latent (for SGTT)."""
        shape = self._shape_features(v0, vertex_mask, edge_index, normals, faces, hop, plan)
        B, N, C = shape.v0_feat.shape
        tok, _ = self._sync(shape, shape.v0_feat.new_zeros(B, 0, N, C))
        return replace(shape, v0_latent=self.to_v0_latent(self.v0_norm(tok)))

    def encode(self, vertices, vertex_mask, edge_index, normals=None, frame_mask=None, faces=None,
               hop=None, plan: TopologyPlan | None = None) -> EncoderOutput:
        """``plan``: the batch's TopologyPlan (e.g. built by a loader worker); None builds one
        (from ``hop``, precomputed bands, if given)."""
        B, T, N, _ = vertices.shape
        v0 = vertices[:, 0]  # (B, N, 3)
        traj = vertices - vertices[:, :1]  # (B, T, N, 3), frame 0 == 0
        if frame_mask is not None:
            traj = traj * frame_mask[:, :, None, None].to(traj.dtype)
        traj = traj * vertex_mask[:, None, :, None].to(traj.dtype)
        chunks = self._chunk(traj)  # (B, K, L_C, N, 3)
        K = chunks.shape[1]
        traj_feat = self.traj_embed(chunks.permute(0, 1, 3, 2, 4).reshape(B, K, N, self.L_C * 3))  # (B, K, N, C)
        shape = self._shape_features(v0, vertex_mask, edge_index, normals, faces, hop, plan)
        tok, tok_traj = self._sync(shape, traj_feat)  # (B, n, C), (B, K, n, C)
        shape.v0_latent = self.to_v0_latent(self.v0_norm(tok))  # (B, n, latent)
        mu, logvar = self.to_moments(self.traj_norm(tok_traj)).chunk(2, dim=-1)  # (B, K, n, latent)
        logvar = logvar.clamp(-30.0, 20.0)
        if frame_mask is None:
            chunk_mask = torch.ones(B, K, dtype=torch.bool, device=vertices.device)
        else:
            fm = torch.nn.functional.pad(frame_mask, (0, K * self.L_S - T)) if K * self.L_S > T else frame_mask
            chunk_mask = fm[:, :K * self.L_S].reshape(B, K, self.L_S).any(-1)
        return EncoderOutput(shape, mu, logvar, chunk_mask, T)

    # ---------------------------------------------------------------- decoder
    def num_chunks(self, num_frames: int) -> int:
        return 1 if self.chunking == "holistic" else num_chunks_for(num_frames, self.L_S)

    def decode(self, enc: ShapeEncoding | EncoderOutput, z: torch.Tensor, num_frames: int | None = None) -> torch.Tensor:
        """z (B, K, n, latent) -> relative trajectory (B, T, N, 3); T defaults to K * 16."""
        shape = enc.shape if isinstance(enc, EncoderOutput) else enc
        B, K = z.shape[:2]
        N = shape.v0_feat.shape[1]
        if num_frames is None:
            num_frames = self.holistic_frames if self.chunking == "holistic" else K * self.L_S
        x = self.from_v0_latent(shape.v0_latent)  # (B, n, C)
        t = self.from_z(z)  # (B, K, n, C)
        if self.chunk_role:
            role = (torch.arange(K, device=t.device) > 0).long()  # 0: the first chunk, 1: later ones
            t = t + self.chunk_role_embed[role][None, :, None, :].to(t.dtype)
        for blk in self.dec:
            x, t = self._ckpt(blk, x, t, shape.token_mask, part="dec")
        o = self._ckpt(self.dec_cross, shape.v0_feat, x, t, shape.token_mask)  # (B, K, N, C)
        h = self.head(o) if isinstance(self.head_norm, nn.Identity) else norm_linear(self.head_norm, self.head, o)
        out = h.view(B, K, N, self.L_C, 3).permute(0, 1, 3, 2, 4)  # (B, K, L_C, N, 3)
        if self.use_mls:
            out = out + self._mls_offsets(shape, t)
        if self.global_affine:
            out = out + self._affine_offsets(shape, t)
        if self.chunking == "holistic":
            traj = blend_holistic(out, num_frames)
        else:
            traj = tdgw_blend(out, num_frames, tdgw=self.tdgw, L_S=self.L_S)
        if self.chunk_role:  # frame 0 is the rest pose by definition (the trajectory is V - V0)
            traj = torch.cat([torch.zeros_like(traj[:, :1]), traj[:, 1:]], dim=1)
        return traj * shape.vertex_mask[:, None, :, None].to(traj.dtype)  # (B, T, N, 3)

    def _affine_offsets(self, shape: ShapeEncoding, t: torch.Tensor) -> torch.Tensor:
        """(A - I) V0 + b per chunk frame from the decoder's chunk tokens t (B, K, n, C), pooled
        over the real tokens -> (B, K, L_C, N, 3). Zero-init head: starts at no motion."""
        if shape.rest is None:
            raise ValueError("global_affine needs the rest pose in the shape encoding (ShapeEncoding.rest)")
        B, K = t.shape[:2]
        m = shape.token_mask[:, None, :, None].to(t.dtype)  # (B, 1, n, 1)
        pooled = (t * m).sum(2) / m.sum(2).clamp(min=1.0)  # (B, K, C)
        p = self.affine_head(self.affine_norm(pooled)).view(B, K, self.L_C, 3, 4)
        rest = shape.rest.to(p.dtype)  # (B, N, 3)
        return torch.einsum("bkfij,bnj->bkfni", p[..., :3], rest) + p[..., None, :, 3]  # (B, K, L_C, N, 3)

    def _mls_offsets(self, shape: ShapeEncoding, t: torch.Tensor) -> torch.Tensor:
        """Each token's 24 x 3 chunk offsets from its decoder features t (B, K, n, C), moved to
        every vertex by moving least squares over its nearest tokens (models/mls.py: exact for
        any affine motion, so a turn decoded this way does not shrink) -> (B, K, L_C, N, 3)."""
        if shape.rest is None:
            raise ValueError("mls_head needs the rest pose in the shape encoding (ShapeEncoding.rest)")
        B, K, n, _ = t.shape
        N = shape.rest.shape[1]
        ar = torch.arange(B, device=t.device)[:, None]
        idx, phi = mls_weights(shape.rest, shape.rest[ar, shape.token_idx], shape.token_mask, self.mls_neighbours)
        b = (self.mls_head(t) if isinstance(self.mls_norm, nn.Identity)
             else norm_linear(self.mls_norm, self.mls_head, t))  # (B, K, n, L_C * 3)
        b = b.masked_fill(~shape.token_mask[:, None, :, None], 0.0)  # padded tokens: weight 0, and no NaN
        v = mls_apply(b.permute(0, 2, 1, 3).reshape(B, n, -1), mls_matrix(idx, phi, n), N)  # (B, N, K * L_C * 3)
        return v.view(B, N, K, self.L_C, 3).permute(0, 2, 3, 1, 4)  # (B, K, L_C, N, 3)

    # ---------------------------------------------------------------- full pass
    def forward(self, vertices, vertex_mask, edge_index, normals=None, frame_mask=None,
                sample_posterior: bool = True, faces=None, hop=None, plan: TopologyPlan | None = None) -> VAEOutput:
        T = vertices.shape[1]
        enc = self.encode(vertices, vertex_mask, edge_index, normals, frame_mask, faces, hop, plan)
        z = enc.mu
        if sample_posterior:
            z = enc.mu + torch.exp(0.5 * enc.logvar) * torch.randn_like(enc.mu)
        traj = self.decode(enc, z, T)
        return VAEOutput(traj_rec=traj, vertices_rec=vertices[:, :1] + traj, mu=enc.mu, logvar=enc.logvar, z=z,
                         v0_latent=enc.shape.v0_latent, token_mask=enc.shape.token_mask,
                         token_idx=enc.shape.token_idx, chunk_mask=enc.chunk_mask)
