"""Shared helpers for the decisionnce package's tests: the repository's fixtures, the CLI binary
the package is compared with, and a plain safetensors reader and writer (numpy only, so the
reference files are read independently of the engine)."""

import json
import os
import pathlib
import struct
import subprocess

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]
FIXTURES = REPO / "tests" / "fixtures"
CLIP_MODEL = FIXTURES / "clip_model"
CLIP_IO = FIXTURES / "clip_io"
IMAGES = [CLIP_IO / f"image_{n}.png" for n in ("rgb", "gray", "rgba")]
#: The adapter for every test, as the CLI and the Rust tests read it.
DEVICE = os.environ.get("DECISIONNCE_ADAPTER", "auto")

_DTYPES = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "I32": np.int32, "F16": np.float16, "U8": np.uint8}


def read_safetensors(path):
    """{name: array} and the metadata of a safetensors file."""
    raw = pathlib.Path(path).read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    meta = header.pop("__metadata__", {})
    body = raw[8 + n :]
    out = {}
    for name, info in header.items():
        start, end = info["data_offsets"]
        out[name] = np.frombuffer(body[start:end], dtype=_DTYPES[info["dtype"]]).reshape(info["shape"]).copy()
    return out, meta


def write_safetensors(path, tensors):
    """Writes {name: array} (float32, float64 or int64) as safetensors."""
    names = {np.dtype(v).name: k for k, v in _DTYPES.items()}
    header, chunks, offset = {}, [], 0
    for name, arr in tensors.items():
        arr = np.asarray(arr, order="C")
        data = arr.tobytes()
        header[name] = {"dtype": names[arr.dtype.name], "shape": list(arr.shape), "data_offsets": [offset, offset + len(data)]}
        chunks.append(data)
        offset += len(data)
    blob = json.dumps(header).encode()
    blob += b" " * (-len(blob) % 8)
    pathlib.Path(path).write_bytes(struct.pack("<Q", len(blob)) + blob + b"".join(chunks))


@pytest.fixture(scope="session")
def cli():
    """Runs the `decisionnce` binary ($DECISIONNCE_BIN, else the release build in the target
    folder) and returns its standard output; a failure fails the test with its stderr."""
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    binary = pathlib.Path(os.environ.get("DECISIONNCE_BIN", target / "release" / "decisionnce"))
    if not binary.is_file():
        pytest.fail(f"{binary}: the CLI binary is not built (cargo build --release, or set DECISIONNCE_BIN)")

    def run(*args):
        done = subprocess.run([str(binary), *map(str, args)], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        return done.stdout

    return run


@pytest.fixture(scope="session")
def full_vocab(tmp_path_factory):
    """The tiny CLIP fixture with CLIP's full vocabulary (49408 token embeddings), so that real
    instructions tokenize into it: written once as safetensors, as tests/cli_embed.rs does."""
    tensors, _ = read_safetensors(CLIP_MODEL / "tiny.safetensors")
    i = np.arange(49408 * 64, dtype=np.int64)
    tensors["token_embedding.weight"] = (((i * 7919 % 1000) / 1000.0 - 0.5) * 0.04).astype(np.float32).reshape(49408, 64)
    path = tmp_path_factory.mktemp("models") / "full_vocab.safetensors"
    write_safetensors(path, tensors)
    return path


@pytest.fixture(scope="session")
def tiny():
    """The tiny CLIP fixture (64 px, D = 32, a vocabulary of 256) as safetensors."""
    import decisionnce

    return decisionnce.load(CLIP_MODEL / "tiny.safetensors", device=DEVICE)


@pytest.fixture(scope="session")
def model(full_vocab):
    import decisionnce

    return decisionnce.load(full_vocab, device=DEVICE)
