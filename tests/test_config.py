import pytest

from jopat_rl import VARIANTS, JOPATConfig
from jopat_rl.training import TrainConfig


@pytest.fixture()
def paper_weights(tmp_path, monkeypatch):
    """Stand-in weights in the real layouts, in the default weights directory (tests/test_pretrained_weights.py)."""
    from test_pretrained_weights import make_weights_dir

    monkeypatch.setenv("JOPAT_WEIGHTS", str(make_weights_dir(tmp_path / "weights")))
    return tmp_path / "weights"


def test_paper_preset_matches_hyperparameter_table(paper_weights):
    c = JOPATConfig.paper()
    # the paper's encoders: frozen SDXL VAE latents, ImageNet ResNet-18 (from the weights directory)
    assert (c.latent_encoder, c.latent_encoder_path) == ("sdxl_vae", str(paper_weights / "sdxl-vae"))
    assert c.encoder_weights == str(paper_weights / "resnet18-f37072fd.pth")
    assert JOPATConfig.paper(encoder_backbone="cnn").encoder_weights is None  # the ImageNet file is ResNet-18's
    assert (c.image_size, c.obs_history, c.future_offset) == (224, 2, 16)
    assert (c.action_horizon, c.track_horizon, c.executed_prefix) == (19, 19, 8)
    assert (c.latent_size, c.latent_channels) == (28, 4)
    assert c.track_grid == (25, 25) and c.num_track_points == 625 and c.track_patch == (2, 5, 5)
    assert (c.depth, c.hidden_dim, c.num_heads, c.mlp_ratio, c.num_registers) == (12, 768, 12, 4.0, 8)
    assert (c.beta_schedule, c.num_train_timesteps, c.num_inference_steps) == ("squaredcos_cap_v2", 100, 10)
    # the optimisation rows of the table live in TrainConfig's presets, not in the model config
    pre, ft = TrainConfig.paper_pretrain(), TrainConfig.paper_finetune()
    assert (pre.lr, pre.weight_decay, pre.betas) == (1e-4, 1e-6, (0.9, 0.999))
    assert (ft.lr, ft.weight_decay, ft.betas) == (1e-4, 1e-6, (0.9, 0.999))
    assert (pre.batch_size, ft.batch_size, pre.warmup_steps, ft.warmup_steps) == (144, 72, 1000, 1000)
    assert (pre.schedule, ft.schedule) == ("constant", "cosine")
    assert c.lambda_action == c.lambda_latent == c.lambda_track == c.lambda_visibility == 1.0
    assert c.encoder_backbone == "resnet18" and c.state_dim == 0
    # 19 + 1 replicated step = 20 = 10 time patches; 25/5 = 5 -> 10 * 5 * 5 track tokens.
    assert c.num_tokens == {"action": 19, "latent": 196, "track": 250, "register": 8}
    # paper_architecture: the same table with the weight-free stand-ins, and nothing else changed
    a = JOPATConfig.paper_architecture()
    assert (a.latent_encoder, a.latent_encoder_path, a.encoder_weights) == ("pooled_pixels", None, None)
    assert a == c.replace(latent_encoder="pooled_pixels", latent_encoder_path=None, encoder_weights=None)


def test_paper_preset_needs_its_weights(tmp_path, monkeypatch):
    from jopat_rl.pretrained_weights import MissingWeightsError

    monkeypatch.setenv("JOPAT_WEIGHTS", str(tmp_path))
    with pytest.raises(MissingWeightsError, match=r"\(sdxl_vae, resnet18\)"):
        JOPATConfig.paper()
    JOPATConfig.paper_architecture()  # needs no file


def test_tiny_preset_is_valid_and_small():
    c = JOPATConfig.tiny()
    assert c.sequence_length < 100 and c.depth <= 4


def test_round_trip_through_dict():
    c = JOPATConfig.tiny(variant="track_only", task_conditioning="embedding", task_names=("a", "b"))
    assert JOPATConfig.from_dict(c.to_dict()) == c
    # YAML gives lists for tuples.
    d = c.to_dict()
    d["track_grid"] = list(d["track_grid"])
    assert JOPATConfig.from_dict(d) == c


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(track_grid=(24, 25)), r"track_grid=\(24, 25\) is not divisible by the track patch"),
        (dict(track_time_padding=0), r"19 cannot be tiled by the time patch 2; use track_time_padding=1"),
        (dict(track_horizon=18), r"18 \+ track_time_padding=1 = 19 cannot be tiled"),
        (dict(image_size=220), r"image_size=220 is not divisible by the latent downsampling 8"),
        (dict(hidden_dim=100), r"hidden_dim=100 is not divisible by num_heads=12"),
        (dict(variant="video"), r"variant='video' is not one of"),
        (dict(executed_prefix=20), r"executed_prefix=20 must lie in \[1, action_horizon=19\]"),
        (dict(latent_encoder="sdxl_vae"), r"needs latent_encoder_path"),
        (dict(task_conditioning="embedding"), r"needs task_names"),
        (dict(num_inference_steps=200), r"num_inference_steps=200"),
        (dict(beta_schedule="linear"), r"only 'squaredcos_cap_v2'"),
        (dict(depth=0.5), r"depth=0.5 must be an integer"),
        (dict(mlp_ratio="fast"), r"mlp_ratio='fast' must be a number"),
    ],
)
def test_validation_explains_each_violation(overrides, message):
    with pytest.raises(ValueError, match=message):
        JOPATConfig.paper_architecture(**overrides)


