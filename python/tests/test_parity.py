"""The package against the CLI on the committed CLIP fixtures: the same checkpoint, inputs and
batches give identical numbers (same adapter, same kernels)."""

import numpy as np
import pytest

import decisionnce
from conftest import CLIP_IO, CLIP_MODEL, DEVICE, IMAGES, read_safetensors

CHECKPOINTS = [
    CLIP_MODEL / "tiny.pth",
    CLIP_MODEL / "tiny_nested.pth",
    CLIP_MODEL / "tiny.safetensors",
    CLIP_IO / "tiny_clip.pth",
    CLIP_IO / "tiny_clip_nested.pth",
    CLIP_IO / "tiny_clip.safetensors",
]

TEXTS = ["pick up the red cup", "Put the spoon in the bowl.", "open the drawer"]


def cli_embed(cli, tmp_path, ckpt, *args):
    out = tmp_path / "out.safetensors"
    cli("--adapter", DEVICE, "embed", "--checkpoint", ckpt, *args, "--out", out)
    tensors, meta = read_safetensors(out)
    return tensors, meta


@pytest.mark.parametrize("ckpt", CHECKPOINTS, ids=lambda p: p.name)
def test_image_features_are_the_clis(cli, tmp_path, ckpt):
    args = [a for p in IMAGES for a in ("--image", p)]
    want, meta = cli_embed(cli, tmp_path, ckpt, *args)
    m = decisionnce.load(ckpt, device=DEVICE)
    got = m.encode_image([str(p) for p in IMAGES])
    assert got.dtype == np.float32 and got.shape == want["image"].shape == (3, m.embed_dim)
    np.testing.assert_array_equal(got, want["image"])
    assert meta["model"] == m.name


def test_pth_nested_and_safetensors_are_one_model():
    feats = [decisionnce.load(c, device=DEVICE).encode_image(IMAGES[0]) for c in CHECKPOINTS[:3]]
    np.testing.assert_array_equal(feats[0], feats[1])
    np.testing.assert_array_equal(feats[0], feats[2])


def test_text_features_are_the_clis(cli, tmp_path, full_vocab, model):
    args = [a for t in TEXTS for a in ("--text", t)]
    want, _ = cli_embed(cli, tmp_path, full_vocab, *args)
    np.testing.assert_array_equal(model.encode_text(TEXTS), want["text"])
    # Token ids (what clip.tokenize gives) are the same input.
    np.testing.assert_array_equal(model.encode_text(decisionnce.tokenize(TEXTS)), want["text"])


def test_batches_are_the_clis(cli, tmp_path, full_vocab, model):
    frames = [str(IMAGES[i % 3]) for i in range(5)]
    args = [a for p in frames for a in ("--image", p)]
    want, _ = cli_embed(cli, tmp_path, full_vocab, "--batch-size", "2", *args)
    np.testing.assert_array_equal(model.encode_image(frames, batch_size=2), want["image"])


def test_array_features_are_the_clis_on_the_same_pixels(cli, tmp_path, tiny):
    from conftest import write_safetensors

    frames = np.random.default_rng(3).integers(0, 256, size=(3, 50, 70, 3), dtype=np.uint8)
    pixels = decisionnce.preprocess(frames, tiny.image_resolution)
    write_safetensors(tmp_path / "pixels.safetensors", {"pixel_values": pixels})
    want, _ = cli_embed(cli, tmp_path, CLIP_MODEL / "tiny.safetensors", "--pixels", tmp_path / "pixels.safetensors")
    np.testing.assert_array_equal(tiny.encode_image(frames), want["image"])


def test_reward_curve_is_the_clis(cli, tmp_path, full_vocab, model):
    from PIL import Image

    folder = tmp_path / "frames"
    folder.mkdir()
    for t in range(4):
        y, x = np.mgrid[0:30, 0:40]
        img = np.stack([x * 6 + t * 40, y * 8, np.full_like(x, t * 60)], -1).astype(np.uint8)
        Image.fromarray(img).save(folder / f"frame_{t:03}.png")
    text = "open the drawer"
    out = cli("--adapter", DEVICE, "reward", "--checkpoint", full_vocab, "--text", text, "--frames", folder)
    rows = [line.split("\t") for line in out.strip().splitlines()[1:]]
    curve = model.reward_curve(folder, text)
    assert len(curve) == 3 and curve.similarity.shape == (4,)
    # The CLI prints six decimals of the same float32 values.
    for t, r in enumerate(curve.rewards):
        assert rows[t][3] == f"{r:.6f}"
    assert rows[-1][0] == "total" and rows[-1][3] == f"{curve.total:.6f}"
    # A pattern and a list of files name the same frames.
    np.testing.assert_array_equal(model.reward_curve(str(folder / "frame_*.png"), text).rewards, curve.rewards)
    files = sorted(folder.iterdir())
    np.testing.assert_array_equal(model.reward_curve(files, text).rewards, curve.rewards)
    # The rewards are the steps of the similarity, and the total their sum.
    np.testing.assert_allclose(np.diff(curve.similarity), curve.rewards, atol=1e-7)
    assert abs(curve.total - float(np.sum(curve.rewards))) < 1e-6
