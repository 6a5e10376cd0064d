"""Video sources for distractor backgrounds (DMC video backgrounds, the RoboDesk TV).

    frames = load_video("procedural", n_frames=1000, size=(64, 64), seed=0)   # (T, H, W) uint8
    frames = load_video("clips/driving_car/*.mp4", size=(64, 64))            # Kinetics-style folder
    frames = load_video("tv.gif", size=(60, 60), grayscale=False)            # (T, H, W, 3) uint8

`procedural` needs no data (the machines have no internet): seeded drifting Gaussian blobs, a
drifting smooth texture, travelling waves and a slow global brightness drift, so the frames have
strong spatial and temporal correlation like natural video (and unlike white noise), and the mean
brightness of any patch wanders, which the noisy-sensor variants need.

A file path is decoded with imageio (ffmpeg for mp4/avi/mov/webm, pillow for gif), a glob or a
folder concatenates its files in sorted order; frames are resized to `size` and looped or trimmed
to `n_frames`, as DBC / Denoised MDP collect `total_frames=1000`. `seed` only affects `procedural`.
Results are cached per argument set and returned read-only (copy before writing into them).

Shapes: T = n_frames, H, W = size, C = 3 colour channels, K = number of blobs.
"""

from __future__ import annotations

import functools
import glob
import os

import cv2
import numpy as np

from envs.errors import EnvError

PROCEDURAL = "procedural"
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".gif", ".mpg", ".mpeg", ".m4v")


class VideoSourceError(EnvError, ValueError):
    """A video source that cannot be used: missing, unreadable or empty file, or an empty glob."""


def load_video(source: str = PROCEDURAL, n_frames: int = 1000, size: tuple[int, int] = (64, 64),
               seed: int = 0, grayscale: bool = True) -> np.ndarray:
    """Frames as uint8 (T, H, W) when `grayscale`, else (T, H, W, 3). Read-only, cached.

    source: "procedural", a video/gif file path, a folder, or a glob pattern ("clips/*.mp4").
    """
    if not isinstance(source, str | os.PathLike):
        raise VideoSourceError(f"video source must be 'procedural', a file path or a glob, got {source!r}")
    n_frames, size = int(n_frames), (int(size[0]), int(size[1]))
    if n_frames < 1 or min(size) < 1:
        raise VideoSourceError(f"n_frames and size must be positive, got n_frames={n_frames}, size={size}")
    source = os.fspath(source)
    seed = int(seed) if source == PROCEDURAL else 0  # files ignore the seed: share one cache entry
    return _cached(source, n_frames, size, seed, bool(grayscale))


@functools.lru_cache(maxsize=16)
def _cached(source: str, n_frames: int, size: tuple[int, int], seed: int, grayscale: bool) -> np.ndarray:
    if source == PROCEDURAL:
        frames = procedural_video(n_frames, size, seed, grayscale)
    else:
        frames = _loop_to_length(_read_files(_resolve_files(source), n_frames, size, grayscale), n_frames)
    frames.flags.writeable = False
    return frames


# ----------------------------------------------------------------------------------- procedural


def _smooth_walk(rng: np.random.Generator, n: int, shape: tuple[int, ...], smooth: int) -> np.ndarray:
    """(n, *shape) smooth random paths of unit-ish scale: white noise low-passed by a moving
    average of `smooth` frames, then integrated (velocity that changes slowly)."""
    noise = rng.standard_normal((n + smooth,) + shape)
    kernel_sum = np.cumsum(noise, axis=0)
    velocity = (kernel_sum[smooth:] - kernel_sum[:-smooth]) / smooth  # moving average, (n, *shape)
    return np.cumsum(velocity, axis=0)


def _periodic_texture(rng: np.random.Generator, shape: tuple[int, int], channels: int,
                      wavelength: float) -> np.ndarray:
    """(h, w, C) smooth noise in [0, 1] that tiles seamlessly: white noise low-passed in Fourier
    space with a Gaussian of about `wavelength` pixels (so panning with wrap-around shows no seams)."""
    h, w = shape
    fy, fx = np.fft.fftfreq(h)[:, None], np.fft.rfftfreq(w)[None, :]
    lowpass = np.exp(-0.5 * (fy ** 2 + fx ** 2) * wavelength ** 2)[..., None]
    tex = np.fft.irfft2(np.fft.rfft2(rng.standard_normal((h, w, channels)), axes=(0, 1)) * lowpass,
                        s=(h, w), axes=(0, 1))
    tex = (tex - tex.mean()) / (tex.std() + 1e-8)
    return np.clip(0.45 + 0.14 * tex, 0.0, 1.0).astype(np.float32)


