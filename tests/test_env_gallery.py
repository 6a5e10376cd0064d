import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from envs.gallery import render_episode

ROOT = Path(__file__).resolve().parents[1]


def test_gallery_renders_a_moving_random_episode():
    frames = render_episode("cartpole-distractor", 5)
    assert frames.shape == (6, 64, 64, 3) and frames.dtype == np.uint8
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.1  # the scene moves
    assert np.array_equal(frames, render_episode("cartpole-distractor", 5))  # seeded: reruns are identical


def test_gallery_script_writes_decodable_video(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "env_gallery.py"), "--out", str(tmp_path),
                          "--steps", "5", "--ids", "cartpole-distractor"], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "cartpole-distractor.png").stat().st_size > 0
    frames = np.stack(list(iio.imiter(tmp_path / "cartpole-distractor.mp4")))
    assert frames.shape[0] == 6 and frames.shape[1:3] == (256, 256)
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.1  # the scene moves
