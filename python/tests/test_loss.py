"""decisionnce.loss against the committed objective fixtures (PyTorch float64) and the CLI."""

import numpy as np
import pytest

import decisionnce
from conftest import DEVICE, FIXTURES, read_safetensors

CASES = sorted(FIXTURES.glob("objective_*.safetensors"))


def test_every_variant_has_a_fixture():
    variants = {read_safetensors(p)[1]["variant"] for p in CASES}
    assert variants == {"p", "t", "clip"}


@pytest.mark.parametrize("path", CASES, ids=lambda p: p.stem)
def test_loss_and_gradients_match_pytorch(path):
    ref, meta = read_safetensors(path)
    loss, gv, gt = decisionnce.loss(
        ref["visual"], ref["text"], variant=meta["variant"], logit_scale=float(meta["logit_scale"]), device=DEVICE
    )
    assert isinstance(loss, float)
    assert gv.dtype == gt.dtype == np.float32
    assert gv.shape == ref["visual"].shape and gt.shape == ref["text"].shape
    for key, got in [("loss", np.array([loss])), ("grad_visual", gv), ("grad_text", gt)]:
        want = ref[key]
        # As tests/engine/infonce.rs: ten times PyTorch's own float32 error, or 1e-5 of the scale.
        tol = max(10 * ref[f"{key}_f32_error"][0], 1e-5 * max(np.abs(want).max(), 1e-3))
        assert np.abs(got.astype(np.float64) - want).max() <= tol, key


@pytest.mark.parametrize("path", CASES[:2], ids=lambda p: p.stem)
def test_loss_is_the_clis(cli, tmp_path, path):
    ref, meta = read_safetensors(path)
    out = tmp_path / "loss.safetensors"
    args = ["--variant", meta["variant"], "--logit-scale", meta["logit_scale"]]
    cli("--adapter", DEVICE, "loss", "--input", path, *args, "--out", out)
    want, _ = read_safetensors(out)
    loss, gv, gt = decisionnce.loss(
        ref["visual"], ref["text"], meta["variant"], float(meta["logit_scale"]), device=DEVICE
    )
    assert np.float32(loss) == want["loss"].reshape(())
    np.testing.assert_array_equal(gv, want["grad_visual"])
    np.testing.assert_array_equal(gt, want["grad_text"])


def test_variant_names_and_float64_inputs():
    ref, meta = read_safetensors(FIXTURES / "objective_t_f2.safetensors")
    a = decisionnce.loss(ref["visual"], ref["text"], "t", device=DEVICE)
    b = decisionnce.loss(ref["visual"].astype(np.float64), ref["text"], "decisionnce-t", device=DEVICE)
    assert a[0] == b[0]
    np.testing.assert_array_equal(a[1], b[1])


def test_bad_inputs_are_value_errors():
    ref, _ = read_safetensors(FIXTURES / "objective_t_f2.safetensors")
    v, t = ref["visual"], ref["text"]
    with pytest.raises(ValueError, match=r"visual must be \[B, F, D\]"):
        decisionnce.loss(v[:, 0], t, device=DEVICE)
    with pytest.raises(ValueError, match="batch sizes differ"):
        decisionnce.loss(v, t[:3], device=DEVICE)
    with pytest.raises(ValueError, match="float32 or float64"):
        decisionnce.loss(v.astype(np.int32), t, device=DEVICE)
    bad = t.copy()
    bad[2] = 0
    with pytest.raises(ValueError, match="text row 2 is all zero"):
        decisionnce.loss(v, bad, device=DEVICE)
    with pytest.raises(ValueError, match="p needs an even number of frames"):
        decisionnce.loss(np.concatenate([v, v[:, :1]], 1), t, "p", device=DEVICE)
    with pytest.raises(ValueError, match="unknown"):
        decisionnce.loss(v, t, "q", device=DEVICE)
