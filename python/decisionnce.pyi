"""DecisionNCE's encoders, zero-shot rewards and objective on a GPU-portable WGSL compute engine.

The official package's surface: ``load(name_or_path, device)`` returns a ``Model`` with
``encode_image``, ``encode_text`` and ``get_reward``; features come back as float32 numpy arrays,
unnormalised. Every call releases the GIL while the device works, and one ``Model`` may be used
from several threads. Errors: ``FileNotFoundError`` (a missing file or model), ``ValueError``
(shapes, dtypes, values, unreadable files), ``RuntimeError`` (the device), with the engine's
message.
"""

import os
from typing import Any, Literal, Sequence, Union, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "Model",
    "RewardCurve",
    "adapter_info",
    "available_models",
    "load",
    "loss",
    "preprocess",
    "tokenize",
    "__version__",
]

__version__: str

_PathLike = Union[str, "os.PathLike[str]"]
#: What ``encode_image`` takes: a path or a PIL image, a list of them, a uint8 array
#: [H, W, 3] / [N, H, W, 3] or a float array [3, H, W] / [N, 3, H, W] (anything ``numpy.asarray``
#: turns into one, a CPU ``torch.Tensor`` included).
_ImageInput = Union[_PathLike, Any, Sequence[Any], npt.ArrayLike]
#: What ``encode_text`` takes: a str, a list of str, or integer token ids [N, context] / [context].
_TextInput = Union[str, Sequence[str], npt.ArrayLike]
#: ``"auto"``, ``"gpu"`` or ``"software"``; ``"cuda"``, ``"cuda:N"`` and ``"cpu"`` (or a
#: ``torch.device``) name ``"gpu"`` and ``"software"``.
_Device = Union[str, Any, None]

@final
class Model:
    """A DecisionNCE (CLIP-format) model on the engine, loaded by ``decisionnce.load``.

    Inference only: BatchNorm in eval mode, no gradients.
    """

    @property
    def embed_dim(self) -> int:
        """The joint embedding size D (1024 for RN50)."""
    @property
    def image_resolution(self) -> int:
        """The input resolution images are preprocessed to (224 for RN50)."""
    @property
    def context_length(self) -> int:
        """Token ids per text (77 for CLIP)."""
    @property
    def name(self) -> str:
        """The architecture read off the checkpoint's shapes (e.g. ``"RN50"``)."""
    @property
    def path(self) -> str:
        """The checkpoint file the model was loaded from."""
    @property
    def device(self) -> str:
        """The adapter the model runs on (name, backend, type, driver)."""
    @property
    def precision(self) -> str:
        """How the encoders store activations: ``"f32"`` or ``"f16"`` (``load(precision=...)``)."""
    def encode_image(self, image: _ImageInput, batch_size: int = 32) -> npt.NDArray[np.float32]:
        """Image features, float32 [N, D], unnormalised.

        Paths and PIL images are preprocessed as CLIP does (PIL's bicubic resize reproduced:
        the same numbers as ``decisionnce embed --image``). Arrays follow the official package's
        rule for tensors: divided by 255 when the largest value is above 10, resized bicubically
        (PyTorch's, no antialiasing) so the shorter side is ``image_resolution``, centre-cropped,
        normalised with CLIP's mean and std.
        """
    def encode_text(
        self, text: _TextInput, truncate: bool = False, batch_size: int = 32
    ) -> npt.NDArray[np.float32]:
        """Text features, float32 [N, D], unnormalised; a text longer than the context is a
        ``ValueError`` unless ``truncate``."""
    def get_reward(
        self, image: _ImageInput, text: _TextInput, truncate: bool = False
    ) -> npt.NDArray[np.float32]:
        """The official reward: ``cosine_similarity(encode_image(image), encode_text(text),
        dim=-1)``, float32 [N]; N images pair with N texts, or one with all."""
    def reward_curve(
        self, frames: Union[_ImageInput, Sequence[_PathLike]], text: str, batch_size: int = 32, truncate: bool = False
    ) -> RewardCurve:
        """r_t = cos(phi(o_t+1), psi(l)) - cos(phi(o_t), psi(l)) for a frame sequence (a folder of
        .png / .jpg files sorted by name, a pattern with * or ?, files, or anything
        ``encode_image`` takes, in time order; at least two frames), as ``decisionnce reward``."""
    def forward(
        self, image: _ImageInput, text: _TextInput
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """``(encode_image(image), encode_text(text))``."""
    def __call__(
        self, image: _ImageInput, text: _TextInput
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """``forward(image, text)``."""
    def eval(self) -> Model:
        """The model itself (it always runs in eval mode)."""

@final
class RewardCurve:
    """A frame sequence's zero-shot rewards for one instruction (``Model.reward_curve``)."""

    @property
    def rewards(self) -> npt.NDArray[np.float32]:
        """r_t for each of the T - 1 steps, float32 [T - 1]."""
    @property
    def similarity(self) -> npt.NDArray[np.float32]:
        """cos(phi(o_t), psi(l)) for each frame, float32 [T]."""
    @property
    def total(self) -> float:
        """The sum of the rewards: cos(last frame) - cos(first frame)."""
    def __len__(self) -> int: ...

def load(name_or_path: _PathLike, device: _Device = None, precision: Literal["f32", "f16"] = "f32") -> Model:
    """Loads a model: ``"DecisionNCE-P"`` / ``"DecisionNCE-T"`` from ``$DECISIONNCE_CACHE`` or
    ``~/.cache/DecisionNCE`` (file name without extension, as the official package caches it;
    nothing is downloaded, a missing file is a ``FileNotFoundError`` saying where to put it), or a
    checkpoint path (``.pth``, nested ``.pth`` as DecisionNCE releases it, or safetensors).
    ``precision="f16"`` runs the encoders on f16 activations (accumulating in f32; features are
    float32 either way; a ``ValueError`` where the adapter has no SHADER_F16)."""

def available_models() -> list[str]:
    """``["DecisionNCE-P", "DecisionNCE-T"]``."""

def adapter_info(device: _Device = None) -> dict[str, Any]:
    """What ``decisionnce info`` says: ``adapters``, ``chosen``, ``name``, ``backend``,
    ``device_type``, ``driver``, ``software``, ``fallback_note``, ``gl_hint``, ``features``
    (name -> {supported, enabled}), ``limits`` (name -> bytes or count) and ``matmul_kernel``."""

def loss(
    visual: npt.ArrayLike,
    text: npt.ArrayLike,
    variant: str = "t",
    logit_scale: float = 100.0,
    device: _Device = None,
) -> tuple[float, npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """The DecisionNCE objective of visual [B, F, D] and text [B, D] embeddings: (loss,
    grad_visual, grad_text), as ``decisionnce loss`` computes them. ``variant``: ``"t"``,
    ``"p"`` or ``"clip"`` (also ``"decisionnce-t"``, ``"decisionnce-p"``)."""

def preprocess(image: _ImageInput, resolution: int = 224) -> npt.NDArray[np.float32]:
    """What ``encode_image`` feeds the encoder: float32 [N, 3, resolution, resolution]."""

def tokenize(texts: Union[str, Sequence[str]], truncate: bool = False) -> npt.NDArray[np.int64]:
    """CLIP's token ids, int64 [N, 77], as ``clip.tokenize`` gives them."""
