#!/usr/bin/env python3
"""Writes tests/fixtures/clip_io/: reference data for checkpoint loading, the tokenizer and image
preprocessing (tests/clip_io.rs reads it with no Python).

- tiny_clip.pth / tiny_clip.safetensors: a small random CLIP-format state dict (open_clip's CLIP
  with a ModifiedResNet of width 2, layers (2, 1, 3, 1), 64 px; a 2-layer text transformer of
  width 64, vocab 64, context 16). BatchNorm statistics and affine parameters are random too.
  Every float is rounded to float16 precision first, so the f16 copies below are exact. In the
  .pth, `positional_embedding` is stored as float16, `visual.attnpool.c_proj.weight` as a
  transposed (non-contiguous) view and `ln_final.weight` / `ln_final.bias` as views at offsets
  into one shared storage.
- tiny_clip_nested.pth: DecisionNCE's release layout, {'model': {'model.' + k: v}, 'optimizer':
  ..., 'epoch': ..., 'args': Namespace(...)}, all floats stored as float16.
- wrapped_state_dict.pth: a few tensors under {'state_dict': {'module.' + k: v}}.
- module_object.pth (torch.save of a module), torchscript.pt (torch.jit.save), legacy.pth (the
  pre-1.6 format): files that must be refused with a clear error.
- tiny_clip_expected.json: the configuration CLIP's build_model infers, and per tensor its shape,
  stored dtype, sum and first values.
- tokens.json: open_clip's token ids for instructions with punctuation, numbers, apostrophes,
  unicode, HTML entities, odd whitespace and over-long text (open_clip truncates; `too_long` says
  where clip.tokenize would refuse), plus CLIP's own handling of literal special tokens;
  tokens_random.json: open_clip's BPE ids for 400 random mixtures of scripts, punctuation, emoji,
  quotes, ligatures, entities and control characters (leaving out those ftfy repairs as mojibake).
- image_{rgb,gray,rgba}.png and pixels.safetensors: small test images and open_clip's eval
  transform of them at several resolutions (upscaling, downscaling, no resize).

Run from the repository root: python3 scripts/make_clip_io_fixtures.py
Needs: torch, safetensors, open_clip_torch (pip install open_clip_torch), numpy, Pillow.
"""
import argparse
import json
import math
import os

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file

import open_clip
from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg
from open_clip.tokenizer import SimpleTokenizer
from open_clip.transform import image_transform

OUT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests", "fixtures", "clip_io")


def tiny_state_dict():
    torch.manual_seed(0)
    model = CLIP(
        embed_dim=32,
        vision_cfg=CLIPVisionCfg(layers=(2, 1, 3, 1), width=2, image_size=64),
        text_cfg=CLIPTextCfg(context_length=16, vocab_size=64, width=64, heads=1, layers=2),
    )
    sd = {}
    g = torch.Generator().manual_seed(1)
    for k, v in model.state_dict().items():
        if v.dtype == torch.int64:  # BatchNorm's num_batches_tracked
            sd[k] = torch.randint(0, 1000, v.shape, generator=g, dtype=torch.int64)
        elif k.endswith("running_var"):
            sd[k] = torch.rand(v.shape, generator=g) + 0.5
        elif k == "logit_scale":
            sd[k] = torch.tensor(math.log(1 / 0.07))
        else:
            sd[k] = torch.randn(v.shape, generator=g) * 0.2
        if sd[k].is_floating_point():
            sd[k] = sd[k].half().float()  # exact in float16
    return sd


def with_views(sd):
    """Same values, stored with a transposed view, shared offset storages and one f16 tensor."""
    out = dict(sd)
    w = sd["visual.attnpool.c_proj.weight"]
    out["visual.attnpool.c_proj.weight"] = w.t().contiguous().t()
    assert not out["visual.attnpool.c_proj.weight"].is_contiguous()
    base = torch.zeros(200)
    base[10:74] = sd["ln_final.weight"]
    base[100:164] = sd["ln_final.bias"]
    out["ln_final.weight"] = base[10:74]
    out["ln_final.bias"] = base[100:164]
    assert out["ln_final.bias"].storage_offset() == 100
    out["positional_embedding"] = sd["positional_embedding"].half()
    return out


def expected(sd):
    tensors = {}
    for k, v in sd.items():
        flat = v.reshape(-1).double()
        tensors[k] = {
            "shape": list(v.shape),
            "dtype": str(v.dtype).replace("torch.", ""),
            "sum": flat.sum().item(),
            "first": flat[:4].tolist(),
        }
    config = {
        "embed_dim": 32,
        "vision_layers": [2, 1, 3, 1],
        "vision_width": 2,
        "vision_heads": 2 * 32 // 64,
        "image_resolution": 64,
        "context_length": 16,
        "vocab_size": 64,
        "transformer_width": 64,
        "transformer_heads": 1,
        "transformer_layers": 2,
    }
    return {"config": config, "tensors": tensors}


