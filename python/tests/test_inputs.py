"""Every input encode_image and encode_text accept, and what they return."""

import pathlib

import numpy as np
import pytest
from PIL import Image

import decisionnce
from conftest import IMAGES


def test_paths_pil_images_and_lists_agree(tiny):
    by_path = tiny.encode_image([str(p) for p in IMAGES])
    assert by_path.shape == (3, tiny.embed_dim) and by_path.dtype == np.float32
    np.testing.assert_array_equal(tiny.encode_image([pathlib.Path(p) for p in IMAGES]), by_path)
    pil = [Image.open(p) for p in IMAGES]
    np.testing.assert_array_equal(tiny.encode_image(pil), by_path)
    np.testing.assert_array_equal(tiny.encode_image(tuple(pil)), by_path)
    for i, img in enumerate(pil):
        np.testing.assert_array_equal(tiny.encode_image(img), by_path[i : i + 1])
        np.testing.assert_array_equal(tiny.encode_image(IMAGES[i]), by_path[i : i + 1])
    # Different images give different features.
    assert not np.allclose(by_path[0], by_path[1])


def test_pil_modes_are_converted_as_pil_does(tiny):
    rgb = Image.open(IMAGES[0])
    for mode, via in [("P", "RGB"), ("CMYK", "RGB"), ("1", "L"), ("I", "RGB")]:
        img = rgb.convert(mode)
        np.testing.assert_array_equal(tiny.encode_image(img), tiny.encode_image(img.convert(via)), err_msg=mode)
    pa = rgb.convert("RGBA").convert("PA")
    np.testing.assert_array_equal(tiny.encode_image(pa), tiny.encode_image(pa.convert("RGBA")))


def test_uint8_frames_single_and_batched(tiny):
    frames = np.random.default_rng(1).integers(0, 256, size=(4, 48, 80, 3), dtype=np.uint8)
    batch = tiny.encode_image(frames)
    assert batch.shape == (4, tiny.embed_dim)
    np.testing.assert_array_equal(tiny.encode_image(frames[2]), batch[2:3])
    # Strided views are read in their logical order.
    flipped = frames[:, ::-1]
    np.testing.assert_array_equal(tiny.encode_image(flipped), tiny.encode_image(np.ascontiguousarray(flipped)))
    # Batching does not change an image's features.
    np.testing.assert_array_equal(tiny.encode_image(frames, batch_size=3), batch)


def test_float_arrays_nchw_and_chw(tiny):
    frames = np.random.default_rng(2).integers(0, 256, size=(2, 40, 40, 3), dtype=np.uint8)
    nchw = frames.transpose(0, 3, 1, 2).astype(np.float32)
    as_u8 = tiny.encode_image(frames)
    np.testing.assert_array_equal(tiny.encode_image(nchw), as_u8)
    np.testing.assert_allclose(tiny.encode_image(nchw / 255), as_u8, atol=1e-5)
    np.testing.assert_array_equal(tiny.encode_image(nchw[0]), as_u8[:1])
    np.testing.assert_array_equal(tiny.encode_image(nchw.astype(np.float64)), as_u8)


def test_array_likes_are_arrays(tiny):
    # What numpy.asarray reads (a CPU torch.Tensor does it through __array__) is an array.
    class Frames:
        def __init__(self, a):
            self.a = a

        def __array__(self, dtype=None, copy=None):
            return self.a

    frames = np.random.default_rng(4).random((2, 3, 64, 64), dtype=np.float32)
    np.testing.assert_array_equal(tiny.encode_image(Frames(frames)), tiny.encode_image(frames))


def test_texts_strings_lists_and_token_ids(model):
    texts = ["pick up the cup", "close the microwave"]
    both = model.encode_text(texts)
    assert both.shape == (2, model.embed_dim) and both.dtype == np.float32
    np.testing.assert_array_equal(model.encode_text(tuple(texts)), both)
    one = model.encode_text(texts[1])
    assert one.shape == (1, model.embed_dim)
    np.testing.assert_allclose(one[0], both[1], rtol=1e-5, atol=1e-6)
    ids = decisionnce.tokenize(texts)
    assert ids.dtype == np.int64 and ids.shape == (2, 77)
    assert ids[0, 0] == 49406 and 49407 in ids[0]
    np.testing.assert_array_equal(model.encode_text(ids), both)
    np.testing.assert_array_equal(model.encode_text(ids.astype(np.int32)), both)
    np.testing.assert_allclose(model.encode_text(ids[1]), one, rtol=1e-6)


def test_long_texts_need_truncate(model):
    long = "put the red cup on the plate " * 20
    with pytest.raises(ValueError, match="77"):
        model.encode_text(long)
    assert model.encode_text(long, truncate=True).shape == (1, model.embed_dim)
    assert decisionnce.tokenize(long, truncate=True)[0, -1] == 49407


def test_get_reward_is_the_cosine_of_the_features(model):
    frames = np.random.default_rng(5).integers(0, 256, size=(3, 64, 64, 3), dtype=np.uint8)
    img = model.encode_image(frames).astype(np.float64)
    txt = model.encode_text("open the drawer").astype(np.float64)
    want = (img @ txt[0]) / (np.linalg.norm(img, axis=1) * np.linalg.norm(txt[0]))
    got = model.get_reward(frames, "open the drawer")
    assert got.shape == (3,) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # Pairwise with as many texts as images.
    texts = ["open the drawer", "close the drawer", "wipe the table"]
    t3 = model.encode_text(texts).astype(np.float64)
    pair = (img * t3).sum(1) / (np.linalg.norm(img, axis=1) * np.linalg.norm(t3, axis=1))
    np.testing.assert_allclose(model.get_reward(frames, texts), pair, rtol=1e-6)
    with pytest.raises(ValueError, match="3 images and 2 texts"):
        model.get_reward(frames, texts[:2])


def test_forward_and_call_return_both_features(model):
    img, txt = model(IMAGES[0], "open the drawer")
    np.testing.assert_array_equal(img, model.encode_image(IMAGES[0]))
    np.testing.assert_array_equal(txt, model.encode_text("open the drawer"))
    assert model.eval() is model


def test_reward_curve_of_arrays_and_lists(model):
    frames = np.random.default_rng(6).integers(0, 256, size=(5, 64, 64, 3), dtype=np.uint8)
    curve = model.reward_curve(frames, "open the drawer")
    sim = model.get_reward(frames, "open the drawer")
    np.testing.assert_allclose(curve.similarity, sim, atol=1e-6)
    np.testing.assert_allclose(curve.rewards, np.diff(sim), atol=2e-6)
    pil = [Image.fromarray(f) for f in frames]
    np.testing.assert_array_equal(model.reward_curve(pil, "open the drawer").similarity, curve.similarity)
    assert "4 steps" in repr(curve)
