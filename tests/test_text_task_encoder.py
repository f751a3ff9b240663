"""Task conditioning through a frozen text encoder loaded from a local folder.

Exercised with a tiny randomly initialised BERT and a word-level tokenizer that the test
saves to disk; the CLIP text encoder UWM uses is never downloaded here.
"""

import pytest
import torch

from jopat_rl import JOPATConfig
from jopat_rl.modules import JOPATWorldModel, TextTaskEncoder

transformers = pytest.importorskip("transformers")

TASKS = ("put the bowl on the plate", "open the top drawer", "turn on the stove")


def _tiny_text_model(path):
    from tokenizers import Tokenizer, models, pre_tokenizers

    words = sorted({w for t in TASKS for w in t.split()})
    vocab = {"[PAD]": 0, "[UNK]": 1, **{w: i + 2 for i, w in enumerate(words)}}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = transformers.PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="[PAD]", unk_token="[UNK]")
    fast.save_pretrained(path)
    config = transformers.BertConfig(
        vocab_size=len(vocab), hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64
    )
    transformers.BertModel(config).save_pretrained(path)


def test_text_encoder_loads_locally_and_is_frozen(tmp_path):
    _tiny_text_model(tmp_path / "text")
    enc = TextTaskEncoder(tmp_path / "text", TASKS, dim=16)
    assert enc.table.shape == (3, 32)
    assert not enc.table.requires_grad
    out = enc(torch.tensor([0, 1, 2, 0]))
    assert out.shape == (4, 16)
    torch.testing.assert_close(out[0], out[3])
    assert not torch.allclose(out[0], out[1])
    with pytest.raises(FileNotFoundError, match="not a local folder"):
        TextTaskEncoder(tmp_path / "missing", TASKS)


def test_world_model_with_text_task_conditioning(tmp_path):
    _tiny_text_model(tmp_path / "text")
    cfg = JOPATConfig.tiny(task_conditioning="text", task_names=TASKS, text_encoder_path=str(tmp_path / "text"))
    model = JOPATWorldModel(cfg)
    frames = torch.randint(0, 256, (2, 2, 3, 64, 64), dtype=torch.uint8)
    out = model.predict(frames, task_index=torch.tensor([0, 2]))
    assert out["action"].shape == (2, 19, 4)
    # The frozen table is not trained; its projection is.
    names = [n for n, p in model.named_parameters() if p.requires_grad]
    assert any("task_encoder.proj" in n for n in names)
