import env_gallery
import imageio.v3 as iio
import numpy as np


def test_gallery_writes_decodable_video_of_random_episode(tmp_path):
    written = env_gallery.main(["--out", str(tmp_path), "--steps", "5", "--ids", "cartpole-distractor"])
    assert {p.suffix for p in written} == {".mp4", ".png"}
    frames = np.stack(list(iio.imiter(tmp_path / "cartpole-distractor.mp4")))
    assert frames.shape[0] == 6 and frames.shape[1:3] == (256, 256)
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.1  # the scene moves
