"""CoTracker3 adapter around tiny stand-ins (the real model and weights are NOT exercised)."""
import textwrap

import pytest
import torch

from jopat_rl.tracks.cotracker import CoTrackerTracker


class Recorder(torch.nn.Module):
    """Moves every query by (+1, -2) px per frame and reports float visibility; records inputs."""

    def forward(self, video, queries):
        self.video, self.queries = video, queries
        B, T = video.shape[:2]
        step = torch.arange(T, dtype=torch.float32)[None, :, None, None] * torch.tensor([1.0, -2.0])
        tracks = queries[:, None, :, 1:] + step
        vis = torch.full((B, T, queries.shape[1]), 0.9)
        vis[:, -1, 0] = 0.1
        return tracks, vis


def test_adapter_contract():
    m = Recorder()
    frames = torch.randint(0, 256, (5, 3, 16, 12), dtype=torch.uint8)
    r = CoTrackerTracker(model=m).track(frames, torch.tensor([[3.0, 4.0], [7.0, 1.0]]))
    assert m.video.shape == (1, 5, 3, 16, 12) and m.video.dtype == torch.float32
    assert torch.equal(m.video[0], frames.float())  # 0..255, not normalised
    assert m.queries.tolist() == [[[0.0, 3.0, 4.0], [0.0, 7.0, 1.0]]]  # (t, x, y), t = reference frame
    assert r.tracks.shape == (5, 2, 2) and r.tracks[4, 0].tolist() == [7.0, -4.0]
    assert r.visibility.dtype == torch.bool and r.visibility[:, 0].tolist() == [True] * 4 + [False]


def test_loads_from_local_code_and_checkpoint(tmp_path):
    pkg = tmp_path / "code" / "fakecotracker"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "predictor.py").write_text(textwrap.dedent("""
        import torch
        class Predictor(torch.nn.Module):
            def __init__(self, checkpoint):
                super().__init__()
                self.shift = torch.nn.Parameter(torch.zeros(2))
                self.load_state_dict(torch.load(checkpoint))
            def forward(self, video, queries):
                B, T = video.shape[:2]
                return (queries[:, None, :, 1:] + self.shift).expand(B, T, -1, 2), torch.ones(B, T, queries.shape[1], dtype=torch.bool)
    """))
    ckpt = tmp_path / "ckpt.pth"
    torch.save({"shift": torch.tensor([0.5, 0.25])}, ckpt)
    trk = CoTrackerTracker(ckpt, tmp_path / "code", predictor="fakecotracker.predictor:Predictor")
    r = trk.track(torch.zeros(3, 3, 8, 8, dtype=torch.uint8), torch.tensor([[1.0, 1.0]]))
    assert r.tracks[2, 0].tolist() == [1.5, 1.25]
    with pytest.raises(FileNotFoundError, match="checkpoint: expected a local file"):
        CoTrackerTracker(tmp_path / "missing.pth", tmp_path / "code")


def test_bad_output_shape_is_reported():
    class Bad(torch.nn.Module):
        def forward(self, video, queries):
            return torch.zeros(1, 2, 2), torch.zeros(1, 2)

    with pytest.raises(ValueError, match=r"cotracker output: expected tracks \[1, 3, 1, 2\]"):
        CoTrackerTracker(model=Bad()).track(torch.zeros(3, 3, 8, 8, dtype=torch.uint8), torch.zeros(1, 2))