def procedural_video(n_frames: int, size: tuple[int, int], seed: int, grayscale: bool = True,
                     n_blobs: int = 7) -> np.ndarray:
    """Seeded natural-looking motion; uint8 (T, H, W) or (T, H, W, 3). Vectorised over frames."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x51DE0]))
    h, w = size
    f32 = np.float32
    t = np.arange(n_frames, dtype=f32)
    ys, xs = np.linspace(0.0, 1.0, h, dtype=f32), np.linspace(0.0, 1.0, w, dtype=f32)
    channels = 1 if grayscale else 3

    # Drifting blobs: centres follow smooth random walks reflected into [0, 1]. The Gaussians are
    # separable, so each channel is one batched (H, K) @ (K, W) product, never a (T, K, H, W) tensor.
    centres = rng.random((1, n_blobs, 2)) + 0.012 * _smooth_walk(rng, n_frames, (n_blobs, 2), 25)
    centres = (1.0 - np.abs(np.mod(centres, 2.0) - 1.0)).astype(f32)  # reflect: (T, K, 2)
    sigma = (rng.uniform(0.08, 0.22, n_blobs) * (1.0 + 0.25 * np.sin(
        t[:, None] / rng.uniform(40, 120, n_blobs) + rng.uniform(0, 6.3, n_blobs)))).astype(f32)  # (T, K)
    gy = np.exp(-0.5 * ((ys[None, None] - centres[..., :1]) / sigma[..., None]) ** 2)  # (T, K, H)
    gx = np.exp(-0.5 * ((xs[None, None] - centres[..., 1:]) / sigma[..., None]) ** 2)  # (T, K, W)
    # dark and bright blobs; in colour each blob gets a muted tint around its brightness
    tint = 1.0 + rng.uniform(-0.5, 0.5, (channels, n_blobs))
    amp = (rng.uniform(-0.8, 1.0, (1, n_blobs)) * tint).astype(f32)  # (C, K)
    gy_t = gy.transpose(0, 2, 1)  # (T, H, K)
    frames = np.stack([gy_t * a for a in amp], 1) @ gx[:, None]  # (T, C, H, W)
    frames *= f32(0.35)

    # A seamless smooth texture twice the frame size, panned along a smooth path (wrapping).
    th, tw = 2 * h, 2 * w
    texture = _periodic_texture(rng, (th, tw), 1, max(h / 4, 3.0))  # (th, tw, 1) luminance
    if channels > 1:  # colour: shared luminance plus weaker per-channel variation
        texture = texture + 0.5 * (_periodic_texture(rng, (th, tw), channels, max(h / 3, 3.0)) - 0.45)
    texture = texture.transpose(2, 0, 1)  # (C, th, tw)
    pan = rng.uniform(0, 1, 2) * (th, tw) + _smooth_walk(rng, n_frames, (2,), 40) * (0.04 * h)
    rows = (np.round(pan[:, :1]).astype(np.int64) + np.arange(h)) % th  # (T, H)
    cols = (np.round(pan[:, 1:]).astype(np.int64) + np.arange(w)) % tw  # (T, W)
    frames += texture[:, rows[:, :, None], cols[:, None, :]].transpose(1, 0, 2, 3)  # (T, C, H, W)

    # Faint travelling stripes (road markings, foliage), slowly turning: sin(a - b) of separable parts.
    angle = rng.uniform(0, np.pi) + 0.004 * np.cumsum(rng.standard_normal(n_frames))
    freq, speed = rng.uniform(3.0, 6.0), rng.uniform(0.03, 0.09)
    arg_y = (2 * np.pi * freq * np.cos(angle)[:, None] * ys - 2 * np.pi * speed * t[:, None]).astype(f32)
    arg_x = (2 * np.pi * freq * np.sin(angle)[:, None] * xs).astype(f32)
    stripes = (np.sin(arg_y)[:, :, None] * np.cos(arg_x)[:, None, :]
               + np.cos(arg_y)[:, :, None] * np.sin(arg_x)[:, None, :])  # (T, H, W)
    frames += f32(0.05) * stripes[:, None]

    # Global brightness drift: a bounded smooth walk (scene / lighting changes).
    drift = np.tanh(0.08 * _smooth_walk(rng, n_frames, (1,), 60)).astype(f32)  # (T, 1)
    frames += f32(0.2) * drift[:, :, None, None]

    frames = np.clip(frames, 0.0, 1.0) * f32(255.0)
    frames = frames.astype(np.uint8)
    return frames[:, 0] if grayscale else np.ascontiguousarray(frames.transpose(0, 2, 3, 1))


# ---------------------------------------------------------------------------------------- files


def _resolve_files(source: str) -> list[str]:
    if any(ch in source for ch in "*?["):
        files = sorted(f for f in glob.glob(os.path.expanduser(source)) if os.path.isfile(f))
        if not files:
            raise VideoSourceError(f"video glob {source!r} matches no files")
        return files
    path = os.path.expanduser(source)
    if os.path.isdir(path):
        files = sorted(os.path.join(path, f) for f in os.listdir(path)
                       if f.lower().endswith(VIDEO_EXTENSIONS))
        if not files:
            raise VideoSourceError(
                f"video folder {source!r} has no video files ({', '.join(VIDEO_EXTENSIONS)})")
        return files
    if not os.path.isfile(path):
        raise VideoSourceError(f"video file {source!r} does not exist; video_source must be "
                               f"{PROCEDURAL!r}, a video file, a folder, or a glob such as 'clips/*.mp4'")
    return [path]


def _to_size(frame: np.ndarray, size: tuple[int, int], grayscale: bool) -> np.ndarray:
    """One decoded frame (h, w[, 1|3|4]) of any dtype -> uint8 (H, W) or (H, W, 3)."""
    if frame.dtype != np.uint8:
        scale = 255.0 if np.issubdtype(frame.dtype, np.floating) and frame.max() <= 1.0 else 1.0
        frame = np.clip(frame * scale, 0, 255).astype(np.uint8)
    if frame.ndim == 3 and frame.shape[2] == 1:
        frame = frame[..., 0]
    if frame.ndim == 3:
        frame = frame[..., :3]  # drop alpha
    h, w = size
    if frame.shape[:2] != (h, w):
        shrink = frame.shape[0] >= h and frame.shape[1] >= w
        frame = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    if grayscale and frame.ndim == 3:
        frame = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)
    if not grayscale and frame.ndim == 2:
        frame = np.repeat(frame[..., None], 3, axis=2)
    return frame


def _read_files(files: list[str], n_frames: int, size: tuple[int, int], grayscale: bool) -> np.ndarray:
    """Decode files in order until `n_frames` frames are collected (or the files run out)."""
    import imageio.v3 as iio  # imported here: only file sources need it

    frames: list[np.ndarray] = []
    for path in files:
        not_video = _not_a_video(path)
        if not_video:
            raise VideoSourceError(f"video file {path!r} {not_video}; video_source must be a video file "
                                   f"({', '.join(VIDEO_EXTENSIONS)}), a folder or glob of them, or "
                                   f"{PROCEDURAL!r}")
        try:
            for frame in iio.imiter(path):
                frames.append(_to_size(np.asarray(frame), size, grayscale))
                if len(frames) >= n_frames:
                    return np.stack(frames)
        except Exception as exc:  # imageio raises many types for corrupt/unsupported files
            raise VideoSourceError(f"cannot decode video file {path!r}: {_decode_failure(exc)}") from exc
    if not frames:
        raise VideoSourceError(f"video source {files[0] if len(files) == 1 else files!r} has no frames")
    return np.stack(frames)


def _not_a_video(path: str) -> str | None:
    """Why the file at `path` is plainly no video (empty, or text), else None."""
    with open(path, "rb") as f:
        head = f.read(512)
    if not head:
        return "is empty"
    try:
        head.decode("utf-8")
    except UnicodeDecodeError:
        return None
    return None if b"\0" in head else "is a text file, not a video"


def _decode_failure(exc: Exception) -> str:
    """The decoder's failure in a line of our own (ffmpeg appends its whole log to the message)."""
    text = str(exc)
    if "moov atom" in text:
        return "the file has no index (moov atom): it was cut short while being written, or is not a video"
    if "Invalid data found" in text or "Could not load meta" in text:
        return "ffmpeg finds no video stream in it (damaged, or not a video)"
    first = (text.strip().splitlines() or [""])[0][:200]
    return f"{type(exc).__name__}: {first}"


def _loop_to_length(frames: np.ndarray, n_frames: int) -> np.ndarray:
    reps = -(-n_frames // len(frames))
    return np.ascontiguousarray(np.concatenate([frames] * reps)[:n_frames]) if reps > 1 else frames[:n_frames]
