"""all-MiniLM-L6-v2 (a 6-layer BERT encoder, width 384) in plain torch, and its WordPiece
tokenizer through the ``tokenizers`` library: the sampling path's text encoder without
importing transformers (which pulls in torch._dynamo and sympy: ~1.5 s of a 6 s amm-sample run).

Same module names as transformers' BertModel, so the state dict (and ``state_dict_hash``, what
bundles record) is the same; the weights come from the package's model.safetensors (never a
pickle). tests/models/test_minilm.py holds the states to transformers' within float rounding.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F


class _Embeddings(nn.Module):
    def __init__(self, c: dict):
        super().__init__()
        # uninitialised tables (from_folder assigns the weights): nn.Embedding's own init (normal_, the
        # padding row zeroed by indexing) on the meta device imports torch._dynamo (models/buffers.py)
        H = c["hidden_size"]
        self.word_embeddings = nn.Embedding(c["vocab_size"], H, padding_idx=c.get("pad_token_id", 0),
                                            _weight=torch.empty(c["vocab_size"], H))
        self.position_embeddings = nn.Embedding(c["max_position_embeddings"], H,
                                                _weight=torch.empty(c["max_position_embeddings"], H))
        self.token_type_embeddings = nn.Embedding(c["type_vocab_size"], H, _weight=torch.empty(c["type_vocab_size"], H))
        self.LayerNorm = nn.LayerNorm(c["hidden_size"], eps=c["layer_norm_eps"])

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        pos = torch.arange(ids.shape[1], device=ids.device)
        x = self.word_embeddings(ids) + self.position_embeddings(pos)[None] + self.token_type_embeddings.weight[0]
        return self.LayerNorm(x)


class _SelfAttention(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.query, self.key, self.value = nn.Linear(width, width), nn.Linear(width, width), nn.Linear(width, width)

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        B, L, W = x.shape
        q, k, v = (lin(x).view(B, L, self.heads, W // self.heads).transpose(1, 2)
                   for lin in (self.query, self.key, self.value))  # (B, H, L, d)
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # bias (B, 1, 1, L): 0 or -inf-ish
        return o.transpose(1, 2).reshape(B, L, W)


class _DenseNorm(nn.Module):
    """dense -> + residual -> LayerNorm (BERT's "output" sublayers)."""

    def __init__(self, d_in: int, width: int, eps: float):
        super().__init__()
        self.dense, self.LayerNorm = nn.Linear(d_in, width), nn.LayerNorm(width, eps=eps)

    def forward(self, h: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        return self.LayerNorm(self.dense(h) + residual)


class _Attention(nn.Module):
    def __init__(self, c: dict):
        super().__init__()
        self.self = _SelfAttention(c["hidden_size"], c["num_attention_heads"])
        self.output = _DenseNorm(c["hidden_size"], c["hidden_size"], c["layer_norm_eps"])

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        return self.output(self.self(x, bias), x)


class _Intermediate(nn.Module):
    def __init__(self, c: dict):
        super().__init__()
        self.dense = nn.Linear(c["hidden_size"], c["intermediate_size"])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(self.dense(x))  # exact (erf) GELU, as BERT's "gelu"


class _Layer(nn.Module):
    def __init__(self, c: dict):
        super().__init__()
        self.attention, self.intermediate = _Attention(c), _Intermediate(c)
        self.output = _DenseNorm(c["intermediate_size"], c["hidden_size"], c["layer_norm_eps"])

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        x = self.attention(x, bias)
        return self.output(self.intermediate(x), x)


class _Encoder(nn.Module):
    def __init__(self, c: dict):
        super().__init__()
        self.layer = nn.ModuleList(_Layer(c) for _ in range(c["num_hidden_layers"]))


class _Pooler(nn.Module):  # unused by the states; kept so the state dict matches BertModel's
    def __init__(self, c: dict):
        super().__init__()
        self.dense = nn.Linear(c["hidden_size"], c["hidden_size"])


class _Output:
    def __init__(self, last_hidden_state: torch.Tensor):
        self.last_hidden_state = last_hidden_state


class MiniLM(nn.Module):
    """BertModel's forward for input_ids + attention_mask -> .last_hidden_state (B, L, 384)."""

    def __init__(self, config: dict):
        super().__init__()
        if config.get("model_type") != "bert" or config.get("hidden_act") != "gelu" \
                or config.get("position_embedding_type", "absolute") != "absolute":
            raise ValueError(f"MiniLM: not a plain BERT config ({config.get('model_type')}, "
                             f"{config.get('hidden_act')}, {config.get('position_embedding_type')})")
        self.config_dict = dict(config)
        self.hidden_size = int(config["hidden_size"])
        self.embeddings, self.encoder, self.pooler = _Embeddings(config), _Encoder(config), _Pooler(config)

    @classmethod
    def from_folder(cls, folder: Path) -> "MiniLM":
        from safetensors.torch import load_file

        config = json.loads((Path(folder) / "config.json").read_text())
        with torch.device("meta"):
            net = cls(config)
        state = load_file(str(Path(folder) / "model.safetensors"))
        state.pop("embeddings.position_ids", None)  # a buffer BertModel does not keep in its state dict
        net.load_state_dict(state, strict=True, assign=True)
        return net

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> _Output:
        x = self.embeddings(input_ids)
        keep = attention_mask.bool()[:, None, None, :]  # (B, 1, 1, L)
        bias = torch.zeros(keep.shape, dtype=x.dtype, device=x.device).masked_fill(~keep, torch.finfo(x.dtype).min)
        for layer in self.encoder.layer:
            x = layer(x, bias)
        return _Output(x)


class WordPieceTokenizer:
    """tokenizer.json through ``tokenizers``: [CLS] ... [SEP], truncated and padded like the
    transformers fast tokenizer with padding="longest"."""

    def __init__(self, folder: Path):
        from tokenizers import Tokenizer

        self.tok = Tokenizer.from_file(str(Path(folder) / "tokenizer.json"))
        self.tok.no_padding()
        self.tok.no_truncation()
        self.pad_id = self.tok.token_to_id("[PAD]")
        if self.pad_id is None:
            raise FileNotFoundError(f"{folder}/tokenizer.json: no [PAD] token")

    def __call__(self, prompts: str | list[str], padding: str = "longest", truncation: bool = True,
                 max_length: int = 512, return_tensors: str | None = None, **_) -> dict:
        """Like a transformers fast tokenizer: one string -> lists of ids / mask, a list -> one per
        prompt (padded to the longest with return_tensors="pt"). Other keywords (verbose) are ignored."""
        single = isinstance(prompts, str)
        ids = []
        for e in self.tok.encode_batch([prompts] if single else list(prompts)):
            x = list(e.ids)
            if truncation and len(x) > max_length:  # keep [SEP] last, as transformers does
                x = x[:max_length - 1] + [x[-1]]
            ids.append(x)
        if return_tensors is None:
            masks = [[1] * len(x) for x in ids]
            return {"input_ids": ids[0], "attention_mask": masks[0]} if single else \
                {"input_ids": ids, "attention_mask": masks}
        if return_tensors != "pt":
            raise ValueError(f"WordPieceTokenizer: return_tensors must be 'pt' or None, got {return_tensors!r}")
        L = max(len(x) for x in ids)
        input_ids = torch.full((len(ids), L), self.pad_id, dtype=torch.long)
        mask = torch.zeros((len(ids), L), dtype=torch.long)
        for i, x in enumerate(ids):
            input_ids[i, :len(x)] = torch.tensor(x)
            mask[i, :len(x)] = 1
        return {"input_ids": input_ids, "attention_mask": mask}