def write_checkpoints():
    sd = tiny_state_dict()
    save_file({k: v.contiguous() for k, v in sd.items()}, os.path.join(OUT, "tiny_clip.safetensors"),
              metadata={"format": "pt"})
    torch.save(with_views(sd), os.path.join(OUT, "tiny_clip.pth"))

    nested = {}
    for k, v in with_views(sd).items():
        nested["model." + k] = v.half() if v.is_floating_point() and v.is_contiguous() else v
    torch.save(
        {
            "model": nested,
            "optimizer": {
                "state": {0: {"step": torch.tensor(3.0), "exp_avg": torch.zeros(2)}},
                "param_groups": [{"lr": 1e-5, "betas": (0.9, 0.999), "eps": 1e-6, "weight_decay": 1e-3,
                                  "params": [0]}],
            },
            "epoch": 7,
            "args": argparse.Namespace(lr=1e-5, name="DecisionNCE-T", batch_size=1024),
        },
        os.path.join(OUT, "tiny_clip_nested.pth"),
    )
    small = {k: sd[k] for k in ["logit_scale", "ln_final.weight", "ln_final.bias", "text_projection"]}
    torch.save({"state_dict": {"module." + k: v for k, v in small.items()}, "step": 100},
               os.path.join(OUT, "wrapped_state_dict.pth"))

    torch.manual_seed(0)
    torch.save(torch.nn.Linear(2, 2), os.path.join(OUT, "module_object.pth"))
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), os.path.join(OUT, "torchscript.pt"))
    torch.save({"w": torch.ones(2)}, os.path.join(OUT, "legacy.pth"), _use_new_zipfile_serialization=False)

    with open(os.path.join(OUT, "tiny_clip_expected.json"), "w") as f:
        json.dump(expected(sd), f, indent=1)


TEXTS = [
    "pick up the red cup",
    "Put the spoon in the bowl.",
    "open the drawer, then close it!",
    "don't touch the knife",
    "it's the robot's turn; they're done, we've seen it, I'm sure you'll agree, he'd know",
    "I'M SHOUTING, YOU'LL SEE",
    "we've got 3 apples and 12 oranges",
    "move 2.5 cm to the left (slowly)",
    "numbers 1234567890 and 3.14159 and -42",
    "  lots   of\twhitespace \n here  ",
    "tab\tand\u00a0nbsp\u2003em space\u3000ideographic",
    "UPPER CASE Instruction With MiXeD case",
    "caf\u00e9 cr\u00e8me br\u00fbl\u00e9e",
    "cafe\u0301 decomposed accent",
    "na\u00efve fa\u00e7ade \u2014 em dash \u2013 en dash",
    "don\u2019t use curly quotes \u201cplease\u201d",
    "\ufb01ll the \ufb02ask",
    "\uff26\uff35\uff2c\uff2c\uff37\uff29\uff24\uff34\uff28 text",
    "\u65e5\u672c\u8a9e\u306e\u30c6\u30ad\u30b9\u30c8 and \u4e2d\u6587",
    "emoji \U0001f916\U0001f44d test",
    "\u03a3\u038a\u03a3\u03a5\u03a6\u039f\u03a3 greek capitals",
    "Tom &amp; Jerry &lt;3 &quot;quoted&quot; &#39;single&#39; &copy2024",
    "&amp;amp; double escaped",
    "hashtag #robot @user email a.b@c.com http://x.org/a?b=c",
    "supercalifragilisticexpialidocious antidisestablishmentarianism",
    "'s 't 're 've 'm 'll 'd standalone contractions",
    "control\u0007char and \u001b[31mred\u001b[0m text",
    "",
    "   ",
    "a " * 75,
    "a " * 76,
    "pick up the cup and put it on the plate, " * 8,
]

CLIP_SPECIAL_TEXTS = [
    "<|startoftext|>hello<|endoftext|>",
    "x!<|endoftext|>",
    "<|ENDOFTEXT|> upper",
]


