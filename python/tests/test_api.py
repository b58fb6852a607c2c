"""load's name resolution, available_models, adapter_info, and errors as Python exceptions."""

import shutil

import numpy as np
import pytest

import decisionnce
from conftest import CLIP_MODEL, DEVICE, IMAGES


def test_available_models():
    assert decisionnce.available_models() == ["DecisionNCE-P", "DecisionNCE-T"]


def test_names_resolve_in_the_cache(tmp_path, monkeypatch):
    home = tmp_path / "home"
    cache = home / ".cache" / "DecisionNCE"
    cache.mkdir(parents=True)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.delenv("DECISIONNCE_CACHE", raising=False)
    with pytest.raises(FileNotFoundError) as e:
        decisionnce.load("DecisionNCE-T", device=DEVICE)
    assert str(cache / "DecisionNCE-T") in str(e.value) and "Nothing is downloaded" in str(e.value)
    # The official cache: the release under its name, no extension (a nested .pth here).
    shutil.copy(CLIP_MODEL / "tiny_nested.pth", cache / "DecisionNCE-T")
    m = decisionnce.load("DecisionNCE-T", device=DEVICE)
    assert m.path == str(cache / "DecisionNCE-T")
    # $DECISIONNCE_CACHE is searched first.
    other = tmp_path / "elsewhere"
    other.mkdir()
    shutil.copy(CLIP_MODEL / "tiny.safetensors", other / "DecisionNCE-T")
    monkeypatch.setenv("DECISIONNCE_CACHE", str(other))
    assert decisionnce.load("DecisionNCE-T", device=DEVICE).path == str(other / "DecisionNCE-T")
    with pytest.raises(FileNotFoundError) as e:
        decisionnce.load("DecisionNCE-P", device=DEVICE)
    assert str(other / "DecisionNCE-P") in str(e.value) and str(cache / "DecisionNCE-P") in str(e.value)


def test_devices():
    for name in ["software", "cpu", "SOFTWARE"]:
        assert decisionnce.load(CLIP_MODEL / "tiny.safetensors", device=name).device
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        decisionnce.load(CLIP_MODEL / "tiny.safetensors", device="tpu")


def test_adapter_info_is_the_info_command(cli):
    info = decisionnce.adapter_info(DEVICE)
    text = cli("--adapter", DEVICE, "info")
    assert f"adapters found: {len(info['adapters'])}" in text
    assert info["chosen"] in text and info["matmul_kernel"] in text
    assert set(info["features"]) == {"SHADER_F16", "SUBGROUP", "TIMESTAMP_QUERY"}
    for f in info["features"].values():
        assert f["supported"] or not f["enabled"]
    mib = info["limits"]["max_storage_buffer_binding_size"] >> 20
    assert f"max_storage_buffer_binding_size   {mib} MiB" in text
    assert isinstance(info["software"], bool) and isinstance(info["limits"]["max_compute_workgroup_size"], list)


def test_model_properties(tiny):
    assert (tiny.embed_dim, tiny.image_resolution, tiny.context_length) == (32, 64, 77)
    assert tiny.path.endswith("tiny.safetensors") and "Model(" in repr(tiny)
    assert tiny.precision == "f32" and "precision=f32" in repr(tiny)


def test_precision_f16_features_stay_close_to_f32():
    path = CLIP_MODEL / "tiny.safetensors"
    with pytest.raises(ValueError, match="expected f32 or f16"):
        decisionnce.load(path, device=DEVICE, precision="bf16")
    if not decisionnce.adapter_info(DEVICE)["features"]["SHADER_F16"]["supported"]:
        with pytest.raises(ValueError, match="SHADER_F16"):
            decisionnce.load(path, device=DEVICE, precision="f16")
        return
    half = decisionnce.load(path, device=DEVICE, precision="f16")
    full = decisionnce.load(path, device=DEVICE)
    assert half.precision == "f16"
    a, b = half.encode_image([str(p) for p in IMAGES]), full.encode_image([str(p) for p in IMAGES])
    assert a.dtype == np.float32 and a.shape == b.shape
    assert np.all(np.linalg.norm(a - b, axis=1) <= 1e-2 * np.linalg.norm(b, axis=1))


def test_missing_files_are_file_not_found(tiny, tmp_path):
    with pytest.raises(FileNotFoundError, match="no such file"):
        decisionnce.load(tmp_path / "nope.pth", device=DEVICE)
    with pytest.raises(FileNotFoundError, match="nope.png"):
        tiny.encode_image(str(tmp_path / "nope.png"))
    with pytest.raises(FileNotFoundError):
        tiny.reward_curve([str(IMAGES[0]), str(tmp_path / "nope.png")], "x")


def test_corrupt_checkpoints_are_value_errors(tmp_path):
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint at all" * 10)
    with pytest.raises(ValueError, match="junk.pth"):
        decisionnce.load(junk, device=DEVICE)
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes((CLIP_MODEL / "tiny.safetensors").read_bytes()[:5000])
    with pytest.raises(ValueError, match="cut.safetensors"):
        decisionnce.load(cut, device=DEVICE)
    zip_cut = tmp_path / "cut.pth"
    zip_cut.write_bytes((CLIP_MODEL / "tiny.pth").read_bytes()[:20000])
    with pytest.raises(ValueError, match="cut.pth"):
        decisionnce.load(zip_cut, device=DEVICE)


