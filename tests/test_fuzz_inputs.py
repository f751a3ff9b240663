"""Fuzz the public inputs (issue 25): every dtype, range, shape and NaN/inf variant of each input is
either accepted with its documented meaning or refused with an error that names the input.

Each case is ``(input name, how to apply the variant, expected)``; ``expected`` is ``"accept"`` or the
name the error message must contain. Cases the code does not meet yet are ``xfail(strict=True)``: they
document the gap and fail loudly once it is fixed (then drop the mark).
"""

import math

import pytest
import torch

from jopat_rl import JOPATConfig
from jopat_rl.data.synthetic import make_synthetic_batch
from jopat_rl.modules import JOPATWorldModel
from jopat_rl.objectives import JOPATLoss

B = 2


def _models():
    torch.manual_seed(0)
    plain = JOPATConfig.tiny(depth=1)
    state = JOPATConfig.tiny(depth=1, state_dim=3)
    task = JOPATConfig.tiny(depth=1, task_conditioning="embedding", task_names=("pick", "place"))
    return {name: JOPATLoss(JOPATWorldModel(c)) for name, c in (("plain", plain), ("state", state), ("task", task))}


@pytest.fixture(scope="module")
def losses():
    return _models()


def _batch(loss):
    cfg = loss.world_model.cfg
    b = make_synthetic_batch(cfg, B)
    if cfg.state_dim:
        b["state"] = torch.zeros(B, cfg.state_dim)
    if cfg.task_conditioning != "none":
        b["task_index"] = torch.tensor([0, 1])
    return b


def _set(key, fn):
    """A variant: replace ``batch[key]`` by ``fn(batch[key])``."""
    def apply(batch):
        batch[key] = fn(batch[key])
    return apply


def _poke(key, value, dtype=None):
    """A variant: one entry of ``batch[key]`` set to ``value`` (after a cast to ``dtype``)."""
    def fn(x):
        x = x.clone() if dtype is None else x.to(dtype)
        x.view(-1)[0] = value
        return x
    return _set(key, fn)


def _frames(key):
    return [
        (key, "uint8", _set(key, lambda x: x), "accept"),
        (key, "float 0-1", _set(key, lambda x: x.float() / 255), key),
        (key, "float 0-255", _set(key, lambda x: x.float()), key),
        (key, "float NaN", _poke(key, math.nan, torch.float32), key),
        (key, "uint16", _set(key, lambda x: x.to(torch.int32).to(torch.uint16)), key),
        (key, "int64", _set(key, lambda x: x.long()), key),
        (key, "bool", _set(key, lambda x: x > 0), key),
        (key, "rank - 1", _set(key, lambda x: x[:, 0]), key),
        (key, "rank + 1", _set(key, lambda x: x[:, None]), key),
        (key, "half size", _set(key, lambda x: x[..., ::2, ::2].contiguous()), key),
        (key, "one channel", _set(key, lambda x: x[..., :1, :, :].contiguous()), key),
    ]