def clip_tokenizer():
    """open_clip's SimpleTokenizer with CLIP's special-token names, i.e. CLIP's own tokenizer."""
    import regex as re

    tok = SimpleTokenizer()
    for old, new in [("<start_of_text>", "<|startoftext|>"), ("<end_of_text>", "<|endoftext|>")]:
        tok.encoder[new] = tok.encoder.pop(old)
        tok.cache = {k: v for k, v in tok.cache.items() if k != old}
        tok.cache[new] = new
    tok.pat = re.compile(
        r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""",
        re.IGNORECASE,
    )
    return tok


RANDOM_POOLS = [
    "abcdefghijklmnopqrstuvwxyz", "ABCDEFGHIJKLMNOPQRSTUVWXYZ", "0123456789", " \t\u00a0\u2003\u3000",
    ".,;:!?'\"()[]{}-_/\\@#$%^&*+=<>|~`", "\u00e9\u00e8\u00ea\u00eb\u00e0\u00e2\u00e4\u00f4\u00f6\u00fb\u00fc\u00e7\u00f1\u00df\u00f8\u00e5\u00e6\u0153",
    "\u00c9\u00c8\u00ca\u00cb\u00c0\u00c2\u00c4\u00d4\u00d6\u00db\u00dc\u00c7\u00d1\u00d8\u00c5\u00c6\u0152",
    "\u03b1\u03b2\u03b3\u03b4\u03b5\u03c3\u03c2\u03a3\u038a\u03a5\u03a6\u039f", "\u0430\u0431\u0432\u0433\u0434\u0416\u0429\u042f",
    "\u65e5\u672c\u8a9e\u4e2d\u6587\ud14c\uc2a4\ud2b8\u3072\u3089\u30ab\u30bf", "\U0001f916\U0001f44d\U0001f3fd\U0001f600\u2764\ufe0f\u200d\U0001f525",
    "\u2018\u2019\u201c\u201d\u02bc", "\ufb01\ufb02\uff21\uff42\uff10\uff01", "\u0301\u0308\u0327",
    "&amp;&lt;&gt;&quot;&#39;&#x41;&copy&nbsp;&notin;", "'s't're've'm'll'd", "\x07\x1b[1m\u200b\u200d\ufeff\u00ad",
]


def random_texts(n, seed=3):
    """Random mixtures of the pools above, minus those ftfy would repair as mojibake (which the
    Rust cleaning does not attempt)."""
    import html
    import random

    import ftfy

    rng = random.Random(seed)
    out = []
    while len(out) < n:
        s = "".join(rng.choice(rng.choice(RANDOM_POOLS)) for _ in range(rng.randint(0, 40)))
        no_repair = ftfy.fix_text(s, fix_encoding=False, unescape_html=False, fix_c1_controls=False,
                                  restore_byte_a0=False, replace_lossy_sequences=False,
                                  decode_inconsistent_utf8=False)
        if ftfy.fix_text(s) == no_repair and "\n" not in s:
            out.append(s)
    return out


def write_tokens():
    tok = SimpleTokenizer()
    assert tok.vocab_size == 49408
    cases = []
    for t in TEXTS:
        bpe = tok.encode(t)
        ids = open_clip.tokenize([t])[0].tolist()
        cases.append({"text": t, "bpe": bpe, "ids": ids, "too_long": len(bpe) + 2 > 77})
    ctok = clip_tokenizer()
    specials = [{"text": t, "bpe": ctok.encode(t)} for t in CLIP_SPECIAL_TEXTS]
    with open(os.path.join(OUT, "tokens.json"), "w") as f:
        json.dump({"cases": cases, "clip_specials": specials}, f, ensure_ascii=True, indent=1)
    rand = [{"text": t, "bpe": tok.encode(t)} for t in random_texts(400)]
    with open(os.path.join(OUT, "tokens_random.json"), "w") as f:
        json.dump(rand, f, ensure_ascii=True, separators=(",", ":"))
    print(f"{len(cases)} texts, {sum(c['too_long'] for c in cases)} too long")


def write_images():
    rng = np.random.default_rng(5)
    h, w = 23, 37
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 / (w - 1), yy * 255 / (h - 1), (xx + yy) * 255 / (w + h - 2)], -1)
    noise = rng.integers(-60, 61, size=(h, w, 3))
    rgb = np.clip(base + noise, 0, 255).astype(np.uint8)
    rgb[5:9, 10:20] = [255, 0, 0]  # a hard edge, for ringing
    Image.fromarray(rgb, "RGB").save(os.path.join(OUT, "image_rgb.png"))
    gray = rng.integers(0, 256, size=(37, 23)).astype(np.uint8)
    Image.fromarray(gray, "L").save(os.path.join(OUT, "image_gray.png"))
    alpha = rng.integers(0, 256, size=(h, w, 1)).astype(np.uint8)
    alpha[0, :4] = 0
    alpha[1, :4] = 255
    Image.fromarray(np.concatenate([rgb, alpha], -1), "RGBA").save(os.path.join(OUT, "image_rgba.png"))

    out = {}
    for name, sizes in [("rgb", [64, 16, 23, 30]), ("gray", [20, 48]), ("rgba", [16, 40, 23])]:
        img = Image.open(os.path.join(OUT, f"image_{name}.png"))
        for s in sizes:
            out[f"{name}_{s}"] = image_transform(s, is_train=False)(img).contiguous()
    save_file(out, os.path.join(OUT, "pixels.safetensors"))


def main():
    os.makedirs(OUT, exist_ok=True)
    write_checkpoints()
    write_tokens()
    write_images()
    total = sum(os.path.getsize(os.path.join(OUT, f)) for f in os.listdir(OUT))
    print(f"wrote {OUT} ({total / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