def test_corrupt_images_are_value_errors(tiny, tmp_path):
    bad = tmp_path / "cut.png"
    bad.write_bytes(IMAGES[0].read_bytes()[:300])
    with pytest.raises(ValueError, match="truncated PNG"):
        tiny.encode_image(str(bad))


def test_wrong_dtypes_and_shapes_are_value_errors(tiny):
    with pytest.raises(ValueError, match="got dtype int32"):
        tiny.encode_image(np.zeros((2, 3, 8, 8), np.int32))
    with pytest.raises(ValueError, match=r"uint8 array of shape \[2, 8, 8, 4\]"):
        tiny.encode_image(np.zeros((2, 8, 8, 4), np.uint8))
    with pytest.raises(ValueError, match=r"float array of shape \[8, 8, 3\]"):
        tiny.encode_image(np.zeros((8, 8, 3), np.float32))
    with pytest.raises(ValueError, match="not finite"):
        tiny.encode_image(np.full((1, 3, 8, 8), np.nan, np.float32))
    with pytest.raises(ValueError, match=r"token ids must be \[N, 77\]"):
        tiny.encode_text(np.zeros((2, 10), np.int64))
    with pytest.raises(ValueError, match="outside the vocabulary of 256"):
        tiny.encode_text(np.full((1, 77), 300, np.int64))
    with pytest.raises(ValueError, match="not a valid id"):
        tiny.encode_text(np.full((1, 77), -1, np.int64))
    with pytest.raises(ValueError, match="integer array of token ids"):
        tiny.encode_text(np.zeros((1, 77), np.float32))
    with pytest.raises(ValueError, match="at least two frames"):
        tiny.reward_curve([str(IMAGES[0])], "x")
    with pytest.raises(ValueError, match="batch_size"):
        tiny.encode_image(IMAGES[0], batch_size=0)
    with pytest.raises(ValueError, match="empty"):
        tiny.encode_image([])


def test_wrong_types_are_type_errors(tiny):
    with pytest.raises(TypeError, match="item 1 of the list"):
        tiny.encode_image([str(IMAGES[0]), 3])
    with pytest.raises(TypeError, match="texts are a str"):
        tiny.encode_text(3.5)
    with pytest.raises(TypeError):
        tiny.encode_text(["a", 3])


def test_non_finite_weights_warn(tmp_path):
    from conftest import read_safetensors, write_safetensors

    tensors, _ = read_safetensors(CLIP_MODEL / "tiny.safetensors")
    tensors["ln_final.bias"] = tensors["ln_final.bias"].copy()
    tensors["ln_final.bias"][3] = np.inf
    path = tmp_path / "poisoned.safetensors"
    write_safetensors(path, tensors)
    with pytest.warns(UserWarning, match=r"1 tensors hold NaN or infinite values: ln_final.bias \(1 values\)"):
        decisionnce.load(path, device=DEVICE)


def test_checkpoints_with_a_baseline_s_reward_head_load_as_the_encoders(tmp_path):
    """An R3M checkpoint keeps its language-reward head beside the encoders (`lang_rew.pred.*`, as
    `train --loss r3m` saves it, with Adam's moments as a training checkpoint has them): the package
    loads the encoders and gives the features the plain checkpoint gives."""
    from conftest import read_safetensors, write_safetensors

    tensors, _ = read_safetensors(CLIP_MODEL / "tiny.safetensors")
    rng = np.random.default_rng(0)
    d = tensors["text_projection"].shape[1]
    head = {}
    for k, (i, o) in enumerate([(3 * d, 16), (16, 16), (16, 16), (16, 16), (16, 1)]):
        head[f"lang_rew.pred.{2 * k}.weight"] = rng.standard_normal((o, i)).astype(np.float32)
        head[f"lang_rew.pred.{2 * k}.bias"] = rng.standard_normal(o).astype(np.float32)
    moments = {f"optimizer.exp_avg.{n}": np.zeros_like(v) for n, v in head.items()}
    path = tmp_path / "r3m.safetensors"
    write_safetensors(path, {**tensors, **head, **moments})
    plain = decisionnce.load(CLIP_MODEL / "tiny.safetensors", device=DEVICE)
    r3m = decisionnce.load(path, device=DEVICE)
    ids = np.zeros((2, 77), dtype=np.int64)
    ids[:, 0], ids[0, 1:4], ids[1, 1:3] = 1, [5, 9, 2], [7, 3]
    ids[0, 4], ids[1, 3] = 255, 255
    np.testing.assert_array_equal(r3m.encode_text(ids), plain.encode_text(ids))
    frames = rng.integers(0, 256, size=(2, 64, 64, 3), dtype=np.uint8)
    np.testing.assert_array_equal(r3m.encode_image(frames), plain.encode_image(frames))
