"""Video sources (envs/video.py): procedural frames, files, globs, errors."""

import imageio.v3 as iio
import numpy as np
import pytest

from envs.video import VideoSourceError, load_video


def _ramp_frames(n=12, h=48, w=80, start=0):
    """Frames of uniform brightness start, start+20, ...: easy to recognise after resizing."""
    return np.stack([np.full((h, w, 3), (start + 20 * i) % 256, np.uint8) for i in range(n)])


def test_procedural_shapes_dtype_and_seeding():
    gray = load_video("procedural", n_frames=50, size=(32, 40), seed=3)
    rgb = load_video("procedural", n_frames=50, size=(32, 40), seed=3, grayscale=False)
    assert gray.shape == (50, 32, 40) and gray.dtype == np.uint8
    assert rgb.shape == (50, 32, 40, 3) and rgb.dtype == np.uint8
    assert np.array_equal(gray, load_video("procedural", n_frames=50, size=(32, 40), seed=3))
    assert not np.array_equal(gray, load_video("procedural", n_frames=50, size=(32, 40), seed=4))
    assert not gray.flags.writeable  # cached: shared between envs, so read-only


def test_procedural_is_natural_motion_not_white_noise():
    frames = load_video("procedural", n_frames=1000, size=(64, 64), seed=0).astype(np.float64)
    spatial = np.corrcoef(frames[:, :, :-1].ravel(), frames[:, :, 1:].ravel())[0, 1]
    temporal = np.corrcoef(frames[:-1].ravel(), frames[1:].ravel())[0, 1]
    assert spatial > 0.9 and temporal > 0.9, (spatial, temporal)
    assert frames.std() > 25  # real contrast, not a flat image
    # the noisy-sensor patch brightness wanders over the video (it drives an nr factor)
    patch = frames[:, 8:24, 8:24].mean(axis=(1, 2))
    assert patch.max() - patch.min() > 40
    # frames far apart differ (it moves), neighbours are close
    assert np.abs(frames[0] - frames[500]).mean() > 4 * np.abs(frames[0] - frames[1]).mean()


def test_procedural_1000_frames_is_fast():
    import time
    t0 = time.perf_counter()
    load_video("procedural", n_frames=1000, size=(64, 64), seed=12345)  # uncached seed
    assert time.perf_counter() - t0 < 2.0  # ~0.1 s here; generous for a loaded shared machine


@pytest.mark.parametrize("ext", ["gif", "mp4"])
def test_file_is_resized_looped_and_grayscale(tmp_path, ext):
    path = tmp_path / f"clip.{ext}"
    frames = _ramp_frames()
    if ext == "gif":
        iio.imwrite(path, frames, duration=50, loop=0)
    else:
        iio.imwrite(path, frames, fps=10)
    video = load_video(str(path), n_frames=30, size=(64, 64))
    assert video.shape == (30, 64, 64) and video.dtype == np.uint8
    means = video.mean(axis=(1, 2))
    expected = np.tile(np.arange(12) * 20.0, 3)[:30]  # looped to n_frames
    assert np.abs(means - expected).max() < 3  # mp4 is lossy


def test_glob_concatenates_sorted_files(tmp_path):
    iio.imwrite(tmp_path / "b.gif", _ramp_frames(n=3, start=100), duration=50, loop=0)
    iio.imwrite(tmp_path / "a.gif", _ramp_frames(n=3, start=0), duration=50, loop=0)
    video = load_video(str(tmp_path / "*.gif"), n_frames=6, size=(16, 16), grayscale=False)
    assert video.shape == (6, 16, 16, 3)
    assert np.allclose(video.mean(axis=(1, 2, 3)), [0, 20, 40, 100, 120, 140], atol=1)


def test_errors_name_the_path_or_pattern(tmp_path):
    missing = str(tmp_path / "no_such_clip.mp4")
    with pytest.raises(VideoSourceError, match="no_such_clip.mp4"):
        load_video(missing)
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(b"not a video" * 20)
    with pytest.raises(VideoSourceError, match="corrupt.mp4"):
        load_video(str(corrupt))
    pattern = str(tmp_path / "nothing_here" / "*.mp4")
    with pytest.raises(VideoSourceError, match="nothing_here"):
        load_video(pattern)
    assert issubclass(VideoSourceError, ValueError)
