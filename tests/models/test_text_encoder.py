"""Frozen text encoders: offline MiniLM semantics, weight hashes, CLIP from a local folder."""

import socket

import pytest
import torch
import torch.nn.functional as F

from amm_lightning.models.text_encoder import TextStates, build_text_encoder


@pytest.fixture(scope="module")
def minilm():
    mp = pytest.MonkeyPatch()
    mp.setenv("HF_HUB_OFFLINE", "1")
    mp.setenv("TRANSFORMERS_OFFLINE", "1")

    def no_network(*a, **k):
        raise OSError("network disabled in this test")

    mp.setattr(socket.socket, "connect", no_network)  # any hub access would fail loudly
    try:
        yield build_text_encoder("minilm")
    finally:
        mp.undo()


def _pooled(s: TextStates) -> torch.Tensor:
    m = s.mask.float()[..., None]
    return F.normalize((s.tokens * m).sum(1) / m.sum(1), dim=-1)  # (B, D)


def test_minilm_offline_semantics(minilm):
    s = minilm(["a dog is running", "a puppy runs", "a chair rotates"])
    assert s.tokens.shape == (3, 77, 384) and s.mask.shape == (3, 77) and s.mask.dtype == torch.bool
    assert minilm.dim == 384 and minilm.max_length == 77 and minilm.name == "minilm"
    assert (s.tokens[~s.mask] == 0).all()
    p = _pooled(s)
    dog_puppy, dog_chair = (p[0] @ p[1]).item(), (p[0] @ p[2]).item()
    print(f"cos(dog, puppy) = {dog_puppy:.3f}, cos(dog, chair) = {dog_chair:.3f}")
    assert dog_puppy > dog_chair + 0.2


def test_minilm_null_and_frozen(minilm):
    n = minilm.null(3)
    assert n.tokens.shape == (3, 77, 384) and n.mask.sum(1).tolist() == [2, 2, 2]  # [CLS] [SEP]
    assert torch.equal(n.tokens[0], minilm([""]).tokens[0])
    assert not any(p.requires_grad for p in minilm.model.parameters())
    assert not isinstance(minilm, torch.nn.Module)  # can never become a checkpointed submodule


def test_minilm_hash_stable(minilm):
    h = minilm.weights_hash()
    assert len(h) == 64 and h == minilm.weights_hash()


def _byte_chars():
    # The byte-level BPE alphabet (printable bytes map to themselves, the rest to 256 + k).
    keep = list(range(ord("!"), ord("~") + 1)) + list(range(ord("\xa1"), ord("\xac") + 1)) + \
        list(range(ord("\xae"), ord("\xff") + 1))
    out, extra = [], 0
    for b in range(256):
        if b in keep:
            out.append(chr(b))
        else:
            out.append(chr(256 + extra))
            extra += 1
    return out


def _tiny_clip_folder(root):
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    chars = _byte_chars()
    vocab = {c: i for i, c in enumerate(chars)}
    vocab.update({c + "</w>": len(chars) + i for i, c in enumerate(chars)})
    vocab.update({"<|startoftext|>": len(vocab), "<|endoftext|>": len(vocab) + 1})
    tok = CLIPTokenizer(vocab=vocab, merges=[])
    cfg = CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=4, max_position_embeddings=77,
                         bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"],
                         pad_token_id=vocab["<|endoftext|>"])
    torch.manual_seed(0)
    CLIPTextModel(cfg).save_pretrained(root / "text_encoder")
    tok.save_pretrained(root / "tokenizer")
    return root


def test_clip_local_encodes_and_hashes(tmp_path):
    folder = _tiny_clip_folder(tmp_path / "sd")
    enc = build_text_encoder("clip_local", path=folder)
    s = enc(["a dog", "a chair rotates"])
    assert s.tokens.shape == (2, 77, 32) and enc.dim == 32 and enc.name == "clip_local"
    assert s.mask.sum(1).tolist() == [6, 15]  # BOS + one token per letter (no merges) + EOS
    assert torch.isfinite(s.tokens).all() and (s.tokens[~s.mask] == 0).all()
    assert enc.null(2).mask.sum(1).tolist() == [2, 2]
    # the hash is stable across loads and changes when one weight changes
    again = build_text_encoder("clip_local", path=folder)
    assert enc.weights_hash() == again.weights_hash()
    changed = build_text_encoder("clip_local", path=folder)
    with torch.no_grad():
        next(changed.model.parameters()).view(-1)[0] += 1e-3
    assert changed.weights_hash() != enc.weights_hash()


def test_clip_local_missing_folder_is_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        build_text_encoder("clip_local", path=tmp_path / "nowhere")
    (tmp_path / "half" / "text_encoder").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="tokenizer"):
        build_text_encoder("clip_local", path=tmp_path / "half")
    (tmp_path / "half" / "tokenizer").mkdir()
    with pytest.raises(FileNotFoundError, match="model.safetensors"):  # no weights (and never a pickle)
        build_text_encoder("clip_local", path=tmp_path / "half")
    with pytest.raises(ValueError, match="minilm"):
        build_text_encoder("bert")


def test_precomputed_returns_given_and_zero_null():
    enc = build_text_encoder("precomputed", dim=8, source="minilm:abc")
    tok, mask = torch.randn(2, 5, 8), torch.tensor([[True] * 5, [True] * 3 + [False] * 2])
    s = enc(tok, mask)
    assert torch.equal(s.tokens[0], tok[0]) and (s.tokens[1, 3:] == 0).all() and torch.equal(s.mask, mask)
    assert enc(torch.randn(2, 8)).tokens.shape == (2, 1, 8)  # pooled embeddings = one token
    n = enc.null(3)
    assert n.tokens.shape == (3, 1, 8) and (n.tokens == 0).all() and n.mask.all()
    with pytest.raises(TypeError, match="strings"):
        enc(["a dog"])
    with pytest.raises(ValueError, match="8"):
        enc(torch.randn(2, 5, 4))
    assert enc.weights_hash() != build_text_encoder("precomputed", dim=8, source="clip:xyz").weights_hash()
