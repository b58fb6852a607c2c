"""Writes tests/fixtures/adam.safetensors: parameters, ten steps of gradients, and the parameters
PyTorch's Adam / AdamW produce after one and ten steps, with the weight-decay rule of the official
DecisionNCE run (L2 decay only on weights of rank >= 2 that are not biases), with and without
global-norm gradient clipping.

    python3 scripts/make_optim_fixtures.py
"""
import pathlib

import torch
from safetensors.torch import save_file

torch.manual_seed(0)
SHAPES = {"layer.weight": (4, 3), "layer.bias": (3,), "norm.weight": (5,), "proj": (2, 6)}
STEPS = 10
LR, WD, EPS = 1e-2, 1e-3, 1e-6

init = {k: torch.randn(s, dtype=torch.float32) for k, s in SHAPES.items()}
grads = [{k: torch.randn(s, dtype=torch.float32) for k, s in SHAPES.items()} for _ in range(STEPS)]


def run(kind, clip):
    params = {k: v.clone().requires_grad_(True) for k, v in init.items()}
    decay = [p for k, p in params.items() if p.ndim >= 2 and not k.endswith(".bias")]
    no_decay = [p for k, p in params.items() if not (p.ndim >= 2 and not k.endswith(".bias"))]
    groups = [{"params": decay, "weight_decay": WD}, {"params": no_decay, "weight_decay": 0.0}]
    cls = torch.optim.AdamW if kind == "adamw" else torch.optim.Adam
    opt = cls(groups, lr=LR, betas=(0.9, 0.999), eps=EPS, foreach=False)
    out = {}
    for step in range(STEPS):
        for k, p in params.items():
            p.grad = grads[step][k].clone()
        if clip is not None:
            torch.nn.utils.clip_grad_norm_(list(params.values()), clip)
        opt.step()
        if step in (0, STEPS - 1):
            for k, p in params.items():
                out[f"{kind}{'_clip' if clip else ''}/step{step + 1}/{k}"] = p.detach().clone()
    return out


tensors = {f"init/{k}": v for k, v in init.items()}
for step, g in enumerate(grads):
    for k, v in g.items():
        tensors[f"grad{step}/{k}"] = v
for kind, clip in [("adam", None), ("adamw", None), ("adam", 0.5)]:
    tensors.update(run(kind, clip))

path = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "adam.safetensors"
path.parent.mkdir(parents=True, exist_ok=True)
save_file({k: v.contiguous() for k, v in tensors.items()}, str(path),
          metadata={"lr": str(LR), "weight_decay": str(WD), "eps": str(EPS), "steps": str(STEPS)})
print(f"wrote {path} ({len(tensors)} tensors)")
