"""Shims that let the official ST-WAM modules import and run on Debian bookworm's python3-torch 1.13
and on a plain PyTorch install (the GPU machine of scripts/gpu-check.sh, which may lack numpy too:
only load_safetensors needs it).

Each is installed only where the real package is missing, and none changes the arithmetic of the code
it stands in for: a plain-math F.scaled_dot_product_attention (what PyTorch documents as equivalent),
an einops.rearrange/repeat subset (reshape/permute/expand), a minimal safetensors reader/writer, a
pass-through tqdm, and import stubs for transformers, imageio and PIL (their users are not called).
Shared by the generators in tests/tools/ and by scripts/bench-official.py.
"""

import json
import math
import os
import re
import struct
import sys
import types
from pathlib import Path

try:
    import torch
    import torch.nn.functional as F
except ImportError:
    if sys.executable != "/usr/bin/python3" and os.path.exists("/usr/bin/python3"):
        os.execv("/usr/bin/python3", ["/usr/bin/python3"] + sys.argv)
    raise

SHIMS = []


def _sdpa_math(query, key, value, attn_mask=None, dropout_p=0.0, is_causal=False, scale=None):
    """torch >= 2.0 scaled_dot_product_attention, math path (what PyTorch documents as equivalent)."""
    scale_factor = 1.0 / math.sqrt(query.size(-1)) if scale is None else scale
    scores = torch.matmul(query, key.transpose(-2, -1)) * scale_factor
    if is_causal:
        causal = torch.ones(query.size(-2), key.size(-2), dtype=torch.bool, device=query.device).tril()
        scores = scores.masked_fill(~causal, float("-inf"))
    if attn_mask is not None:
        if attn_mask.dtype == torch.bool:
            scores = scores.masked_fill(~attn_mask, float("-inf"))
        else:
            scores = scores + attn_mask
    weights = torch.softmax(scores, dim=-1)
    if dropout_p > 0.0:
        weights = torch.dropout(weights, dropout_p, train=True)
    return torch.matmul(weights, value)


def _einops_parse(side):
    groups, cur, depth = [], None, 0
    for tok in re.findall(r"\(|\)|[A-Za-z_][A-Za-z0-9_]*|\d+", side):
        if tok == "(":
            cur, depth = [], 1
        elif tok == ")":
            groups.append(cur)
            cur, depth = None, 0
        elif depth:
            cur.append(tok)
        else:
            groups.append([tok])
    return groups


def _einops(tensor, pattern, allow_new, /, **sizes):
    left, right = (s.strip() for s in pattern.split("->"))
    lg, rg = _einops_parse(left), _einops_parse(right)
    if len(lg) != tensor.dim():
        raise ValueError(f"einops shim: pattern {pattern!r} does not match shape {tuple(tensor.shape)}")
    known = dict(sizes)
    elem = []  # left elementary axes (names), '1' axes dropped
    shape = []
    for group, dim in zip(lg, tensor.shape):
        names = [n for n in group if n != "1"]
        unknown = [n for n in names if n not in known]
        prod = 1
        for n in names:
            if n in known:
                prod *= known[n]
        if len(unknown) > 1:
            raise ValueError(f"einops shim: cannot infer {unknown} in {pattern!r}")
        if unknown:
            known[unknown[0]] = dim // prod
        for n in names:
            elem.append(n)
            shape.append(known[n])
    x = tensor.reshape(shape) if shape else tensor.reshape(())
    right_elem = [n for g in rg for n in g if n != "1"]
    new = [n for n in right_elem if n not in elem]
    if new and not allow_new:
        raise ValueError(f"einops shim: new axes {new} in rearrange {pattern!r}")
    for _ in new:
        x = x.unsqueeze(-1)
    order = elem + new
    x = x.permute([order.index(n) for n in right_elem]) if right_elem else x
    if new:
        target = [known[n] if n in new else x.shape[i] for i, n in enumerate(right_elem)]
        x = x.expand(target)
    out_shape = []
    for g in rg:
        prod = 1
        for n in g:
            prod *= 1 if n == "1" else known[n]
        out_shape.append(prod)
    return x.reshape(out_shape)


def _safetensors_header(tensors, metadata=None):
    dtypes = {torch.float32: "F32", torch.float64: "F64", torch.int64: "I64", torch.int32: "I32",
              torch.bool: "BOOL", torch.float16: "F16", torch.uint8: "U8"}
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        t = tensors[name].detach().to("cpu").contiguous()
        data = t.numpy().tobytes() if t.dtype != torch.bool else t.to(torch.uint8).numpy().tobytes()
        header[name] = {"dtype": dtypes[t.dtype], "shape": list(t.shape), "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    raw = json.dumps(header, separators=(",", ":")).encode("utf-8")
    raw += b" " * ((8 - len(raw) % 8) % 8)
    return raw, blobs


def save_safetensors(tensors, path, metadata=None):
    raw, blobs = _safetensors_header(tensors, metadata)
    tmp = str(path) + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(raw)))
        f.write(raw)
        for b in blobs:
            f.write(b)
    os.replace(tmp, path)


def load_safetensors(path):
    import numpy as np  # Here only: a plain torch install (the GPU machine's) may lack numpy.
    np_types = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "I32": np.int32, "BOOL": np.bool_,
                "F16": np.float16, "U8": np.uint8}
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    meta = header.pop("__metadata__", {})
    out = {}
    for name, info in header.items():
        a, b = info["data_offsets"]
        arr = np.frombuffer(data[a:b], dtype=np_types[info["dtype"]]).reshape(info["shape"])
        out[name] = torch.from_numpy(arr.copy())
    return out, meta


