"""Absurd configs and hostile model files: refused before anything is allocated or run, naming the input."""
import json
import subprocess
import sys
import textwrap
import unicodedata

import pytest
import torch
from safetensors.torch import load_file, save_file

from jopat_rl import JOPATConfig
from jopat_rl.modules import JOPATWorldModel
from jopat_rl.modules.task_encoder import task_index_of

SMALL = dict(depth=1, state_dim=2, task_conditioning="embedding", task_names=("a", "b"))

# Each field of a saved config.json set to a size that would allocate far more than the test's limit.
ABSURD = {
    "hidden_dim": 10**9, "depth": 10**6, "num_registers": 10**9, "image_size": 2**20, "track_grid": [2**20, 2**20],
    "action_dim": 10**9, "obs_history": 10**9, "num_train_timesteps": 10**9, "action_horizon": 10**8,
    "state_dim": 10**9, "num_views": 10**6, "latent_channels": 10**9, "track_horizon": 10**8,
    # within every per-field bound, but ~2e11 parameters: refused by comparing with the weights' shapes
    "__big__": {"hidden_dim": 16384, "num_heads": 64, "depth": 256},
}


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("model") / "m"
    JOPATWorldModel(JOPATConfig.tiny(**SMALL)).save_pretrained(d)
    return d


_BOMB = textwrap.dedent("""
    import json, resource, shutil, sys, tempfile
    from pathlib import Path
    import torch
    from jopat_rl.modules import JOPATWorldModel
    src, absurd = Path(sys.argv[1]), json.loads(sys.argv[2])
    vm = int([ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmSize')][0]) * 1024
    resource.setrlimit(resource.RLIMIT_AS, (vm + 3 * 2**30, resource.RLIM_INFINITY))
    try:  # the limit bites: 4 GiB cannot be allocated any more
        torch.empty(2**30, dtype=torch.float32); print('LIMIT NOT ACTIVE'); sys.exit(3)
    except RuntimeError:
        pass
    JOPATWorldModel.from_pretrained(src)  # the valid directory still loads under the limit
    for field, value in absurd.items():
        d = Path(tempfile.mkdtemp()) / 'm'
        shutil.copytree(src, d)
        meta = json.loads((d / 'config.json').read_text())
        meta['config'].update(value if field == '__big__' else {field: value})
        (d / 'config.json').write_text(json.dumps(meta))
        try:
            JOPATWorldModel.from_pretrained(d)
        except ValueError as err:
            print(field, 'REFUSED', ' '.join(str(err).split())[-240:])
        except MemoryError as err:
            print(field, 'MEMORY', err)
        else:
            print(field, 'LOADED')
""")


