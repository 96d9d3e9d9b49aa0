import numpy as np
import pytest
from PIL import Image

from sim.animation import save_gif, save_png


def test_gif_keeps_every_frame_and_png_its_pixels(tmp_path):
    frames = [np.full((8, 12, 3), value, dtype=np.uint8) for value in (0, 120, 250)]
    with Image.open(save_gif(frames, tmp_path / "a.gif", fps=10)) as gif:
        assert gif.n_frames == 3
        assert gif.info["duration"] == 100
    with Image.open(save_png(frames[1], tmp_path / "a.png")) as png:
        assert np.array_equal(np.asarray(png), frames[1])


@pytest.mark.parametrize("frame", [np.zeros((8, 12), np.uint8), np.zeros((8, 12, 3), np.float32)])
def test_a_frame_that_is_not_rgb_uint8_is_refused(tmp_path, frame):
    with pytest.raises(ValueError, match="uint8"):
        save_gif([frame], tmp_path / "bad.gif")
    assert not (tmp_path / "bad.gif").exists()
