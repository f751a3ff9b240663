"""Modalities as parts: a new modality and a swapped track tokeniser from outside the package, and the
proof that the built-in presets compute what they computed before the parts existed (parameter counts,
initial weights, state-dict layout, per-step losses and samples)."""

import copy
import hashlib
import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from jopat_rl import VARIANTS, JOPATConfig
from jopat_rl.modules import JointDiT, JOPATWorldModel, ModalityPart, ObservationEncoder, default_parts
from jopat_rl.modules.track_patchifier import TrackPatchifier
from jopat_rl.objectives import JOPATLoss

ABLATIONS = ("joint", "latent_only", "track_only", "no_visibility", "action_only")
OLD_LAYOUT = Path(__file__).parent / "data" / "old_state_dict_layout.json"  # keys and shapes, same old code

# Computed on the code before the modality parts (the flat world model that branched on
# cfg.variant), with the recipe in _init_hash / _three_steps below: the redesign must reproduce them.
PARAMS = {
    "tiny/joint": 4138426,
    "tiny/latent_only": 4035108,
    "tiny/track_only": 4062106,
    "tiny/no_visibility": 4131976,
    "tiny/action_only": 3958788,
    "paper_architecture/joint": 147217149,
    "paper_architecture/latent_only": 145453671,
    "paper_architecture/track_only": 145638109,
    "paper_architecture/no_visibility": 147178699,
    "paper_architecture/action_only": 143874631,
}
INIT_SHA256 = {
    "tiny/joint": "e9b86a260d044c17951eac6eb5a0409da68f765954b0a3c0fd1f83487e5ec0cf",
    "tiny/latent_only": "b79372929269bc8b5b4fd1d68eb1ba3824fbcf515cea8ba1f77237b800322ca6",
    "tiny/track_only": "bfbe27f8ccf874f3d075811a4e616ec82350c44702b9ed0ae9e3c4c584e0e9da",
    "tiny/no_visibility": "377e1b1cbcd1394717c5cccfa28f1501278f5960cf42831cf0fdb2616c0a90d5",
    "tiny/action_only": "b35e119b2e076f7330ca80be3bece193a9c75c1cdda431e1b311a3d7d126c48d",
    "paper_architecture/joint": "94cfdcdf2e5ce2f8d58a36af6f1675efdce1d3e502a09335de5e0a5c99009ff1",
    "paper_architecture/latent_only": "7ac1c8ada6b09a166bb06835417a1ed30e9e97740abb79ead5b6e5e0f6cc36d7",
    "paper_architecture/track_only": "bc8c3d225cdcfe1bfc954ee5a69e58d2df5c7b555966cd68657a9084dd6de9b2",
    "paper_architecture/no_visibility": "d1a87bb38610f9397abb1029c82132e9d82c00c79d558be4b3b2c6c6d42474f0",
    "paper_architecture/action_only": "590c0ec98f4cb74b0a367d1a81563bdf4f7ee45bfc8573a812ba04d411ad8cda",
}
# Per-step loss terms of 3 Adam steps on _batch (seed 123), then the sums of a predict (generator seed 5).
LOSS_STEPS = {
    "joint": [
        {
            "loss_action": 0.9037631154060364,
            "loss_latent": 1.010865330696106,
            "loss_track": 10.266465187072754,
            "loss_visibility": 0.6931472420692444,
            "visibility_accuracy": 0.31174999475479126,
            "action_free_fraction": 0.3333333432674408,
        },
        {
            "loss_action": 0.8674964904785156,
            "loss_latent": 0.9919947981834412,
            "loss_track": 10.10566234588623,
            "loss_visibility": 0.6867549419403076,
            "visibility_accuracy": 0.703249990940094,
            "action_free_fraction": 0.3333333432674408,
        },
        {
            "loss_action": 0.9445502758026123,
            "loss_latent": 0.9829890131950378,
            "loss_track": 9.926103591918945,
            "loss_visibility": 0.6798756122589111,
            "visibility_accuracy": 0.703249990940094,
            "action_free_fraction": 0.3333333432674408,
        },
    ],
    "latent_only": [
        {
            "loss_action": 0.9037631154060364,
            "loss_latent": 1.010865330696106,
            "action_free_fraction": 0.3333333432674408,
        },
        {
            "loss_action": 1.1470752954483032,
            "loss_latent": 0.9832097887992859,
            "action_free_fraction": 0.3333333432674408,
        },
        {
            "loss_action": 0.8663680553436279,
            "loss_latent": 0.9266822934150696,
            "action_free_fraction": 0.3333333432674408,
        },
    ],
    "track_only": [
        {
            "loss_action": 0.9037631154060364,
            "loss_track": 10.266465187072754,
            "loss_visibility": 0.6931472420692444,
            "visibility_accuracy": 0.31174999475479126,
            "action_free_fraction": 0.3333333432674408,
        },
        {
            "loss_action": 1.0020852088928223,
            "loss_track": 10.105403900146484,
            "loss_visibility": 0.6866151094436646,
            "visibility_accuracy": 0.6997500061988831,
            "action_free_fraction": 0.3333333432674408,
        },
        {
            "loss_action": 1.0175881385803223,
            "loss_track": 9.895758628845215,
            "loss_visibility": 0.6787772178649902,
            "visibility_accuracy": 0.6959999799728394,
            "action_free_fraction": 0.3333333432674408,
        },
    ],
    "no_visibility": [
        {
            "loss_action": 0.9037631154060364,
            "loss_latent": 1.010865330696106,
            "loss_track": 10.266465187072754,
            "action_free_fraction": 0.3333333432674408,
        },
        {
            "loss_action": 0.867887020111084,
            "loss_latent": 0.9918997883796692,
            "loss_track": 10.105351448059082,
            "action_free_fraction": 0.3333333432674408,
        },
        {
            "loss_action": 0.9449060559272766,
            "loss_latent": 0.9830136299133301,
            "loss_track": 9.925768852233887,
            "action_free_fraction": 0.3333333432674408,
        },
    ],
    "action_only": [
        {"loss_action": 0.9037631154060364, "action_free_fraction": 0.3333333432674408},
        {"loss_action": 0.8232331275939941, "action_free_fraction": 0.3333333432674408},
        {"loss_action": 0.8690225481987, "action_free_fraction": 0.3333333432674408},
    ],
}
PREDICT_SUM = {
    "joint": {
        "action": -4.071422453969717,
        "latent": 569.7218842487782,
        "track": 237570.04102504253,
        "visibility": 265.48948649142403,
    },
    "latent_only": {"action": -6.185390025377274, "latent": 573.6371614095988},
    "track_only": {"action": -4.419282164424658, "track": 241034.45194220543, "visibility": 321.780224324204},
    "no_visibility": {"action": -3.7837969549000263, "latent": 569.2685797382146, "track": 238093.9212502241},
    "action_only": {"action": -4.179152265191078},
}


