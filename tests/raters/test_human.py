import io
import math

import numpy as np
import pytest
from PIL import Image

from rewardgp.raters.human import RatingScale, gif_bytes


@pytest.mark.parametrize(
    ("answer", "value"),
    [("7", 7.0), (" 6.5 ", 6.5), ("+0", 0.0), (".5", 0.5), ("1e1", 10.0), (3, 3.0), (9.25, 9.25)],
)
def test_scale_accepts_numbers_on_the_scale(answer, value):
    assert RatingScale(0, 10).parse(answer) == value


@pytest.mark.parametrize(
    ("answer", "match"),
    [
        ("abc", "must be a number"),
        ("", "must be a number"),
        ("7 points", "must be a number"),
        ("<script>alert(1)</script>", "must be a number"),
        ("nan", "must be a number"),  # never a silent skip
        ("inf", "must be a number"),
        ("1_0", "must be a number"),  # Python's float() would take it
        ("0x5", "must be a number"),
        (math.nan, "finite"),
        (math.inf, "finite"),
        (True, "must be a number"),
        (None, "must be a number"),
        ("10.5", r"scale 0 \.\. 10"),
        (-1, r"scale 0 \.\. 10"),
        ("1e400", "finite"),
        ("9" * 80, "long text"),
    ],
)
def test_scale_refuses_everything_else(answer, match):
    with pytest.raises(ValueError, match=match):
        RatingScale(0, 10).parse(answer)


def test_scale_steps():
    marks = RatingScale(0, 10, step=1)
    assert marks.parse("7") == 7.0 and marks.describe() == "0 .. 10 in steps of 1"
    with pytest.raises(ValueError, match="in steps of 1"):
        marks.parse("7.5")
    assert RatingScale(1, 5, step=0.5).parse("3.5") == 3.5
    with pytest.raises(ValueError, match="must divide"):
        RatingScale(0, 10, step=3)
    with pytest.raises(ValueError, match="low < high"):
        RatingScale(5, 5)
    with pytest.raises(ValueError, match="scale must be"):
        RatingScale.of("0-10")
    assert RatingScale.of((1, 7)) == RatingScale(1.0, 7.0)


def test_gif_keeps_every_frame_and_holds_the_last():
    frames = np.zeros((3, 8, 12, 3), dtype=np.uint8)
    frames[1, :, :, 0] = 255
    frames[2, :, :, 1] = 255
    image = Image.open(io.BytesIO(gif_bytes(frames, frame_ms=40, hold_ms=800)))
    assert image.n_frames == 3 and image.size == (12, 8)
    durations, colours = [], []
    for i in range(3):
        image.seek(i)
        durations.append(image.info["duration"])
        colours.append(image.convert("RGB").getpixel((5, 4)))
    assert durations == [40, 40, 800]
    assert colours == [(0, 0, 0), (255, 0, 0), (0, 255, 0)]
    with pytest.raises(ValueError, match="uint8"):
        gif_bytes(frames.astype(np.float32))
