"""Bad model and data inputs (issue 25): each is refused with an error naming the input, or warned about.

Valid inputs keep their meaning: every check here reads the values, none draws random numbers.
"""

import math

import pytest
import torch

from jopat_rl import JOPATConfig
from jopat_rl.data.synthetic import make_synthetic_batch
from jopat_rl.modules import JOPATWorldModel
from jopat_rl.objectives import JOPATLoss


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    cfg = JOPATConfig.tiny(depth=1)
    return cfg, JOPATLoss(JOPATWorldModel(cfg))


@pytest.fixture(scope="module")
def tasked():
    torch.manual_seed(0)
    cfg = JOPATConfig.tiny(depth=1, task_conditioning="embedding", task_names=("pick", "place"))
    return cfg, JOPATLoss(JOPATWorldModel(cfg))


# --- tracks, actions, state --------------------------------------------------------------------
OUT_OF_RANGE = r"key 'tracks': expected values in \[-256, 320\].*64x64.*got values in"
NON_FINITE = r"key 'tracks': 1 of .* NaN or inf"


@pytest.mark.parametrize("value,message", [(1e6, OUT_OF_RANGE), (-1e6, OUT_OF_RANGE), (64 * 6, OUT_OF_RANGE),
                                           (math.nan, NON_FINITE), (math.inf, NON_FINITE)])
def test_tracks_far_outside_the_frame_or_non_finite_are_refused(tiny, value, message):
    cfg, loss = tiny
    batch = make_synthetic_batch(cfg, 2)
    batch["tracks"][0, 3, 5, 0] = value
    with pytest.raises(ValueError, match=message):
        loss(batch)


def test_tracks_slightly_outside_the_frame_train_as_before(tiny):
    """Points that leave the view (a few pixels, or an image size) are tracks, not errors."""
    cfg, loss = tiny
    batch = make_synthetic_batch(cfg, 2)
    batch["tracks"][0, :, 0] = torch.tensor([-70.0, 130.0])
    torch.manual_seed(0)
    out = loss(batch)
    assert torch.isfinite(out["loss_track"])


@pytest.mark.parametrize("key", ["action_chunk"])
def test_non_finite_actions_are_refused(tiny, key):
    cfg, loss = tiny
    batch = make_synthetic_batch(cfg, 2)
    batch[key][0, 0, 0] = math.nan
    with pytest.raises(ValueError, match=f"key '{key}'.*NaN or inf"):
        loss(batch)