CASES = [
    *_frames("pixels_history"),
    *_frames("future_pixels"),
    ("action_chunk", "float64", _set("action_chunk", lambda x: x.double()), "accept"),
    ("action_chunk", "int64", _set("action_chunk", lambda x: x.round().long()), "accept"),
    ("action_chunk", "NaN", _poke("action_chunk", math.nan), "action_chunk"),
    ("action_chunk", "inf", _poke("action_chunk", math.inf), "action_chunk"),
    ("action_chunk", "-inf", _poke("action_chunk", -math.inf), "action_chunk"),
    ("action_chunk", "horizon - 1", _set("action_chunk", lambda x: x[:, 1:]), "action_chunk"),
    ("action_chunk", "dim + 1", _set("action_chunk", lambda x: torch.cat([x, x[..., :1]], -1)), "action_chunk"),
    pytest.param("action_chunk", "1e6", _poke("action_chunk", 1e6), "action_chunk", marks=pytest.mark.xfail(
        strict=True, reason="issue 25: actions far outside the normaliser's fitted range train silently")),
    ("tracks", "float64", _set("tracks", lambda x: x.double()), "accept"),
    ("tracks", "int64", _set("tracks", lambda x: x.round().long()), "accept"),
    ("tracks", "just off the frame", _poke("tracks", -30.0), "accept"),
    ("tracks", "1e6", _poke("tracks", 1e6), "tracks"),
    ("tracks", "-1e6", _poke("tracks", -1e6), "tracks"),
    ("tracks", "NaN", _poke("tracks", math.nan), "tracks"),
    ("tracks", "inf", _poke("tracks", math.inf), "tracks"),
    ("tracks", "no xy", _set("tracks", lambda x: x[..., 0]), "tracks"),
    ("tracks", "fewer points", _set("tracks", lambda x: x[:, :, 1:]), "tracks"),
    ("visibility", "float 0/1", _set("visibility", lambda x: x.float()), "accept"),
    ("visibility", "int64 0/1", _set("visibility", lambda x: x.long()), "accept"),
    ("visibility", "0..255 mask", _set("visibility", lambda x: x.to(torch.uint8) * 255), "visibility"),
    ("visibility", "-1", _poke("visibility", -1.0, torch.float32), "visibility"),
    ("visibility", "NaN", _poke("visibility", math.nan, torch.float32), "visibility"),
    ("visibility", "fewer steps", _set("visibility", lambda x: x[:, 1:]), "visibility"),
    ("action_mask", "float", lambda b: b.set("action_mask", torch.ones(B, 19)), "accept"),
    ("is_action_free", "bool", lambda b: b.set("is_action_free", torch.tensor([True, False])), "accept"),
]

STATE_CASES = [
    ("state", "float32", _set("state", lambda x: x), "accept"),
    ("state", "float64", _set("state", lambda x: x.double()), "accept"),
    ("state", "int64", _set("state", lambda x: x.long()), "accept"),
    ("state", "NaN", _poke("state", math.nan), "state"),
    ("state", "inf", _poke("state", math.inf), "state"),
    ("state", "dim + 1", _set("state", lambda x: torch.zeros(B, 4)), "state"),
    ("state", "rank + 1", _set("state", lambda x: x[:, None]), "state"),
    ("state", "missing", lambda b: b.del_("state"), "state"),
]

TASK_CASES = [
    ("task_index", "long", _set("task_index", lambda x: x), "accept"),
    ("task_index", "int32", _set("task_index", lambda x: x.int()), "accept"),
    ("task_index", "[B, 1]", _set("task_index", lambda x: x[:, None]), "accept"),
    ("task_index", "float", _set("task_index", lambda x: x.float() + 0.5), "task_index"),
    ("task_index", "bool", _set("task_index", lambda x: x > 0), "task_index"),
    ("task_index", "out of range", _set("task_index", lambda x: x + 2), "task_index"),
    ("task_index", "negative", _set("task_index", lambda x: x - 1), "task_index"),
    ("task_index", "missing", lambda b: b.del_("task_index"), "task_index"),
]


def _check(loss, apply, expected):
    batch = _batch(loss)
    apply(batch)
    if expected == "accept":
        out = loss(batch)
        assert all(torch.isfinite(v) for k, v in out.items() if k.startswith("loss_"))
        return
    with pytest.raises((ValueError, TypeError, KeyError)) as err:
        loss(batch)
    assert expected in str(err.value), f"the error does not name {expected!r}: {err.value}"


@pytest.mark.parametrize("key,variant,apply,expected", CASES, ids=[
    f"{c.values[0]}-{c.values[1]}" if hasattr(c, "values") else f"{c[0]}-{c[1]}" for c in CASES])
def test_batch_entries(losses, key, variant, apply, expected):
    _check(losses["plain"], apply, expected)


@pytest.mark.parametrize("key,variant,apply,expected", STATE_CASES, ids=[f"{c[0]}-{c[1]}" for c in STATE_CASES])
def test_state(losses, key, variant, apply, expected):
    _check(losses["state"], apply, expected)