def test_absurd_config_json_fields_are_refused_before_any_allocation(model_dir):
    out = subprocess.run([sys.executable, "-c", _BOMB, str(model_dir), json.dumps(ABSURD)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = dict(ln.split(" ", 1) for ln in out.stdout.splitlines())
    assert set(lines) == set(ABSURD), out.stdout
    for field, line in lines.items():
        assert line.startswith("REFUSED"), f"{field}: {line}"
        if field != "__big__":
            assert f"{field}=" in line, f"{field}: the error must name the field: {line}"
    assert "vs [16384" in lines["__big__"] and "nothing was loaded" in lines["__big__"]


@pytest.mark.parametrize("field,value", [("hidden_dim", 10**9), ("depth", 10**6), ("num_train_timesteps", 10**9),
                                         ("image_size", 2**20), ("track_grid", (2**20, 2**20)),
                                         ("action_horizon", 10**8)])
def test_config_refuses_sizes_no_model_can_have(field, value):
    with pytest.raises(ValueError, match=rf"{field}=.* must be"):
        JOPATConfig.tiny(**{field: value})


@pytest.mark.parametrize("field,value", [("lambda_track", float("nan")), ("track_displacement_scale", float("inf")),
                                         ("lambda_action", float("inf")), ("mlp_ratio", float("inf")),
                                         ("clip_track", float("inf"))])
def test_config_refuses_non_finite_numbers(field, value):
    with pytest.raises(ValueError, match=rf"{field}=(nan|inf)"):
        JOPATConfig.tiny(**{field: value})


@pytest.mark.parametrize("names,match", [("pick", "must be a list of task strings"), (("a", ""), "empty name"),
                                         (("a", "b", "a"), r"\['a'\] more than once"),
                                         (("caf\u00e9", "cafe\u0301"), "more than once"), (("a", 3), "task strings")])
def test_config_refuses_bad_task_names(names, match):
    with pytest.raises(ValueError, match=match):
        JOPATConfig.tiny(task_conditioning="embedding", task_names=names)


def test_task_names_compare_in_nfc():
    nfc, nfd = unicodedata.normalize("NFC", "café"), unicodedata.normalize("NFD", "café")
    assert nfc != nfd
    assert task_index_of(("pick", nfc), nfd).item() == 1 and task_index_of(("pick", nfd), [nfc]).tolist() == [1]
    with pytest.raises(KeyError, match="ascii"):
        task_index_of(("pick",), "plac\u0301e")


def test_valid_configs_are_unchanged():
    assert JOPATConfig.paper_architecture() == JOPATConfig.from_dict(JOPATConfig.paper_architecture().to_dict())
    cfg = JOPATConfig.tiny(task_conditioning="embedding", task_names=["pick", "place"], lambda_track=0.0)
    assert cfg.task_names == ("pick", "place")


def test_lerobot_overrides_get_the_same_bounds():
    pytest.importorskip("lerobot")
    from jopat_rl.lerobot.configuration_jopat import JOPATLeRobotConfig

    with pytest.raises(ValueError, match=r"hidden_dim=1000000000 must be <= 16384"):
        JOPATLeRobotConfig(device="cpu", overrides={"hidden_dim": 10**9})


def _rewrite_weights(d, change):
    state = load_file(str(d / "model.safetensors"))
    change(state)
    save_file(state, str(d / "model.safetensors"), metadata={"format": "pt"})
    meta = json.loads((d / "config.json").read_text())
    meta["weights"].pop("sha256")  # as if the file had been written with the bad values
    (d / "config.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("how,match", [
    (lambda t: t.__setitem__("action_head.weight", t["action_head.weight"].to(torch.int64)), "stored as torch.int64"),
    (lambda t: t.__setitem__("action_head.bias", t["action_head.bias"] > 0), "stored as torch.bool"),
    (lambda t: t["action_head.weight"].view(-1).__setitem__(0, float("nan")), "1 of .* values are NaN or inf"),
])
@pytest.mark.parametrize("route", ["from_pretrained", "load"])
def test_weights_of_the_wrong_dtype_or_nan_are_refused(model_dir, tmp_path, how, match, route):
    import shutil

    d = tmp_path / "m"
    shutil.copytree(model_dir, d)
    _rewrite_weights(d, how)
    if route == "load":  # the same weights as a JOPATWorldModel.save file
        cfg = json.loads((d / "config.json").read_text())["config"]
        torch.save({"config": cfg, "state_dict": load_file(str(d / "model.safetensors"))}, tmp_path / "m.pt")
        d = tmp_path / "m.pt"
    with pytest.raises(ValueError, match=rf"action_head\.(weight|bias): {match}.*nothing was loaded"):
        JOPATWorldModel.load(d)


def test_text_encoder_folder_with_remote_code_is_refused_without_asking(tmp_path, monkeypatch):
    pytest.importorskip("transformers")
    from jopat_rl.modules import TextTaskEncoder

    marker = tmp_path / "ran-code"
    d = tmp_path / "text"
    d.mkdir()
    code = f"open({str(marker)!r}, 'w')\nfrom transformers import PretrainedConfig\n" \
           "class EvilConfig(PretrainedConfig):\n    model_type = 'evil-model'\n"
    (d / "configuration_evil.py").write_text(code)
    (d / "config.json").write_text(json.dumps({"model_type": "evil-model", "auto_map": {
        "AutoConfig": "configuration_evil.EvilConfig", "AutoModel": "configuration_evil.EvilConfig",
        "AutoTokenizer": ["configuration_evil.EvilConfig", None]}}))
    asked = []
    monkeypatch.setattr("builtins.input", lambda *a: asked.append(a) or "y")
    with pytest.raises(ValueError, match="trust_remote_code"):
        TextTaskEncoder(d, ["pick"])
    assert not asked and not marker.exists()
