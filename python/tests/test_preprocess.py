"""The array rule (the official package's preprocessing of tensors) against PIL's and
torchvision's references, and PIL images against open_clip's transform."""

import numpy as np
import pytest
from PIL import Image

import decisionnce
from conftest import CLIP_IO, FIXTURES, read_safetensors

PIL_REF, _ = read_safetensors(CLIP_IO / "pixels.safetensors")
TORCH_REF, TORCH_META = read_safetensors(FIXTURES / "python" / "array_rule.safetensors")


@pytest.mark.parametrize("key", sorted(PIL_REF))
def test_pil_images_match_open_clips_transform_bit_for_bit(key):
    name, size = key.rsplit("_", 1)
    img = Image.open(CLIP_IO / f"image_{name}.png")
    got = decisionnce.preprocess(img, int(size))
    assert got.shape == (1,) + PIL_REF[key].shape
    np.testing.assert_array_equal(got[0], PIL_REF[key])
    # The file itself goes through the same rule.
    np.testing.assert_array_equal(decisionnce.preprocess(CLIP_IO / f"image_{name}.png", int(size)), got)


def test_arrays_at_the_model_resolution_are_the_pil_transform():
    # The RGB fixture is 37 x 23: at 23 no resize happens, so the array rule (divide by 255, crop,
    # normalise) must give open_clip's PIL transform of the same pixels exactly.
    pixels = np.asarray(Image.open(CLIP_IO / "image_rgb.png"))
    assert pixels.shape == (23, 37, 3) and pixels.dtype == np.uint8
    np.testing.assert_array_equal(decisionnce.preprocess(pixels, 23)[0], PIL_REF["rgb_23"])
    chw = pixels.transpose(2, 0, 1).astype(np.float32) / 255
    np.testing.assert_array_equal(decisionnce.preprocess(chw, 23)[0], PIL_REF["rgb_23"])


@pytest.mark.parametrize("case", ["u8_down", "f32_up", "f32_255"])
def test_array_rule_matches_torchvision(case):
    r = int(TORCH_META["resolution"])
    got = decisionnce.preprocess(TORCH_REF[f"{case}_input"], r)
    want = TORCH_REF[case]
    assert got.shape == want.shape == (want.shape[0], 3, r, r)
    # Float32 bicubic sums in another order: a few ulps of values of order 1.
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-5)


def test_array_rule_divides_by_255_only_above_10():
    rng = np.random.default_rng(0)
    unit = rng.random((1, 3, 24, 24), dtype=np.float32)
    # Values up to 10 are taken as [0, 1] pixels, larger ones as [0, 255]; one value above 10
    # anywhere in the batch scales the whole batch.
    np.testing.assert_allclose(decisionnce.preprocess(unit * 255, 24), decisionnce.preprocess(unit, 24), atol=1e-5)
    mixed = np.concatenate([unit, unit * 255])
    got = decisionnce.preprocess(mixed, 24)
    np.testing.assert_allclose(got[1], decisionnce.preprocess(unit, 24)[0], atol=1e-5)
    assert not np.allclose(got[0], got[1], atol=1e-2)
    # float64 is read as float32.
    np.testing.assert_array_equal(decisionnce.preprocess(unit.astype(np.float64), 24), decisionnce.preprocess(unit, 24))
