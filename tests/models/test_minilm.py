"""models/minilm.py: the plain-torch MiniLM gives transformers' BertModel states and ids, and
the same weights hash (what bundles record), without importing transformers."""

import subprocess
import sys

import pytest
import torch

from amm_lightning.models.text_encoder import MiniLMTextEncoder, minilm_folder

PROMPTS = ["it jumps up and down", "", "the alien whirls round and round on the spot", "a " * 100,
           "Caf\u00e9 ROBOT, spins!"]


@pytest.fixture(scope="module")
def reference():
    transformers = pytest.importorskip("transformers")
    folder = str(minilm_folder())
    model = transformers.AutoModel.from_pretrained(folder, local_files_only=True, use_safetensors=True).eval()
    tok = transformers.AutoTokenizer.from_pretrained(folder, local_files_only=True)
    return model, tok


def test_same_ids_states_and_hash_as_transformers(reference):
    from amm_lightning.models.text_encoder import state_dict_hash

    model, tok = reference
    enc = MiniLMTextEncoder()
    assert enc.weights_hash() == state_dict_hash(model)
    ref = tok(PROMPTS, padding="longest", truncation=True, max_length=77, return_tensors="pt")
    ours = enc.tokenizer(PROMPTS, max_length=77, return_tensors="pt")
    for p in PROMPTS:  # one string, untruncated, as lists (animator.truncated_prompts counts tokens so)
        assert enc.tokenizer(p, truncation=False, verbose=False)["input_ids"] == tok(p, truncation=False)["input_ids"]
    assert torch.equal(ours["input_ids"], ref["input_ids"]) and torch.equal(ours["attention_mask"], ref["attention_mask"])
    with torch.no_grad():
        want = model(input_ids=ref["input_ids"], attention_mask=ref["attention_mask"]).last_hidden_state
    got = enc(PROMPTS)
    L = want.shape[1]
    m = ref["attention_mask"].bool()
    torch.testing.assert_close(got.tokens[:, :L], want * m[..., None], atol=2e-5, rtol=1e-4)
    assert torch.equal(got.mask[:, :L], m) and not got.mask[:, L:].any()


def test_loading_minilm_imports_no_transformers():
    code = ("import sys; from amm_lightning.models.text_encoder import MiniLMTextEncoder; "
            "MiniLMTextEncoder()(['a ball jumps']); print('transformers' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "False"


def test_a_folder_without_weights_is_a_one_line_error(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        MiniLMTextEncoder(tmp_path)
