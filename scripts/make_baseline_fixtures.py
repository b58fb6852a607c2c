#!/usr/bin/env python3
"""Golden fixtures for the baselines' objectives: tests/fixtures/baseline_*.safetensors.

Each file holds fixed random embeddings (float32) stacked in the official order, and the loss and
gradients computed in float64 from those same values with the official code's formulas
(facebookresearch/vip vip/trainer.py, penn-pal-lab/LIV liv/trainer.py, facebookresearch/r3m
r3m/trainer.py), with the negatives made deterministic: negative k (k = 1..N) pairs clip i with
clip (i + k) mod B where the official code takes a random permutation. Also PyTorch's own float32
error on each (max |float32 result - float64 result|), which the Rust test turns into its
tolerance. The objective alone: no L1/L2 penalties.

    python3 scripts/make_baseline_fixtures.py            # writes tests/fixtures/

Needs torch and safetensors; the Rust tests never run it.
"""

import pathlib

import torch
import torch.nn as nn
from safetensors.torch import save_file

B, D, HIDDEN = 8, 16, 8
GAMMA = 0.98
EPSILON = 1e-8
OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures"

# (file stem, objective, negatives)
CASES = [
    ("baseline_vip_n0", "vip", 0),
    ("baseline_vip_n3", "vip", 3),
    ("baseline_liv_n0", "liv", 0),
    ("baseline_liv_n3", "liv", 3),
    ("baseline_r3m_n3", "r3m", 3),
    ("baseline_r3m_n0", "r3m", 0),
]


def shifted(x, k):
    """Row i is row (i + k) mod B of x."""
    return x[(torch.arange(x.shape[0]) + k) % x.shape[0]]


def l2_sim(a, b):
    return -torch.linalg.norm(a - b, dim=-1)


def cos_sim(a, b):
    a = a / a.norm(dim=-1, keepdim=True)
    b = b / b.norm(dim=-1, keepdim=True)
    return (a * b).sum(-1)


def vip_loss(sim, e0, es0, es1, eg, num_negatives, rescale):
    """vip/trainer.py (rescale False) and LIV's compute_vip_loss (rescale True); r = -1."""
    V_0, V_s, V_s_next = sim(e0, eg), sim(es0, eg), sim(es1, eg)
    if rescale:
        V_0, V_s, V_s_next = V_0 / (1 - GAMMA), V_s / (1 - GAMMA), V_s_next / (1 - GAMMA)
    r = -torch.ones_like(V_0)
    V_loss = (1 - GAMMA) * -V_0.mean() + torch.log(EPSILON + torch.mean(torch.exp(-(r + GAMMA * V_s_next - V_s))))
    if num_negatives > 0:
        V_s_neg = torch.cat([sim(shifted(es0, k), eg) for k in range(1, num_negatives + 1)])
        V_s_next_neg = torch.cat([sim(shifted(es1, k), eg) for k in range(1, num_negatives + 1)])
        if rescale:
            V_s_neg, V_s_next_neg = V_s_neg / (1 - GAMMA), V_s_next_neg / (1 - GAMMA)
        r_neg = -torch.ones_like(V_s_neg)
        V_loss = V_loss + torch.log(EPSILON + torch.mean(torch.exp(-(r_neg + GAMMA * V_s_next_neg - V_s_neg))))
    return V_loss


def clip_loss(image, text):
    """LIV's compute_clip_loss: cosine logits, no temperature."""
    image = image / image.norm(dim=1, keepdim=True)
    text = text / text.norm(dim=1, keepdim=True)
    logits = image @ text.t()
    labels = torch.arange(len(image))
    ce = nn.CrossEntropyLoss()
    return (ce(logits, labels) + ce(logits.t(), labels)) / 2


