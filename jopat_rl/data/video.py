"""Video decoding and encoding (PyAV), frame-rate resampling and resizing (OpenCV), apart from the sources.

PyAV bundles FFmpeg, so decoding works without the system FFmpeg libraries that torchcodec needs.
lerobot's own ``pyav`` backend is broken against torchvision 0.29 (``torchvision.io.VideoReader``
is gone), so :class:`~jopat_rl.data.sources.LeRobotSource` decodes its episodes' slices here too.

Example (an mp4 of 30 frames at 30 fps, read back at 10 fps and 16x16)::

    >>> import numpy as np, tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "a.mp4"
    >>> encode_video(path, np.stack([np.full((32, 32, 3), i * 8, np.uint8) for i in range(30)]), fps=30)
    >>> frames, fps = decode_video(path, fps=10, size=(16, 16))
    >>> tuple(frames.shape), fps
    ((10, 3, 16, 16), 10.0)
"""

from __future__ import annotations

import os

import numpy as np
import torch

from jopat_rl.data.episode import DataError

__all__ = ["CorruptVideoError", "decode_video", "encode_video", "resize_frames", "resample_indices"]


class CorruptVideoError(DataError):
    """A video file cannot be decoded, or decodes to fewer frames than it declares."""


def resize_frames(frames: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """``[T, H, W, 3]`` frames resized to ``size = (W, H)`` (area filter when shrinking)."""
    import cv2

    if size is None:
        return frames
    w, h = size
    if frames.shape[1:3] == (h, w):
        return frames
    interp = cv2.INTER_AREA if frames.shape[1] > h else cv2.INTER_LINEAR
    return np.stack([cv2.resize(f, (w, h), interpolation=interp) for f in frames])


def resample_indices(times: np.ndarray, fps: float, start: float | None = None, end: float | None = None) -> np.ndarray:
    """Indices of the source frames nearest to ``start + k / fps`` for ``start + k/fps <= end``."""
    start = times[0] if start is None else start
    end = times[-1] if end is None else end
    n = int(np.floor((end - start) * fps + 1e-6)) + 1
    targets = start + np.arange(n) / fps
    pos = np.clip(np.searchsorted(times, targets), 1, len(times) - 1)
    left, right = times[pos - 1], times[pos]
    return np.where(np.abs(targets - left) <= np.abs(right - targets), pos - 1, pos)


def decode_video(path: str | os.PathLike, fps: float | None = None, size: tuple[int, int] | None = None,
                 start: float | None = None, end: float | None = None,
                 refuse_upsampling: bool = False) -> tuple[torch.Tensor, float]:
    """Decode an ordinary video with PyAV into uint8 ``[T, 3, H, W]``, resized to ``size = (W, H)``
    and resampled to ``fps`` (nearest source frame to each target time) between ``start`` and ``end``
    seconds (inclusive, default: whole video). Returns ``(frames, fps_out)``.

    ``refuse_upsampling``: an ``fps`` above the video's declared rate is a ``ValueError`` before any frame is
    decoded (the nearest-frame resampling would only repeat frames)."""
    import av

    frames, times = [], []
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise CorruptVideoError(f"{path}: no video stream")
            stream = c.streams.video[0]
            src_fps = float(stream.average_rate) if stream.average_rate else None
            if refuse_upsampling and fps is not None and src_fps is not None and fps > src_fps * (1 + 1e-6):
                raise ValueError(f"VideoFolderSource fps={fps:g} is above the video's own rate {src_fps:g} fps "
                                 f"({path}): the frames would only repeat; pass fps <= {src_fps:g}")
            declared = int(stream.frames or 0)
            for fr in c.decode(stream):
                t = float(fr.time) if fr.time is not None else len(times) / (src_fps or 30.0)
                if start is not None and t < start - 1e-3:
                    continue
                if end is not None and t > end + 1e-3:
                    break
                frames.append(fr.to_ndarray(format="rgb24"))
                times.append(t)
    except av.error.FFmpegError as err:
        raise CorruptVideoError(f"{path}: corrupt or truncated video, decoding failed after {len(frames)} "
                                f"frames: {err}") from err
    if not frames:
        raise CorruptVideoError(f"{path}: no video frames decoded (start={start}, end={end})")
    if start is None and end is None and declared and len(frames) < declared:
        raise CorruptVideoError(f"{path}: truncated video: {len(frames)} of the {declared} declared frames decoded")
    arr, times = np.stack(frames), np.asarray(times)
    out_fps = src_fps or (len(times) - 1) / max(times[-1] - times[0], 1e-6)
    if fps is not None:
        arr = arr[resample_indices(times, fps, start=times[0], end=times[-1])]
        out_fps = float(fps)
    arr = resize_frames(arr, size)
    return torch.from_numpy(np.ascontiguousarray(arr.transpose(0, 3, 1, 2))), float(out_fps)


def encode_video(path: str | os.PathLike, frames: np.ndarray, fps: float = 30) -> None:
    """Write uint8 ``[T, H, W, 3]`` frames to an H.264 mp4 (odd sizes are cropped to even, as yuv420p needs)."""
    import av

    h, w = frames.shape[1:3]
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=int(round(fps)))
        stream.width, stream.height = w - w % 2, h - h % 2
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame[: stream.height, : stream.width]), format="rgb24")
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
