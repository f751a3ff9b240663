import pytest

from jopat_rl import VARIANTS, JOPATConfig


def test_paper_preset_matches_hyperparameter_table():
    c = JOPATConfig.paper()
    assert (c.image_size, c.obs_history, c.future_offset) == (224, 2, 16)
    assert (c.action_horizon, c.track_horizon, c.executed_prefix) == (19, 19, 8)
    assert (c.latent_size, c.latent_channels) == (28, 4)
    assert c.track_grid == (25, 25) and c.num_track_points == 625 and c.track_patch == (2, 5, 5)
    assert (c.depth, c.hidden_dim, c.num_heads, c.mlp_ratio, c.num_registers) == (12, 768, 12, 4.0, 8)
    assert (c.beta_schedule, c.num_train_timesteps, c.num_inference_steps) == ("squaredcos_cap_v2", 100, 10)
    assert (c.learning_rate, c.weight_decay, c.adam_betas) == (1e-4, 1e-6, (0.9, 0.999))
    assert (c.batch_size_pretrain, c.batch_size_finetune, c.warmup_steps) == (144, 72, 1000)
    assert (c.lr_schedule_pretrain, c.lr_schedule_finetune) == ("constant", "cosine")
    assert c.lambda_action == c.lambda_latent == c.lambda_track == c.lambda_visibility == 1.0
    assert c.encoder_backbone == "resnet18" and c.state_dim == 0
    # 19 + 1 replicated step = 20 = 10 time patches; 25/5 = 5 -> 10 * 5 * 5 track tokens.
    assert c.num_tokens == {"action": 19, "latent": 196, "track": 250, "register": 8}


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
        (dict(learning_rate="fast"), r"learning_rate='fast' must be a number"),
    ],
)
def test_validation_explains_each_violation(overrides, message):
    with pytest.raises(ValueError, match=message):
        JOPATConfig.paper(**overrides)


def test_validation_lists_every_problem_at_once():
    with pytest.raises(ValueError) as err:
        JOPATConfig.paper(track_grid=(24, 24), hidden_dim=100)
    assert "track_grid" in str(err.value) and "hidden_dim" in str(err.value)


def test_variants_drop_modalities():
    tokens = {v: JOPATConfig.tiny(variant=v).num_tokens for v in VARIANTS}
    assert tokens["action_only"]["latent"] == tokens["action_only"]["track"] == 0
    assert tokens["latent_only"]["track"] == 0 and tokens["latent_only"]["latent"] > 0
    assert tokens["track_only"]["latent"] == 0 and tokens["track_only"]["track"] > 0
    assert not JOPATConfig.tiny(variant="no_visibility").has_visibility
    assert JOPATConfig.tiny(variant="no_visibility").has_track