def head_model(dim, dtype):
    g = torch.Generator().manual_seed(77)
    layers = [nn.Linear(dim * 3, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(),
              nn.Linear(HIDDEN, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, HIDDEN), nn.ReLU(), nn.Linear(HIDDEN, 1)]
    pred = nn.Sequential(*layers)
    with torch.no_grad():
        for p in pred.parameters():
            p.copy_(torch.rand(p.shape, generator=g) * 0.6 - 0.3)
    return pred.to(dtype)


def r3m_loss(e, text, pred, num_neg):
    """r3m/trainer.py: the language term (langweight 1) and the TCN term (tcnweight 1)."""
    e0, eg, es0, es1, es2 = e[:, 0], e[:, 1], e[:, 2], e[:, 3], e[:, 4]

    def get_reward(a, b):
        return pred(torch.cat([a, b, text], -1)).squeeze(-1)

    sim_pos1, sim_pos2, sim_pos3 = get_reward(e0, eg), get_reward(e0, es1), get_reward(e0, es2)
    sim_negs1 = [get_reward(e0, e0)]
    sim_negs2 = [get_reward(e0, es0)]
    sim_negs3 = [get_reward(e0, es1)]
    for k in range(1, num_neg + 1):
        sim_negs1.append(get_reward(shifted(e0, k), shifted(eg, k)))
        sim_negs2.append(get_reward(shifted(e0, k), shifted(es1, k)))
        sim_negs3.append(get_reward(shifted(e0, k), shifted(es2, k)))
    sim_negs_exp1 = torch.exp(torch.stack(sim_negs1, -1))
    sim_negs_exp2 = torch.exp(torch.stack(sim_negs2, -1))
    sim_negs_exp3 = torch.exp(torch.stack(sim_negs3, -1))
    rewloss1 = -torch.log(EPSILON + (torch.exp(sim_pos1) / (EPSILON + torch.exp(sim_pos1) + sim_negs_exp1.sum(-1))))
    rewloss2 = -torch.log(EPSILON + (torch.exp(sim_pos2) / (EPSILON + torch.exp(sim_pos2) + sim_negs_exp2.sum(-1))))
    rewloss3 = -torch.log(EPSILON + (torch.exp(sim_pos3) / (EPSILON + torch.exp(sim_pos3) + sim_negs_exp3.sum(-1))))
    rewloss = ((rewloss1 + rewloss2 + rewloss3) / 3).mean()

    sim_0_2, sim_1_2, sim_0_1 = l2_sim(es2, es0), l2_sim(es2, es1), l2_sim(es1, es0)
    neg2 = [l2_sim(es2, shifted(es2, k)) for k in range(1, num_neg + 1)]
    neg0 = [l2_sim(es0, shifted(es0, k)) for k in range(1, num_neg + 1)]
    zero = torch.zeros_like(sim_0_2)
    neg2 = torch.exp(torch.stack(neg2, -1)).sum(-1) if neg2 else zero
    neg0 = torch.exp(torch.stack(neg0, -1)).sum(-1) if neg0 else zero
    smoothloss1 = -torch.log(EPSILON + (torch.exp(sim_1_2) / (EPSILON + torch.exp(sim_0_2) + torch.exp(sim_1_2) + neg2)))
    smoothloss2 = -torch.log(EPSILON + (torch.exp(sim_0_1) / (EPSILON + torch.exp(sim_0_1) + torch.exp(sim_0_2) + neg0)))
    tcn = ((smoothloss1 + smoothloss2) / 2.0).mean()
    return tcn, rewloss


def evaluate(kind, negatives, visual, text):
    visual = visual.clone().requires_grad_(True)
    text = text.clone().requires_grad_(True)
    out = {}
    e = visual
    if kind == "vip":
        loss = vip_loss(l2_sim, e[:, 0], e[:, 2], e[:, 3], e[:, 1], negatives, rescale=False)
    elif kind == "liv":
        loss = clip_loss(e[:, -1], text)
        loss = loss + vip_loss(cos_sim, e[:, 0], e[:, 2], e[:, 3], e[:, 1], negatives, rescale=True)
        loss = loss + vip_loss(cos_sim, e[:, 0], e[:, 2], e[:, 3], text, negatives, rescale=True)
    else:
        pred = head_model(visual.shape[-1], visual.dtype)
        tcn, lang = r3m_loss(e, text, pred, negatives)
        loss = tcn + lang
        out["tcn_loss"] = tcn.detach().reshape(1)
        out["language_loss"] = lang.detach().reshape(1)
        out["head"] = {f"lang_rew.pred.{n}": p.detach().float() for n, p in pred.named_parameters()}
    loss.backward()
    out["loss"] = loss.detach().reshape(1)
    out["grad_visual"] = visual.grad
    if kind != "vip":
        out["grad_text"] = text.grad
    return out


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    for i, (stem, kind, negatives) in enumerate(CASES):
        g = torch.Generator().manual_seed(2000 + i)
        frames = 4 if kind == "vip" else 5
        text = torch.randn(B, D, generator=g)
        scale = 0.3 if kind != "liv" else 1.0
        # Frames that drift along the clip, so the distances to the goal differ by frame.
        visual = scale * torch.randn(B, frames, D, generator=g)
        visual += 0.5 * scale * torch.linspace(0.0, 1.0, frames)[None, :, None] * text[:, None, :]
        visual, text = visual.float(), text.float()
        want = evaluate(kind, negatives, visual.double(), text.double())
        single = evaluate(kind, negatives, visual, text)
        tensors = {"visual": visual.contiguous(), "text": text.contiguous()}
        tensors.update(want.pop("head", {}))
        single.pop("head", None)
        for name, value in want.items():
            tensors[name] = value.contiguous()
            err = (single[name].double() - value).abs().max()
            tensors[f"{name}_f32_error"] = err.reshape(1)
        meta = {"variant": kind, "negatives": str(negatives), "gamma": repr(GAMMA)}
        save_file(tensors, str(OUT / f"{stem}.safetensors"), metadata=meta)
        errs = ", ".join(f"{k} {tensors[k + '_f32_error'].item():.2e}" for k in want)
        print(f"{stem}: loss {want['loss'].item():.6f}; float32 error: {errs}")


if __name__ == "__main__":
    main()