def install_shims():
    if not hasattr(F, "scaled_dot_product_attention"):
        F.scaled_dot_product_attention = _sdpa_math
        SHIMS.append("torch.nn.functional.scaled_dot_product_attention (math fallback; torch %s)" % torch.__version__)
    try:
        import einops  # noqa: F401
    except ImportError:
        mod = types.ModuleType("einops")
        def rearrange(tensor, pattern, /, **axes):
            return _einops(tensor, pattern, False, **axes)

        def repeat(tensor, pattern, /, **axes):
            return _einops(tensor, pattern, True, **axes)

        mod.rearrange, mod.repeat = rearrange, repeat
        sys.modules["einops"] = mod
        SHIMS.append("einops (rearrange/repeat reshape-permute shim)")
    try:
        import safetensors  # noqa: F401
    except ImportError:
        mod = types.ModuleType("safetensors")
        sub = types.ModuleType("safetensors.torch")

        def safe_open(*a, **k):
            raise NotImplementedError("safetensors shim: safe_open is not available (not used by this benchmark)")

        mod.safe_open = safe_open
        sub.load_file = lambda path, device="cpu": load_safetensors(path)[0]
        sub.save_file = lambda tensors, path, metadata=None: save_safetensors(tensors, path, metadata)
        mod.torch = sub
        sys.modules["safetensors"] = mod
        sys.modules["safetensors.torch"] = sub
        SHIMS.append("safetensors (minimal load_file/save_file; safe_open unused)")
    try:
        import transformers  # noqa: F401
    except ImportError:
        mod = types.ModuleType("transformers")

        class _Unavailable:
            @classmethod
            def from_pretrained(cls, *a, **k):
                raise NotImplementedError("transformers shim: not available (text tokenizer / VLM unused here)")

        mod.AutoTokenizer = mod.AutoModel = mod.AutoProcessor = _Unavailable
        sys.modules["transformers"] = mod
        SHIMS.append("transformers (import stub: AutoTokenizer, unused)")
    try:
        import tqdm  # noqa: F401
    except ImportError:
        mod = types.ModuleType("tqdm")
        mod.tqdm = lambda iterable=None, *a, **k: iterable
        sys.modules["tqdm"] = mod
        SHIMS.append("tqdm (progress bars off: returns the iterable)")
    try:
        import PIL  # noqa: F401
    except ImportError:
        mod, sub = types.ModuleType("PIL"), types.ModuleType("PIL.Image")

        class _NoImage:
            def __init__(self, *a, **k):
                raise NotImplementedError("PIL shim: images are not available (CAIR's processor needs the real PIL)")

        sub.Image = _NoImage
        sub.fromarray = _NoImage
        mod.Image = sub
        sys.modules["PIL"], sys.modules["PIL.Image"] = mod, sub
        SHIMS.append("PIL (import stub: the official VLM image path, unused without CAIR)")
    try:
        import imageio  # noqa: F401
    except ImportError:
        mod = types.ModuleType("imageio")

        def _no_video(*a, **k):
            raise NotImplementedError("imageio shim: video writing is not available (unused here)")

        mod.get_writer = mod.mimwrite = mod.mimsave = _no_video
        sys.modules["imageio"] = mod
        SHIMS.append("imageio (import stub: fastwam.utils.save_mp4, unused)")


def import_official(official_dir):
    """Imports the official modules the generators use, after installing the shims."""
    src = Path(official_dir) / "src"
    if not (src / "fastwam" / "models" / "wan22" / "fastwam_vae_dino_mot.py").is_file():
        sys.exit(f"--official_dir={official_dir}: no src/fastwam/models/wan22/fastwam_vae_dino_mot.py")
    sys.path.insert(0, str(src))
    install_shims()
    import logging
    from fastwam.models.wan22 import wan_video_vae
    from fastwam.models.wan22.action_dit import ActionDiT
    from fastwam.models.wan22.dino_encoder import DinoVideoEncoder, _DinoViT, _build_rope_embeddings
    from fastwam.models.wan22.dino_video_dit import DinoVideoDiT
    from fastwam.models.wan22.fastwam_vae_dino_mot import FastWAMVAEDinoMoT
    from fastwam.models.wan22.mot import MoT
    from fastwam.models.wan22.schedulers.scheduler_continuous import WanContinuousFlowMatchScheduler
    from fastwam.models.wan22.semantic_history import QwenDINOHistoryActionAdapter
    from fastwam.models.wan22.wan_video_dit import WanVideoDiT
    from fastwam.models.wan22.wan_video_text_encoder import WanTextEncoder
    for name in list(logging.root.manager.loggerDict):
        if name.startswith("fastwam"):
            logging.getLogger(name).setLevel(logging.WARNING)
    return types.SimpleNamespace(
        wan_video_vae=wan_video_vae, patchify=wan_video_vae.patchify, ActionDiT=ActionDiT,
        DinoVideoEncoder=DinoVideoEncoder, DinoViT=_DinoViT, dino_rope=_build_rope_embeddings,
        DinoVideoDiT=DinoVideoDiT, FastWAMVAEDinoMoT=FastWAMVAEDinoMoT, MoT=MoT,
        Scheduler=WanContinuousFlowMatchScheduler, QwenAdapter=QwenDINOHistoryActionAdapter,
        WanVideoDiT=WanVideoDiT, WanTextEncoder=WanTextEncoder)