@pytest.mark.parametrize("key,variant,apply,expected", TASK_CASES, ids=[f"{c[0]}-{c[1]}" for c in TASK_CASES])
def test_task_index(losses, key, variant, apply, expected):
    _check(losses["task"], apply, expected)


# --- config fields -------------------------------------------------------------------------------
@pytest.mark.parametrize("fields,name", [
    ({"image_size": 0}, "image_size"),
    ({"image_size": 63}, "image_size"),
    ({"lambda_track": -1.0}, "lambda_track"),
    ({"task_conditioning": "embedding"}, "task_names"),
    ({"task_conditioning": "bogus"}, "task_conditioning"),
    ({"lambda_track": math.nan}, "lambda_track"),
    ({"track_displacement_scale": math.inf}, "track_displacement_scale"),
    ({"task_conditioning": "embedding", "task_names": "pick"}, "task_names"),
    ({"task_conditioning": "embedding", "task_names": ("a", "a")}, "task_names"),
    ({"task_conditioning": "embedding", "task_names": ("a", "")}, "task_names"),
    ({"task_conditioning": "embedding", "task_names": ("caf\u00e9", "cafe\u0301")}, "task_names"),
], ids=lambda v: str(v) if isinstance(v, str) else None)
def test_config_fields(fields, name):
    with pytest.raises((ValueError, TypeError)) as err:
        JOPATConfig.tiny(depth=1, **fields)
    assert name in str(err.value), f"the error does not name {name!r}: {err.value}"


@pytest.mark.parametrize("weights,name", [({"lambda_track": math.nan}, "track"), ({"lambda_track": math.inf}, "track"),
                                          ({"lambda_action": -1.0}, "action"), ({"lambda_bogus": 1.0}, "bogus")])
def test_loss_weights(losses, weights, name):
    kwargs = weights if "bogus" not in next(iter(weights)) else {"loss_weights": {"bogus": 1.0}}
    with pytest.raises(ValueError, match=name):
        JOPATLoss(losses["plain"].world_model, **kwargs)


# --- file contents -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def saved(losses, tmp_path_factory):
    d = tmp_path_factory.mktemp("model") / "tiny"
    losses["plain"].world_model.save_pretrained(d)
    return d


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("name,damage", [
    ("model.safetensors", lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])),
    ("model.safetensors", lambda p: p.write_bytes(b"")),
    ("model.safetensors", lambda p: p.write_bytes(b"\xff" * 64)),
    ("config.json", lambda p: p.write_text(p.read_text()[:20])),
    ("config.json", lambda p: p.write_text("[]")),
    ("model.safetensors", lambda p: p.unlink()),
], ids=["weights-half", "weights-empty", "weights-garbage", "config-truncated", "config-not-a-dict", "weights-missing"])
def test_damaged_model_directory_is_refused_naming_the_file(saved, tmp_path, name, damage):
    d = _copy(saved, tmp_path / "m")
    damage(d / name)
    with pytest.raises((ValueError, FileNotFoundError, OSError)) as err:
        JOPATWorldModel.from_pretrained(d)
    assert str(d) in str(err.value) or name in str(err.value), err.value


def test_truncated_checkpoint_file_is_refused_naming_it(tmp_path):
    from jopat_rl.checkpoint_io import read_checkpoint

    p = tmp_path / "model_ema.pt"
    torch.save({"state_dict": {"w": torch.zeros(8)}, "config": {}}, p)
    p.write_bytes(p.read_bytes()[:40])
    with pytest.raises(Exception) as err:
        read_checkpoint(p)
    assert "model_ema.pt" in str(err.value), err.value


def test_valid_model_directory_loads_the_same_weights(saved, losses):
    model = JOPATWorldModel.from_pretrained(saved)
    own = losses["plain"].world_model.trainable_state_dict()
    assert all(torch.equal(v, model.trainable_state_dict()[k]) for k, v in own.items())