def test_non_finite_state_is_refused():
    torch.manual_seed(0)
    cfg = JOPATConfig.tiny(depth=1, state_dim=3)
    loss = JOPATLoss(JOPATWorldModel(cfg))
    batch = make_synthetic_batch(cfg, 2)
    batch["state"] = torch.tensor([[0.0, math.inf, 0.0], [0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="key 'state'.*NaN or inf"):
        loss(batch)


# --- task_index ----------------------------------------------------------------------------------
def _with_task(cfg, index):
    batch = make_synthetic_batch(cfg, 2)
    batch["task_index"] = index
    return batch


def test_float_task_index_is_refused_not_truncated(tasked):
    cfg, loss = tasked
    with pytest.raises(TypeError, match=r"key 'task_index': expected an integer .*got dtype torch.float32.*truncated"):
        loss(_with_task(cfg, torch.tensor([0.7, 1.2])))


def test_task_index_of_the_wrong_length_is_refused(tasked):
    cfg, loss = tasked
    model = loss.world_model
    pixels = make_synthetic_batch(cfg, 2)["pixels_history"]
    with pytest.raises(ValueError, match=r"key 'task_index': expected one index per sample, shape \[2\], got \[3\]"):
        model.encode_observation(pixels, None, torch.tensor([0, 1, 1]))


def test_valid_task_index_shapes_keep_their_meaning(tasked):
    cfg, loss = tasked
    model = loss.world_model
    pixels = make_synthetic_batch(cfg, 2)["pixels_history"]
    a = model.encode_observation(pixels, None, torch.tensor([0, 1]))
    b = model.encode_observation(pixels, None, torch.tensor([[0], [1]], dtype=torch.int32))
    assert torch.equal(a, b)


# --- VideoFolderSource / LeRobotSource -----------------------------------------------------------
@pytest.fixture(scope="module")
def video_folder(tmp_path_factory):
    import numpy as np

    from jopat_rl.data.video import encode_video

    d = tmp_path_factory.mktemp("videos")
    encode_video(d / "a.mp4", np.stack([np.full((32, 32, 3), i * 8, np.uint8) for i in range(20)]), fps=20)
    return d


@pytest.mark.parametrize("fps", [0, -5, math.nan, math.inf, "10", True])
def test_video_folder_refuses_a_rate_that_is_no_rate(video_folder, fps):
    from jopat_rl.data.sources import VideoFolderSource

    with pytest.raises(ValueError, match=r"VideoFolderSource fps: expected None .* a finite rate > 0, got"):
        VideoFolderSource(video_folder, size=(16, 16), fps=fps)


def test_video_folder_refuses_a_rate_above_the_videos_own(video_folder):
    from jopat_rl.data.sources import VideoFolderSource

    src = VideoFolderSource(video_folder, size=(16, 16), fps=1e4)
    with pytest.raises(ValueError, match=r"fps=10000 is above the video's own rate 20 fps"):
        src.load(0)
    ep = VideoFolderSource(video_folder, size=(16, 16), fps=20).load(0)  # its own rate is fine
    assert ep.data["pixels"].shape[0] == 20


@pytest.mark.parametrize("size", [(0, 0), (16, -1), (16,), (16.0, 16.0), 16])
def test_video_folder_refuses_a_size_that_is_no_size(video_folder, size):
    from jopat_rl.data.sources import VideoFolderSource

    with pytest.raises(ValueError, match=r"VideoFolderSource size: expected None \(native\) or \(W, H\)"):
        VideoFolderSource(video_folder, size=size)


def test_lerobot_root_none_is_a_clear_error():
    from jopat_rl.data.lerobot_source import check_local_lerobot_root

    with pytest.raises(TypeError, match=r"data.root \(repo_id 'user/ds'\): expected the path .* got None"):
        check_local_lerobot_root(None, "user/ds")


# --- windows -------------------------------------------------------------------------------------
def test_an_offset_past_every_anchor_warns_with_the_length_and_offset():
    from tensordict import TensorDict

    from jopat_rl.data.windows import WindowSpec, build_window_samples

    spec = WindowSpec.from_config(JOPATConfig.tiny(future_offset=200))
    ep = TensorDict({"pixels": torch.zeros(30, 3, 8, 8, dtype=torch.uint8), "action": torch.zeros(30, 4)}, [30])
    with pytest.warns(UserWarning, match=r"episode 7: 30 frames, but future_offset=200 .* none of its 29 windows"):
        s = build_window_samples(ep, None, spec, episode_id=7)
    assert s.batch_size == (29,) and not s["future_mask"].any()


def test_an_offset_that_fits_does_not_warn():
    import warnings

    from tensordict import TensorDict

    from jopat_rl.data.windows import WindowSpec, build_window_samples

    spec = WindowSpec.from_config(JOPATConfig.tiny())
    ep = TensorDict({"pixels": torch.zeros(30, 3, 8, 8, dtype=torch.uint8), "action": torch.zeros(30, 4)}, [30])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        build_window_samples(ep, None, spec)


def test_a_loss_refuses_windows_built_for_another_future_offset():
    from jopat_rl.data.windows import WindowSpec

    torch.manual_seed(0)
    cfg = JOPATConfig.tiny(depth=1, future_offset=16)
    model = JOPATWorldModel(cfg)
    other = WindowSpec.from_config(JOPATConfig.tiny(future_offset=8))
    with pytest.raises(ValueError, match=r"window_spec: the windows were built for another JOPATConfig "
                                         r"\(future_offset: built with 8, the config has 16\)"):
        JOPATLoss(model, window_spec=other)
    JOPATLoss(model, window_spec=WindowSpec.from_config(cfg, complete_only=True))  # its own spec is accepted


@pytest.mark.parametrize("value", [math.inf, math.nan])
def test_a_loss_weight_that_is_no_weight_is_refused(tiny, value):
    cfg, loss = tiny
    with pytest.raises(ValueError, match=r"JOPATLoss: loss weights must be (finite|>= 0), got \{'(lambda_)?track'"):
        JOPATLoss(loss.world_model, lambda_track=value)


def test_the_recipes_loss_refuses_windows_cut_for_another_config():
    """``stages.make_loss`` hands the data's window spec to ``JOPATLoss``: windows of ``future_offset=8`` have the
    same shapes as those of 16, and only the spec tells them apart."""
    from types import SimpleNamespace

    from jopat_rl.data.windows import WindowSpec
    from recipes.common import stages

    model = JOPATWorldModel(JOPATConfig.tiny(depth=1))
    stages.make_loss(None, model, SimpleNamespace(spec=WindowSpec.from_config(model.cfg)))
    with pytest.raises(ValueError, match="future_offset: built with 8, the config has 16"):
        stages.make_loss(None, model, SimpleNamespace(spec=WindowSpec.from_config(JOPATConfig.tiny(future_offset=8))))
