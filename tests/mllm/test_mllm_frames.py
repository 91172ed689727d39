import base64

import numpy as np
import pytest
from PIL import Image

from services.mllm_aeb.frames import (
    DecodeStopped,
    FrameError,
    Preprocessing,
    decode_frame,
    decode_frames,
    encode_frame,
)

PREP = Preprocessing(height=8, width=8)


def test_png_and_jpeg_become_normalised_chw_arrays():
    img = Image.new("RGB", (20, 10), (255, 0, 128))
    for fmt in ("PNG", "JPEG"):
        out = decode_frames([encode_frame(img, fmt)] * 3, PREP, max_frames=4, max_pixels=10**6)
        assert out.shape == (3, 3, 8, 8) and out.dtype == np.float32
        assert np.allclose(out[:, 0], 1.0, atol=0.03)  # 255 -> (1 - 0.5) / 0.5
        assert np.allclose(out[:, 1], -1.0, atol=0.03)


def test_grey_and_rgba_are_converted_to_rgb():
    for mode in ("L", "RGBA", "P"):
        out = decode_frame(0, encode_frame(Image.new(mode, (5, 5))), PREP, max_pixels=100)
        assert out.shape == (3, 8, 8)


@pytest.mark.parametrize("data", ["%%%not base64", base64.b64encode(b"GIF89a....").decode(),
                                  base64.b64encode(b"\x89PNG\r\n\x1a\n broken").decode()])
def test_undecodable_frames_are_refused_naming_the_index(data):
    good = encode_frame(Image.new("RGB", (4, 4)))
    with pytest.raises(FrameError) as err:
        decode_frames([good, data], PREP, max_frames=4, max_pixels=100)
    assert err.value.index == 1


def test_oversized_and_too_many_frames_are_refused():
    big = encode_frame(Image.new("RGB", (100, 100)))
    with pytest.raises(FrameError, match="exceed"):
        decode_frames([big], PREP, max_frames=4, max_pixels=99 * 100)
    small = encode_frame(Image.new("RGB", (4, 4)))
    with pytest.raises(FrameError, match="at most 2"):
        decode_frames([small] * 3, PREP, max_frames=2, max_pixels=100)


def test_preprocessing_reads_the_hub_keys():
    prep = Preprocessing.from_dict({"size": {"height": 384, "width": 384}, "resample": 3,
                                    "rescale_factor": 0.00392156862745098,
                                    "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5] * 3,
                                    "image_grid_pinpoints": [[384, 384]]})
    assert (prep.height, prep.width, prep.resample) == (384, 384, 3)
    assert Preprocessing.from_dict({"size": {"shortest_edge": 64}}).width == 64


def test_decoding_stops_between_frames_once_the_deadline_has_passed():
    frame = encode_frame(Image.new("RGB", (4, 4)))
    calls = []

    def expired():
        calls.append(1)
        return len(calls) > 2  # the deadline passes after two frames

    with pytest.raises(DecodeStopped, match="after decoding 2 of 5"):
        decode_frames([frame] * 5, PREP, max_frames=8, max_pixels=100, expired=expired)
    assert decode_frames([frame] * 5, PREP, max_frames=8, max_pixels=100,
                         expired=lambda: False).shape[0] == 5


def test_crop_keeps_the_named_region_before_the_resize(tmp_path):
    img = Image.new("RGB", (40, 40), (0, 0, 0))
    img.paste((255, 255, 255), (20, 20, 40, 40))  # the bottom-right quarter is white
    prep = Preprocessing(height=8, width=8, crop=(0.5, 0.5, 1.0, 1.0))
    out = decode_frame(0, encode_frame(img), prep, max_pixels=10**6)
    assert out.shape == (3, 8, 8) and np.allclose(out, 1.0)  # only white is left
    full = decode_frame(0, encode_frame(img), PREP, max_pixels=10**6)
    assert full.min() < -0.9  # without the crop the black part stays
    (tmp_path / "preprocessor_config.json").write_text(
        __import__("json").dumps(prep.to_hub_dict()))
    assert Preprocessing.from_dir(tmp_path) == prep


def test_a_crop_outside_the_frame_is_refused():
    with pytest.raises(ValueError, match="crop"):
        Preprocessing(crop=(0.6, 0.0, 0.4, 1.0))