def _batch(cfg, b=3):
    g = torch.Generator().manual_seed(7)
    s = cfg.image_size
    return TensorDict(
        {
            "pixels_history": torch.randint(0, 256, (b, cfg.obs_history, 3, s, s), dtype=torch.uint8, generator=g),
            "future_pixels": torch.randint(0, 256, (b, cfg.latent_frames, 3, s, s), dtype=torch.uint8, generator=g),
            "tracks": torch.rand(b, cfg.track_horizon, cfg.num_track_points, 2, generator=g) * s,
            "visibility": torch.rand(b, cfg.track_horizon, cfg.num_track_points, generator=g) > 0.3,
            "action_chunk": torch.rand(b, cfg.action_horizon, cfg.action_dim, generator=g) * 2 - 1,
            "is_action_free": torch.tensor([False, True, False][:b]),
            "track_mask": torch.rand(b, cfg.track_horizon, generator=g) > 0.2,
        },
        batch_size=[b],
    )


def _init_hash(model) -> str:
    sd = model.state_dict()
    h = hashlib.sha256()
    for k in sorted(sd):
        h.update(k.encode())
        h.update(sd[k].detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def _three_steps(model, batch, loss=None):
    loss = JOPATLoss(model) if loss is None else loss
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    torch.manual_seed(123)
    steps = []
    for _ in range(3):
        out = loss(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        steps.append({k: v.item() for k, v in out.items()})
        opt.zero_grad()
        total.backward()
        opt.step()
    return steps


# ---------------------------------------------------------------- a new modality from outside the package
class ProprioPart(ModalityPart):
    """Future proprioception ``[B, K, P]``: one token per step, standardised by fixed statistics held in
    a child module (so that the model registers, moves and saves them)."""

    def __init__(self, horizon, dim, hidden_dim, loss_weight=1.0):
        super().__init__(
            "proprio",
            sample_shape=(horizon, dim),
            num_tokens=horizon,
            loss_weight=loss_weight,
            target_key="future_proprio",
            mask_key="proprio_mask",
        )
        self.stats = nn.Module()
        self.stats.register_buffer("scale", torch.full((dim,), 2.0))
        self.tokenizer = nn.Sequential(nn.Linear(dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, hidden_dim))
        self.head = nn.Linear(hidden_dim, dim)

    def normalize(self, raw):
        return raw / self.stats.scale

    def denormalize(self, x):
        return x * self.stats.scale


def test_a_new_modality_trains_three_steps_and_samples():
    cfg = JOPATConfig.tiny(variant="track_only", depth=2)
    parts = {**default_parts(cfg), "proprio": ProprioPart(cfg.action_horizon, 6, cfg.hidden_dim)}
    model = JOPATWorldModel(cfg, parts=parts)
    assert model.modalities == ("action", "track", "proprio") and "proprio" in model.parts
    assert model.dit.slices["proprio"] == slice(19 + 40, 19 + 40 + 19)  # its tokens are in the sequence
    assert {"proprio_in.0.weight", "proprio_head.weight", "proprio_stats.scale"} <= set(model.state_dict())
    batch = _batch(cfg)
    batch["future_proprio"] = torch.randn(3, cfg.action_horizon, 6)
    batch["proprio_mask"] = torch.tensor([True, True, False])
    loss = JOPATLoss(model, loss_weights={"proprio": 0.5})
    assert "future_proprio" in loss.in_keys and "loss_proprio" in loss.out_keys
    before = model.proprio_head.weight.detach().clone()
    steps = _three_steps(model, batch, loss)
    assert all(torch.isfinite(torch.tensor(s["loss_proprio"])) and s["loss_proprio"] > 0 for s in steps)
    assert not torch.equal(before, model.proprio_head.weight)  # trained
    # the third sample's mask is False: its proprio target does not change the loss
    batch["future_proprio"][2] = 1e3
    torch.manual_seed(0)
    a = loss(batch)["loss_proprio"]
    batch["future_proprio"][2] = -1e3
    torch.manual_seed(0)
    torch.testing.assert_close(loss(batch)["loss_proprio"], a)
    out = model.eval().predict(batch["pixels_history"][:2], generator=torch.Generator().manual_seed(0))
    assert out["proprio"].shape == (2, cfg.action_horizon, 6) and torch.isfinite(out["proprio"]).all()
    assert set(out) == {"action", "track", "proprio", "visibility"}
    twin = copy.deepcopy(model)  # as the EMA copies a model: the parts follow their modules
    assert twin.parts["proprio"].head is twin.proprio_head and twin.proprio_head is not model.proprio_head
    fast = model.predict(batch["pixels_history"][:2], generator=torch.Generator().manual_seed(0), fast=True)
    torch.testing.assert_close(fast["proprio"], out["proprio"], atol=1e-4, rtol=1e-4)
    with pytest.raises(KeyError, match="future_proprio"):
        loss(batch.exclude("future_proprio"))


def test_a_part_must_hold_its_tensors_in_child_modules():
    cfg = JOPATConfig.tiny(variant="action_only", depth=1)
    bad = ProprioPart(cfg.action_horizon, 6, cfg.hidden_dim)
    bad.register_buffer("offset", torch.zeros(6))
    with pytest.raises(ValueError, match=r"part 'proprio' holds \['offset'\] directly"):
        JOPATWorldModel(cfg, parts={**default_parts(cfg), "proprio": bad})
    with pytest.raises(ValueError, match="must hold a diffused 'action' part"):
        JOPATWorldModel(cfg, parts={"proprio": ProprioPart(cfg.action_horizon, 6, cfg.hidden_dim)})


# ---------------------------------------------------------------- a swapped track tokeniser
class CountingTrackTokenizer(nn.Module):
    """A user's track tokeniser: the patchifier's token layout through a learned gate, counting its calls."""

    def __init__(self, cfg):
        super().__init__()
        self.patchify = TrackPatchifier.from_config(cfg)
        self.gate = nn.Parameter(torch.full((cfg.hidden_dim,), 0.5))
        self.calls = 0

    def forward(self, tracks):
        self.calls += 1
        return self.patchify(tracks) * self.gate


def test_the_track_tokenizer_is_swapped_by_a_constructor_argument():
    cfg = JOPATConfig.tiny(depth=2)
    tok = CountingTrackTokenizer(cfg)
    model = JOPATWorldModel(cfg, track_tokenizer=tok)
    assert model.track_in is tok and model.parts["track"].tokenizer is tok
    assert {"track_in.gate", "track_in.patchify.conv.weight"} <= set(model.state_dict())
    batch = _batch(cfg)
    steps = _three_steps(model, batch)
    assert tok.calls == 3 and tok.gate.grad is not None
    assert not torch.equal(tok.gate.detach(), torch.full_like(tok.gate, 0.5))  # trained through the loss
    model.eval().predict(batch["pixels_history"][:1], generator=torch.Generator().manual_seed(0))
    assert tok.calls == 3 + cfg.num_inference_steps
    # it is what the model computes with: another gate, another loss
    with torch.no_grad():
        tok.gate.mul_(3.0)
    torch.manual_seed(123)
    assert JOPATLoss(model)(batch)["loss_track"].item() != pytest.approx(steps[-1]["loss_track"], rel=1e-3)
    with pytest.raises(ValueError, match="has no track part"):
        JOPATWorldModel(cfg.replace(variant="latent_only"), track_tokenizer=CountingTrackTokenizer(cfg))


def test_tracks_without_visibility_alone_is_a_preset():
    cfg = JOPATConfig.tiny(variant="track_no_visibility", depth=1)
    assert (cfg.has_track, cfg.has_visibility, cfg.has_latent) == (True, False, False)
    model = JOPATWorldModel(cfg)
    assert tuple(model.parts) == ("action", "track") and not hasattr(model, "visibility_head")
    out = JOPATLoss(model)(_batch(cfg))
    assert sorted(k for k in out.keys() if k.startswith("loss_")) == ["loss_action", "loss_track"]


# ---------------------------------------------------------------- the presets compute what they computed
@pytest.mark.parametrize("variant", ABLATIONS)
def test_parameter_counts_of_the_ablation_presets_are_unchanged(variant):
    tiny = JOPATConfig.tiny(variant=variant)
    assert sum(p.numel() for p in JOPATWorldModel(tiny).parameters()) == PARAMS[f"tiny/{variant}"]
    # the paper's shapes on the meta device (no memory, no init): the model is its encoder, parts and DiT
    paper = JOPATConfig.paper_architecture(variant=variant)
    with torch.device("meta"):
        parts = default_parts(paper)
        counts = {n: p.num_tokens for n, p in parts.items() if p.diffused}
        pieces = [
            ObservationEncoder(paper),
            *parts.values(),
            JointDiT.from_config(paper, {**counts, "register": paper.num_registers}),
        ]
    assert sum(p.numel() for m in pieces for p in m.parameters()) == PARAMS[f"paper_architecture/{variant}"]


@pytest.mark.parametrize("variant", ABLATIONS)
def test_initial_weights_and_losses_match_the_old_code(variant):
    cfg = JOPATConfig.tiny(variant=variant)
    torch.manual_seed(0)
    model = JOPATWorldModel(cfg)
    assert _init_hash(model) == INIT_SHA256[f"tiny/{variant}"]
    batch = _batch(cfg)
    steps = _three_steps(model, batch)
    for got, want in zip(steps, LOSS_STEPS[variant]):
        assert list(got) == list(want)  # the same terms, in the same order
        for k in want:
            assert got[k] == pytest.approx(want[k], rel=1e-6, abs=1e-7), k
    out = model.eval().predict(batch["pixels_history"][:2], generator=torch.Generator().manual_seed(5))
    assert {k: v.double().sum().item() for k, v in out.items()} == pytest.approx(PREDICT_SUM[variant], rel=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ABLATIONS)
def test_paper_architecture_initial_weights_match_the_old_code(variant):
    cfg = JOPATConfig.paper_architecture(variant=variant)
    torch.manual_seed(0)
    model = JOPATWorldModel(cfg)
    assert sum(p.numel() for p in model.parameters()) == PARAMS[f"paper_architecture/{variant}"]
    assert _init_hash(model) == INIT_SHA256[f"paper_architecture/{variant}"]


@pytest.mark.parametrize("preset", [f"tiny/{v}" for v in ABLATIONS] + ["paper_architecture/joint"])
def test_a_state_dict_of_the_old_layout_loads_strictly(preset):
    old = json.loads(OLD_LAYOUT.read_text())[preset]
    name, variant = preset.split("/")
    model = JOPATWorldModel(getattr(JOPATConfig, name)(variant=variant))
    own = model.state_dict()
    assert [(k, list(v.shape)) for k, v in own.items()] == [tuple(kv) for kv in old]  # keys, order, shapes
    g = torch.Generator().manual_seed(1)
    state = {k: torch.randn(tuple(s), generator=g).to(own[k].dtype) for k, s in old}
    model.load_state_dict(state, strict=True)
    for k, v in model.state_dict().items():
        assert torch.equal(v, state[k]), k


def test_variants_are_the_presets_of_parts():
    from jopat_rl.config import VARIANT_PARTS

    assert set(ABLATIONS) < set(VARIANTS) == set(VARIANT_PARTS)
    for v in VARIANTS:
        assert tuple(JOPATWorldModel(JOPATConfig.tiny(variant=v, depth=1)).parts) == VARIANT_PARTS[v]


@pytest.mark.parametrize(
    "module",
    [f"jopat_rl.modules.{m}" for m in ("modality", "parts", "world_model", "joint_dit", "track_patchifier",
                                       "latent_encoder", "fast_sampling")] + ["jopat_rl.objectives.jopat_loss"],
)
def test_docstring_examples_run(module):
    import doctest
    import importlib

    res = doctest.testmod(importlib.import_module(module))
    assert res.attempted > 0 and res.failed == 0