def test_validation_lists_every_problem_at_once():
    with pytest.raises(ValueError) as err:
        JOPATConfig.paper_architecture(track_grid=(24, 24), hidden_dim=100)
    assert "track_grid" in str(err.value) and "hidden_dim" in str(err.value)


def test_variants_drop_modalities():
    tokens = {v: JOPATConfig.tiny(variant=v).num_tokens for v in VARIANTS}
    assert tokens["action_only"]["latent"] == tokens["action_only"]["track"] == 0
    assert tokens["latent_only"]["track"] == 0 and tokens["latent_only"]["latent"] > 0
    assert tokens["track_only"]["latent"] == 0 and tokens["track_only"]["track"] > 0
    assert not JOPATConfig.tiny(variant="no_visibility").has_visibility
    assert JOPATConfig.tiny(variant="no_visibility").has_track


# ---------------------------------------------------------------- one place for optimisation settings
def test_optimisation_settings_are_not_model_fields():
    cfg = JOPATConfig.paper_architecture()
    for name in ("learning_rate", "weight_decay", "adam_betas", "batch_size_pretrain", "warmup_steps"):
        assert not hasattr(cfg, name)
    with pytest.raises(TypeError, match="learning_rate"):
        JOPATConfig.tiny(learning_rate=5e-4)


def test_train_config_paper_presets_split_the_global_batch():
    # batch_size is global: the same preset on 1, 4 or 8 processes; each samples its share
    pre, ft = TrainConfig.paper_pretrain(), TrainConfig.paper_finetune()
    assert (pre.batch_size, ft.batch_size) == (144, 72)
    assert [pre.micro_batch_size(w) for w in (1, 4, 8)] == [144, 36, 18]  # 8 x 18 = 144
    assert [ft.micro_batch_size(w) for w in (1, 4, 8)] == [72, 18, 9]  # 8 x 9 = 72
    tc = TrainConfig.paper_finetune(steps=10_000, ema_decay=0.9999)
    assert (tc.steps, tc.ema_decay, tc.lr, tc.schedule) == (10_000, 0.9999, 1e-4, "cosine")
    with pytest.raises(ValueError, match=r"batch_size=72 \(the global batch\) must split evenly over world_size=5"):
        TrainConfig.paper_finetune().micro_batch_size(5)
    with pytest.raises(ValueError, match=r"batch_size=0 must be an integer >= 1"):
        TrainConfig(batch_size=0).validate()


def test_from_dict_refuses_unknown_fields():
    c = JOPATConfig.tiny()
    assert JOPATConfig.from_dict(c.to_dict()) == c
    for name in ("learning_rate", "learning_rat"):  # an optimisation setting is no model field either
        with pytest.raises(ValueError, match=rf"unknown fields \['{name}'\]"):
            JOPATConfig.from_dict({**c.to_dict(), name: 1e-4})


# ---------------------------------------------------------------- nonsense values get named errors
@pytest.mark.parametrize("field, value, message", [
    ("depth", 0, "depth=0 must be >= 1"),
    ("depth", -1, "depth=-1 must be >= 1"),
    ("image_size", -64, "image_size=-64 must be >= 1"),
    ("action_dim", 0, "action_dim=0 must be >= 1"),
    ("state_dim", -2, "state_dim=-2 must be >= 0"),
    ("dropout", 1.5, r"dropout=1.5 must lie in \[0, 1\)"),
    ("num_heads", 0, "num_heads=0 must be >= 1"),
    ("hidden_dim", "128", "hidden_dim='128' must be an integer"),
    ("track_grid", 10, r"track_grid=10 must be 2 positive integers, e.g. \(25, 25\)"),
    ("latent_patch", (2, 0, 2), r"latent_patch=\(2, 0, 2\) must be 3 positive integers"),
    ("num_registers", -1, "num_registers=-1 must be >= 0"),
    ("mlp_ratio", 0, "mlp_ratio=0 must be > 0"),
    ("future_offset", -3, "future_offset=-3 must be >= 0"),
])
def test_nonsense_values_are_refused_by_name(field, value, message):
    with pytest.raises(ValueError, match=message):
        JOPATConfig.tiny(**{field: value})


def test_a_model_needs_at_least_one_block():
    from jopat_rl.modules import JOPATWorldModel

    assert len(JOPATWorldModel(JOPATConfig.tiny(depth=1)).dit.blocks) == 1
