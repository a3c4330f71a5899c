#!/usr/bin/env python3
"""Writes a Qwen3-VL parity set at other sizes and seeds, by running Hugging Face transformers' own code.

The folder has the files, tensor names and metadata of the public set
(../shared/fixtures/parity/qwen3_vl, README.md there), so the ParityQwen3Vl tests run on it unchanged:

  /usr/bin/python3 tests/tools/gen_qwen3_vl_fixtures.py --transformers_src=/tmp/hf-transformers --out=/tmp/parity-b
  STWAM_PARITY_DIR=/tmp/parity-b build/ci/tests/stwam_model_tests --gtest_filter='ParityQwen3Vl*'

--transformers_src is a checkout of github.com/huggingface/transformers (or its src/ folder), e.g.
`git --git-dir=<mirror> archive <commit> src/transformers | tar -x -C /tmp/hf-transformers`; nothing of it
is copied here. It is imported from source under Debian's python3-torch 1.13 with the shims below (import
stubs for packages Debian lacks, and torch >= 2 names the package touches at import time); none is on a path
that computes a fixture value, and the generator re-derives the attention it captured in float64 to show it.
`--check=<public qwen3_vl dir>` instead runs the public set's weights and inputs through the same code and
reports the largest difference per stored tensor (0 when the two transformers trees agree).

Sizes differ from the public set in every dimension: text hidden 96, 4 layers, 6 heads / 2 KV heads (3 per
group), head_dim 24 (q width 144 != hidden), SwiGLU 160, eps 1e-5, rope_theta 1e6, mrope_section [6, 3, 3];
vision depth 4, hidden 72, 3 heads (head_dim 24), MLP 112, an 8x8 position table, deepstack [0, 2, 3];
vocab 300; batch 3 in both scenarios, other image sizes and grids (one resized by the max_pixels clamp to a
single merged row, one enlarged by min_pixels, two images side by side, text before an image), other
processor bounds.
"""

import argparse
import copy
import hashlib
import importlib
import importlib.abc
import importlib.machinery
import importlib.metadata
import json
import math
import sys
import types
import unicodedata
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import official_shims  # noqa: E402  (re-executes under /usr/bin/python3 when torch is missing)

import numpy as np  # noqa: E402
import torch  # noqa: E402

SHIMS = []

# ---------------------------------------------------------------------------------------------------------
# Shims. Each is installed only where the name is missing.

# Versions reported for the stubbed packages (transformers' minimums) and for torch, whose real 1.13 would make
# transformers disable its torch code paths altogether.
FAKE_VERSIONS = {"torch": "2.4.0", "huggingface-hub": "1.3.0", "huggingface_hub": "1.3.0", "safetensors": "0.4.3",
                 "tokenizers": "0.22.0", "httpx": "0.27.0", "typer": "0.12.0"}


class _StubModule(types.ModuleType):
    """A module whose every attribute exists: CONSTANTS are strings, Classes are Exception subclasses (so they
    can be raised, caught and subclassed), other names are callable stubs. Used only for the hub, tokenizer and
    serialisation packages transformers imports at start-up; the generator never calls into them."""

    def __getattr__(self, attr):
        if attr.startswith("__"):
            raise AttributeError(attr)
        if attr.isupper():
            val = "/nonexistent/stub/" + attr
        elif attr[:1].isupper():
            val = type(attr, (Exception,), {"__module__": self.__name__})
        else:
            val = _StubModule(self.__name__ + "." + attr)
        setattr(self, attr, val)
        return val

    def __call__(self, *args, **kwargs):
        # Decorators pass the function through; anything else does nothing.
        return args[0] if len(args) == 1 and not kwargs and callable(args[0]) else None


class _StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def __init__(self, names):
        self.names = names

    def find_spec(self, name, path, target=None):
        if any(name == n or name.startswith(n + ".") for n in self.names):
            return importlib.machinery.ModuleSpec(name, self, is_package=True)
        return None

    def create_module(self, spec):
        m = _StubModule(spec.name)
        m.__version__ = FAKE_VERSIONS.get(spec.name, "0")
        m.__path__ = []
        return m

    def exec_module(self, module):
        pass


def _missing(name):
    try:
        importlib.import_module(name)
        return False
    except ImportError:
        return True


def _passthrough_decorator(fn=None, *args, **kwargs):
    return fn if callable(fn) else (lambda f: f)


def install_shims():
    stubs = [n for n in ("huggingface_hub", "safetensors", "tokenizers", "httpx", "typer", "torch.distributed.tensor")
             if _missing(n)]
    if stubs:
        sys.meta_path.insert(0, _StubFinder(stubs))
        SHIMS.append("stub modules: " + ", ".join(stubs))
    versions = {k: v for k, v in FAKE_VERSIONS.items() if k == "torch" or k.replace("-", "_") in stubs}
    real_version = importlib.metadata.version

    def version(name):
        return versions[name] if name in versions else real_version(name)

    importlib.metadata.version = version
    SHIMS.append("importlib.metadata versions: " + json.dumps(versions, sort_keys=True))

    import torch.utils._pytree as pytree
    if not hasattr(pytree, "register_pytree_node"):
        pytree.register_pytree_node = lambda cls, flatten, unflatten, **kw: pytree._register_pytree_node(
            cls, flatten, unflatten)
        SHIMS.append("torch.utils._pytree.register_pytree_node")
    # dtypes transformers names in lookup tables; the generator uses float32/float64/int64 only.
    for name in ("float8_e4m3fn", "float8_e5m2", "float8_e4m3fnuz", "float8_e5m2fnuz", "float8_e8m0fnu", "uint16",
                 "uint32", "uint64", "float4_e2m1fn_x2"):
        if not hasattr(torch, name):
            setattr(torch, name, type("dtype_sentinel_" + name, (), {})())
            SHIMS.append("torch.%s sentinel" % name)
    try:
        torch.no_grad(lambda: None)
    except TypeError:
        base = torch.no_grad

        class no_grad(base):  # noqa: N801  (torch >= 2.1 accepts a bare @torch.no_grad)
            def __new__(cls, func=None):
                self = super().__new__(cls)
                if func is not None:
                    base.__init__(self)
                    return self(func)
                return self

            def __init__(self, func=None):
                super().__init__()

        torch.no_grad = no_grad
        SHIMS.append("bare @torch.no_grad")
    if not hasattr(torch, "compiler"):
        c = types.ModuleType("torch.compiler")
        c.disable = c.allow_in_graph = _passthrough_decorator
        c.is_compiling = c.is_dynamo_compiling = lambda: False
        torch.compiler = c
        sys.modules["torch.compiler"] = c
        SHIMS.append("torch.compiler (disable/allow_in_graph pass through, is_compiling False)")
    import inspect
    wrapped = []
    for name in ("uniform_", "normal_", "trunc_normal_", "xavier_uniform_", "xavier_normal_", "kaiming_uniform_",
                 "kaiming_normal_", "orthogonal_", "sparse_"):
        fn = getattr(torch.nn.init, name, None)
        if fn is not None and "generator" not in inspect.signature(fn).parameters:
            def accepting(*a, _fn=fn, generator=None, **k):
                # The generator's initial weights are all replaced by draw_weights; only the signature matters.
                return _fn(*a, **k)
            setattr(torch.nn.init, name, accepting)
            wrapped.append(name)
    if wrapped:
        SHIMS.append("torch.nn.init.{%s} accept generator= (initial weights are replaced)" % ",".join(wrapped))
    if not hasattr(torch, "_check_with"):
        def check_with(error_type, cond, message):
            if not bool(cond):
                raise error_type(message())

        torch._check_with = check_with
        torch._check_tensor_all_with = lambda error_type, cond, message: check_with(error_type, cond.all(), message)
        SHIMS.append("torch._check_with, torch._check_tensor_all_with")
    try:
        torch.is_autocast_enabled("cpu")
    except TypeError:
        any_device = torch.is_autocast_enabled

        def is_autocast_enabled(device_type=None):
            return torch.is_autocast_cpu_enabled() if device_type == "cpu" else any_device()

        torch.is_autocast_enabled = is_autocast_enabled
        SHIMS.append("torch.is_autocast_enabled(device_type)")
    if not hasattr(torch, "get_default_device"):
        torch.get_default_device = lambda: torch.device("cpu")
        SHIMS.append("torch.get_default_device (cpu)")


def import_transformers(src):
    src = Path(src)
    if (src / "src" / "transformers").is_dir():
        src = src / "src"
    modeling = src / "transformers" / "models" / "qwen3_vl" / "modeling_qwen3_vl.py"
    if not modeling.is_file():
        sys.exit(f"--transformers_src={src}: no transformers/models/qwen3_vl/modeling_qwen3_vl.py")
    sys.path.insert(0, str(src))
    install_shims()
    import transformers
    from transformers.models.qwen2_vl import image_processing_qwen2_vl
    from transformers.models.qwen3_vl import configuration_qwen3_vl, modeling_qwen3_vl
    transformers.logging.set_verbosity_error()
    return types.SimpleNamespace(root=src / "transformers", version=transformers.__version__,
                                 modeling=modeling_qwen3_vl, configuration=configuration_qwen3_vl,
                                 image_processing=image_processing_qwen2_vl)


def source_blobs(root):
    """Git blob ids of the files whose arithmetic the fixtures record (an archive extract has no commit)."""
    files = ["activations.py", "image_transforms.py", "masking_utils.py", "modeling_rope_utils.py",
             "models/qwen2_vl/image_processing_qwen2_vl.py", "models/qwen3_vl/configuration_qwen3_vl.py",
             "models/qwen3_vl/modeling_qwen3_vl.py"]
    blobs = {}
    for f in files:
        data = (root / f).read_bytes()
        blobs[f] = hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()
    return blobs


# ---------------------------------------------------------------------------------------------------------
# The project's byte-level test tokenizer (model/encoders/bpe_tokenizer.cc, ByteLevelTestTokenizerJson): GPT-2
# byte symbols 0-255, six specials, ten merges. The tests compare BuildInputs' ids with the ones written here.

SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>"]
MERGES = [("Ġ", "t"), ("h", "e"), ("Ġt", "he"), ("i", "n"), ("Ġ", "a"), ("e", "r"), ("o", "n"), ("Ġ", "s"),
          ("r", "e"), ("Ġ", "p")]
QWEN_PATTERN = (r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|"
                r"\s*[\r\n]+|\s+(?!\S)|\s+")
TOKEN_IDS = {"pad": 256, "im_start": 257, "im_end": 258, "vision_start": 259, "vision_end": 260, "image_pad": 261,
             "video_pad": 272}


def byte_symbols():
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    table = dict(zip(bs, cs))
    return [chr(table[b]) for b in range(256)]


class ByteLevelBpe:
    def __init__(self):
        import regex
        self.pattern = regex.compile(QWEN_PATTERN)
        self.symbols = byte_symbols()
        self.vocab = {s: i for i, s in enumerate(self.symbols)}
        self.specials = {s: 256 + i for i, s in enumerate(SPECIALS)}
        self.ranks = {}
        for rank, (a, b) in enumerate(MERGES):
            self.vocab[a + b] = 256 + len(SPECIALS) + rank
            self.ranks[(a, b)] = rank

    def _bpe(self, word):
        parts = list(word)
        while len(parts) > 1:
            pairs = [(self.ranks.get((parts[i], parts[i + 1]), 1 << 30), i) for i in range(len(parts) - 1)]
            rank, i = min(pairs)
            if rank == 1 << 30:
                break
            parts[i:i + 2] = [parts[i] + parts[i + 1]]
        return [self.vocab[p] for p in parts]

    def encode(self, text):
        ids, rest = [], text
        while rest:
            hits = [(rest.find(s), s) for s in SPECIALS if s in rest]
            at, special = min(hits) if hits else (len(rest), None)
            chunk = unicodedata.normalize("NFC", rest[:at])
            for piece in self.pattern.findall(chunk):
                ids += self._bpe("".join(self.symbols[b] for b in piece.encode("utf-8")))
            if special is None:
                break
            ids.append(self.specials[special])
            rest = rest[at + len(special):]
        return ids


IMAGE = "<|vision_start|><|image_pad|><|vision_end|>"


def chat_text(parts):
    """Qwen3-VL chat template, one user turn, add_generation_prompt, no system turn; parts are str or an image."""
    content = "".join(IMAGE if not isinstance(p, str) else p for p in parts)
    return "<|im_start|>user\n" + content + "<|im_end|>\n<|im_start|>assistant\n"


def expand_image_pads(text, grids, merge):
    """What Qwen3VLProcessor does: each <|image_pad|> becomes t*h*w/merge^2 of them, images in order."""
    out, rest = "", text
    for t, h, w in grids:
        at = rest.index("<|image_pad|>")
        out += rest[:at] + "<|image_pad|>" * (t * h * w // (merge * merge))
        rest = rest[at + len("<|image_pad|>"):]
    return out + rest


# ---------------------------------------------------------------------------------------------------------
# Configuration and weights.

def hub_config(args):
    """config.json as on the hub (transformers 4.57 layout: rope_theta + rope_scaling inside text_config)."""
    mrope = [int(x) for x in args.mrope_section.split(",")]
    return {
        "architectures": ["Qwen3VLForConditionalGeneration"],
        "image_token_id": TOKEN_IDS["image_pad"],
        "model_type": "qwen3_vl",
        "text_config": {
            "attention_bias": False, "attention_dropout": 0.0, "bos_token_id": 256, "eos_token_id": 258,
            "head_dim": args.head_dim, "hidden_act": "silu", "hidden_size": args.hidden, "initializer_range": 0.02,
            "intermediate_size": args.ffn, "max_position_embeddings": 4096, "model_type": "qwen3_vl_text",
            "num_attention_heads": args.heads, "num_hidden_layers": args.layers, "num_key_value_heads": args.kv_heads,
            "rms_norm_eps": args.eps,
            "rope_scaling": {"mrope_interleaved": True, "mrope_section": mrope, "rope_type": "default"},
            "rope_theta": args.rope_theta, "tie_word_embeddings": True, "use_cache": True, "vocab_size": args.vocab,
        },
        "tie_word_embeddings": True,
        "video_token_id": TOKEN_IDS["video_pad"],
        "vision_config": {
            "deepstack_visual_indexes": [int(x) for x in args.deepstack.split(",")], "depth": args.vision_depth,
            "hidden_act": "gelu_pytorch_tanh", "hidden_size": args.vision_hidden, "in_channels": 3,
            "initializer_range": 0.02, "intermediate_size": args.vision_ffn, "model_type": "qwen3_vl",
            "num_heads": args.vision_heads, "num_position_embeddings": args.position_table ** 2,
            "out_hidden_size": args.hidden, "patch_size": args.patch_size, "spatial_merge_size": 2, "temporal_patch_size": 2,
        },
        "vision_end_token_id": TOKEN_IDS["vision_end"],
        "vision_start_token_id": TOKEN_IDS["vision_start"],
    }


# The real Qwen3-VL-4B-Instruct preprocessor_config.json (patch_size follows --patch_size).
PREPROCESSOR = {"image_mean": [0.5, 0.5, 0.5], "image_processor_type": "Qwen2VLImageProcessorFast",
                "image_std": [0.5, 0.5, 0.5], "merge_size": 2, "patch_size": 16, "processor_class": "Qwen3VLProcessor",
                "size": {"longest_edge": 16777216, "shortest_edge": 65536}, "temporal_patch_size": 2}


def build_model(hf, config_json):
    config = hf.configuration.Qwen3VLConfig(**copy.deepcopy(config_json))
    # torch 1.13 has no scaled_dot_product_attention; eager is also the path the public set records.
    config._attn_implementation = "eager"
    config.text_config._attn_implementation = "eager"
    config.vision_config._attn_implementation = "eager"
    rope = config.text_config.rope_parameters
    want = config_json["text_config"]
    assert rope["rope_theta"] == want["rope_theta"], rope
    assert list(rope["mrope_section"]) == want["rope_scaling"]["mrope_section"], rope
    model = hf.modeling.Qwen3VLForConditionalGeneration(config)
    model.eval()
    return model


def draw_weights(model, seed):
    """Every parameter anew from N(0,1) in float64 (one generator, keys in sorted order): matrices and the Conv3d
    scaled by 1/sqrt(fan_in), biases x0.1, norm scales 1 + 0.2 N, token embeddings N(0,1), the position table
    0.5 N. Unit-scale norms and biases would let a port that drops one pass."""
    gen = torch.Generator().manual_seed(seed)
    state = {k: v for k, v in model.state_dict().items() if k != "lm_head.weight"}
    out = {}
    for name in sorted(state):
        t = state[name]
        z = torch.randn(t.shape, generator=gen, dtype=torch.float64)
        leaf = name.split(".")[-2] if name.count(".") else name
        if name.endswith("embed_tokens.weight"):
            w = z
        elif name.endswith("pos_embed.weight"):
            w = 0.5 * z
        elif name.endswith(".bias"):
            w = 0.1 * z
        elif "norm" in leaf and name.endswith(".weight"):
            w = 1.0 + 0.2 * z
        else:
            fan_in = int(np.prod(t.shape[1:]))
            w = z / math.sqrt(fan_in)
        out[name] = w.to(torch.float32)
    missing, unexpected = model.load_state_dict(out, strict=False)
    assert not unexpected and set(missing) <= {"lm_head.weight"}, (missing, unexpected)
    model.tie_weights()
    assert model.lm_head.weight.data_ptr() == model.model.language_model.embed_tokens.weight.data_ptr()
    return out


def save_weights(folder, weights):
    shards = {"model-00001-of-00002.safetensors": {k: v for k, v in weights.items() if k.startswith("model.visual.")},
              "model-00002-of-00002.safetensors": {k: v for k, v in weights.items()
                                                   if not k.startswith("model.visual.")}}
    weight_map = {}
    for fname, tensors in shards.items():
        official_shims.save_safetensors(tensors, folder / fname, {"format": "pt"})
        weight_map.update({k: fname for k in tensors})
    total = sum(t.numel() * t.element_size() for t in weights.values())
    index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
    (folder / "model.safetensors.index.json").write_text(json.dumps(index, indent=2) + "\n")


def load_weights(folder):
    index = json.loads((folder / "model.safetensors.index.json").read_text())
    out = {}
    for fname in sorted(set(index["weight_map"].values())):
        out.update(official_shims.load_safetensors(folder / fname)[0])
    return out


# ---------------------------------------------------------------------------------------------------------
# Images.

def make_image(h, w, gen):
    """uint8 RGB: smooth colour ramps and blobs plus pixel noise, so resampling has both edges and texture."""
    y = torch.linspace(0, 1, h, dtype=torch.float64)[:, None]
    x = torch.linspace(0, 1, w, dtype=torch.float64)[None, :]
    chans = []
    for _ in range(3):
        a = torch.rand(6, generator=gen, dtype=torch.float64)
        c = 128 + 70 * torch.sin(2 * math.pi * (a[0] * 2 * x + a[1] * 2 * y + a[2]))
        c = c + 40 * torch.exp(-((x - a[3]) ** 2 + (y - a[4]) ** 2) / (0.02 + 0.1 * a[5]))
        chans.append(c)
    img = torch.stack(chans, -1) + 25 * torch.randn(h, w, 3, generator=gen, dtype=torch.float64)
    return img.round().clamp(0, 255).to(torch.uint8)


def processor(hf, min_pixels, max_pixels):
    kw = {k: v for k, v in PREPROCESSOR.items() if k not in ("image_processor_type", "processor_class", "size")}
    assert kw["merge_size"] == 2 and kw["temporal_patch_size"] == 2
    return hf.image_processing.Qwen2VLImageProcessor(size={"shortest_edge": min_pixels, "longest_edge": max_pixels},
                                                     **kw)


def process(proc, images):
    out = proc(images=[im.numpy() for im in images], return_tensors="pt")
    return out["pixel_values"].to(torch.float32), out["image_grid_thw"].to(torch.int64)


# ---------------------------------------------------------------------------------------------------------
# One forward pass, recorded.

class Recorder:
    """Hooks on the transformers modules; the values are the modules' own outputs."""

    def __init__(self, hf, model):
        self.hf, self.model, self.handles, self.rec = hf, model, [], {}
        visual, lm = model.model.visual, model.model.language_model
        self._hook(visual.patch_embed, "patch_embeds")
        for i, blk in enumerate(visual.blocks):
            self._hook(blk, "block.%d" % i)
        for j, m in enumerate(visual.deepstack_merger_list):
            self._hook(m, "deepstack.%d" % j)
        self._hook(visual.merger, "merger")
        for i, layer in enumerate(lm.layers):
            self._hook(layer, "layer.%d" % i)
        self.handles.append(lm.layers[0].register_forward_pre_hook(
            lambda m, args: self.rec.__setitem__("inputs_embeds", args[0].detach().clone())))
        self._hook(lm.rotary_emb, "rope")
        self.handles.append(lm.norm.register_forward_hook(
            lambda m, args, out: self.rec.update(prenorm=args[0].detach().clone(), postnorm=out.detach().clone())))
        for name in ("fast_pos_embed_interpolate", "rot_pos_emb"):
            orig = getattr(visual, name)

            def wrapped(*a, _orig=orig, _name=name, **k):
                out = _orig(*a, **k)
                self.rec[_name] = out.detach().clone()
                return out

            setattr(visual, name, wrapped)
        # The eager attention the modules call, counted, its masks kept, and re-derived in float64.
        self.attention = []
        orig_attention = hf.modeling.eager_attention_forward

        def attention(module, query, key, value, attention_mask, scaling, dropout=0.0, **kwargs):
            out, weights = orig_attention(module, query, key, value, attention_mask, scaling, dropout, **kwargs)
            groups = module.num_key_value_groups
            k64 = key.double().repeat_interleave(groups, 1)
            v64 = value.double().repeat_interleave(groups, 1)
            s = query.double() @ k64.transpose(2, 3) * scaling
            if attention_mask is not None:
                s = s + attention_mask.double()
            ref = (s.softmax(-1) @ v64).transpose(1, 2)
            self.attention.append({"text": isinstance(module, hf.modeling.Qwen3VLTextAttention),
                                   "mask": None if attention_mask is None else attention_mask.detach().clone(),
                                   "diff": (out.double() - ref).abs().max().item()})
            return out, weights

        hf.modeling.eager_attention_forward = attention
        self._orig_attention = orig_attention
        self._visual, self._orig_methods = visual, ("fast_pos_embed_interpolate", "rot_pos_emb")

    def _hook(self, module, key):
        def hook(m, args, out):
            self.rec[key] = tuple(o.detach().clone() for o in out) if isinstance(out, tuple) else out.detach().clone()
        self.handles.append(module.register_forward_hook(hook))

    def close(self):
        for h in self.handles:
            h.remove()
        for name in self._orig_methods:
            delattr(self._visual, name)
        self.hf.modeling.eager_attention_forward = self._orig_attention


def run_scenario(hf, model, input_ids, attention_mask, pixel_values, grid):
    """The reference forward pass and every intermediate the tests compare, plus the generator's checks."""
    cfg = model.config
    merge = cfg.vision_config.spatial_merge_size
    rec = Recorder(hf, model)
    with torch.no_grad():
        out = model(input_ids=input_ids, attention_mask=attention_mask, pixel_values=pixel_values,
                    image_grid_thw=grid, output_hidden_states=True, return_dict=True)
        position_ids, rope_deltas = model.model.get_rope_index(input_ids, grid, None, attention_mask=attention_mask)
    rec.close()
    r = rec.rec
    n_layers = cfg.text_config.num_hidden_layers
    n_ds = len(cfg.vision_config.deepstack_visual_indexes)
    sizes = (grid.prod(-1) // (merge * merge)).tolist()
    t = {
        "attention_mask": attention_mask, "image_grid_thw": grid, "input_ids": input_ids,
        "mm_token_type_ids": (input_ids == cfg.image_token_id).to(torch.int64),
        "pixel_values": pixel_values, "position_ids": position_ids, "rope_deltas": rope_deltas,
        "last_hidden_state": r["postnorm"],
        "text.inputs_embeds": r["inputs_embeds"],
        "text.layer_outputs": torch.stack([r["layer.%d" % i] for i in range(n_layers)]),
        "text.prenorm": r["prenorm"], "text.rope_cos": r["rope"][0], "text.rope_sin": r["rope"][1],
        "vision.block_outputs": torch.stack([r["block.%d" % i] for i in range(cfg.vision_config.depth)]),
        "vision.deepstack": torch.stack([r["deepstack.%d" % j] for j in range(n_ds)]),
        "vision.patch_embeds": r["patch_embeds"], "vision.pos_embeds": r["fast_pos_embed_interpolate"],
        "vision.rotary_angles": r["rot_pos_emb"],
    }
    for i, e in enumerate(r["merger"].split(sizes)):
        t["vision.image_embeds.%d" % i] = e
    # The recorded masks against causal AND key-not-padding, finfo(float32).min where not allowed.
    L = input_ids.shape[1]
    allowed = torch.ones(L, L, dtype=torch.bool).tril()[None] & attention_mask.bool()[:, None, :]
    want = torch.zeros(allowed.shape).masked_fill(~allowed, torch.finfo(torch.float32).min)[:, None]
    text_calls = [a for a in rec.attention if a["text"]]
    real = attention_mask.bool()
    checks = {
        "eager_attention_calls": len(rec.attention),
        "eager_attention_vs_float64_formula_max_abs": max(a["diff"] for a in rec.attention),
        "text_masks_equal_causal_and_padding": all(torch.equal(a["mask"], want) for a in text_calls)
        and len(text_calls) == n_layers,
        "hidden_states[-1]_vs_last_hidden_state_max_abs": (out.hidden_states[-1] - r["postnorm"]).abs().max().item(),
        "norm(prenorm)_vs_last_hidden_state_max_abs":
            (model.model.language_model.norm(r["prenorm"]) - r["postnorm"]).abs().max().item(),
        "prenorm_vs_last_layer_output_max_abs": (r["prenorm"] - r["layer.%d" % (n_layers - 1)]).abs().max().item(),
        "inputs_embeds_image_rows_vs_merger_max_abs":
            (r["inputs_embeds"][input_ids == cfg.image_token_id] - r["merger"]).abs().max().item(),
    }
    # float64: the same weights and inputs (the vision rotary stays float32 inside HF's apply_rotary_pos_emb_vision).
    m64 = copy.deepcopy(model).double()
    with torch.no_grad():
        out64 = m64(input_ids=input_ids, attention_mask=attention_mask, pixel_values=pixel_values.double(),
                    image_grid_thw=grid, return_dict=True, output_hidden_states=True)
    t["last_hidden_state_f64"] = out64.hidden_states[-1]
    checks["f32_vs_f64_last_hidden_state_real_tokens_max_abs"] = \
        (r["postnorm"].double() - out64.hidden_states[-1])[real].abs().max().item()
    return t, checks


# ---------------------------------------------------------------------------------------------------------
# Scenarios.

def pad_batch(rows, pad):
    L = max(len(r) for r in rows)
    ids = torch.full((len(rows), L), pad, dtype=torch.int64)
    mask = torch.zeros((len(rows), L), dtype=torch.int64)
    for i, r in enumerate(rows):
        ids[i, :len(r)] = torch.tensor(r)
        mask[i, :len(r)] = 1
    return ids, mask


def scenario_inputs(hf, tok, proc, turns):
    """turns: per sample a list of str / uint8 HWC image. Returns tensors, texts and the images in order."""
    images = [p for turn in turns for p in turn if not isinstance(p, str)]
    pixel_values, grid = process(proc, images)
    texts = [chat_text(turn) for turn in turns]
    rows, next_grid = [], 0
    for turn, text in zip(turns, texts):
        n = sum(1 for p in turn if not isinstance(p, str))
        rows.append(tok.encode(expand_image_pads(text, grid[next_grid:next_grid + n].tolist(), 2)))
        next_grid += n
    ids, mask = pad_batch(rows, TOKEN_IDS["pad"])
    return ids, mask, pixel_values, grid, texts, images


def smart_resize(hf, h, w, min_pixels, max_pixels):
    factor = PREPROCESSOR["patch_size"] * PREPROCESSOR["merge_size"]
    return hf.image_processing.smart_resize(h, w, factor=factor, min_pixels=min_pixels, max_pixels=max_pixels)


def pil_vs_torch(image, size):
    """How far PIL's bicubic (the slow processor) is from torch's antialiased bicubic (the port) on one image."""
    from PIL import Image
    pil = torch.from_numpy(np.array(Image.fromarray(image.numpy()).resize((size[1], size[0]), Image.BICUBIC)))
    x = image.permute(2, 0, 1)[None].double()
    tt = torch.nn.functional.interpolate(x, size=size, mode="bicubic", align_corners=False, antialias=True)
    tt = tt.round().clamp(0, 255)[0].permute(1, 2, 0)
    d = (pil.double() - tt).abs()
    return int(d.max().item()), (d > 0).double().mean().item()


# ---------------------------------------------------------------------------------------------------------

def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--transformers_src", required=True, help="transformers checkout (or its src/)")
    p.add_argument("--transformers_commit", default="", help="recorded in the metadata (the tree's upstream commit)")
    p.add_argument("--out", help="writes <out>/qwen3_vl/")
    p.add_argument("--check", help="a qwen3_vl fixture folder to re-run through --transformers_src instead")
    p.add_argument("--seed", type=int, default=2027)
    p.add_argument("--vocab", type=int, default=300)
    p.add_argument("--hidden", type=int, default=96)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--heads", type=int, default=6)
    p.add_argument("--kv_heads", type=int, default=2)
    p.add_argument("--head_dim", type=int, default=24)
    p.add_argument("--ffn", type=int, default=160)
    p.add_argument("--eps", type=float, default=1e-5)
    p.add_argument("--rope_theta", type=float, default=1000000.0)
    p.add_argument("--mrope_section", default="6,3,3", help="t,h,w; sums to head_dim/2")
    p.add_argument("--vision_depth", type=int, default=4)
    p.add_argument("--vision_hidden", type=int, default=72)
    p.add_argument("--vision_heads", type=int, default=3)
    p.add_argument("--vision_ffn", type=int, default=112)
    p.add_argument("--patch_size", type=int, default=16, help="vision and processor patch (the released 16)")
    p.add_argument("--position_table", type=int, default=8, help="side of the square position table")
    p.add_argument("--deepstack", default="0,2,3")
    p.add_argument("--min_pixels", type=int, default=4096, help="io scenarios' processor bounds")
    p.add_argument("--max_pixels", type=int, default=16384)
    a = p.parse_args()
    if bool(a.out) == bool(a.check):
        p.error("give exactly one of --out and --check")
    return a


def describe(t):
    return {"dtype": str(t.dtype).replace("torch.", ""), "shape": list(t.shape)}


def check_mode(hf, args):
    """Re-runs a fixture folder's weights and inputs through this transformers tree; prints the max difference
    per stored tensor (real tokens only where padding is unspecified)."""
    folder = Path(args.check)
    io, meta = official_shims.load_safetensors(folder / "io.safetensors")
    config_json = json.loads((folder / "config.json").read_text())
    model = build_model(hf, config_json)
    weights = load_weights(folder)
    missing, unexpected = model.load_state_dict(weights, strict=False)
    assert not unexpected and set(missing) <= {"lm_head.weight"}, (missing, unexpected)
    model.tie_weights()
    worst = 0.0
    for name in ("single", "multi"):
        s = {k[len(name) + 1:]: v for k, v in io.items() if k.startswith(name + ".")}
        t, checks = run_scenario(hf, model, s["input_ids"], s["attention_mask"], s["pixel_values"],
                                 s["image_grid_thw"])
        real = s["attention_mask"].bool()
        for k in sorted(t):
            if k not in s:
                print(f"{name}.{k}: not in the fixture")
                continue
            a, b = t[k], s[k]
            if a.shape != b.shape:
                print(f"{name}.{k}: shape {list(a.shape)} vs {list(b.shape)}")
                worst = math.inf
                continue
            if k.startswith("text.") or k.startswith("last_hidden") or k == "position_ids":
                a, b = (a[:, real] if k == "position_ids" else a[..., real, :] if a.dim() == 4 else a[real]), \
                       (b[:, real] if k == "position_ids" else b[..., real, :] if b.dim() == 4 else b[real])
            d = (a.double() - b.double()).abs().max().item() if a.numel() else 0.0
            if k == "rope_deltas" and d:
                # Version-dependent: padded length (4.57, 5.x up to the mm_token_type_ids rewrite) or real length.
                print(f"{name}.{k}: max abs diff {d:.3g} (another definition of the length; not counted)")
                continue
            worst = max(worst, d)
            print(f"{name}.{k}: max abs diff {d:.3g}")
        print(f"{name} checks: {json.dumps(checks)}")
    print(f"largest difference {worst:.3g}")


def main():
    args = parse_args()
    hf = import_transformers(args.transformers_src)
    if args.check:
        return check_mode(hf, args)
    folder = Path(args.out) / "qwen3_vl"
    folder.mkdir(parents=True, exist_ok=True)
    PREPROCESSOR["patch_size"] = args.patch_size
    blobs, commit = source_blobs(hf.root), args.transformers_commit
    config_json = hub_config(args)
    model = build_model(hf, config_json)
    weights = draw_weights(model, args.seed)
    tok = ByteLevelBpe()
    gen = torch.Generator().manual_seed(args.seed + 1)
    proc = processor(hf, args.min_pixels, args.max_pixels)

    # single: the project's Encode contract, one image per sample, all of one size, image first.
    single_prompts = ["stack the blue block on the green one", "wipe the table",
                      "put the sponge into the sink, then open the tap"]
    single_images = [make_image(100, 150, gen) for _ in single_prompts]
    single_turns = [[im, p] for im, p in zip(single_images, single_prompts)]
    # multi: images of different sizes with text between, before and after them. 20x2000 goes through the
    # max_pixels branch and its max(factor, .) clamp (one merged row), 30x50 through min_pixels.
    sizes = [(20, 2000), (180, 120), (30, 50), (64, 64), (120, 70)]
    mi = [make_image(h, w, gen) for h, w in sizes]
    multi_turns = [[mi[0], "left view", mi[1], "right view: which cup moved?"],
                   ["look at ", mi[2], " and say what the arm holds"],
                   [mi[3], mi[4], "two views of one scene"]]

    io, checks, texts = {}, {}, {}
    for name, turns in (("single", single_turns), ("multi", multi_turns)):
        ids, mask, pv, grid, scen_texts, images = scenario_inputs(hf, tok, proc, turns)
        t, c = run_scenario(hf, model, ids, mask, pv, grid)
        if name == "single":
            t["images"] = torch.stack(images)
        else:
            for i, im in enumerate(images):
                t["images.%d" % i] = im
        io.update({f"{name}.{k}": v for k, v in t.items()})
        checks[name] = c
        texts[name] = scen_texts
        print(name, "grids", grid.tolist(), "length", ids.shape[1], json.dumps(c))

    versions = {"transformers_version": hf.version, "transformers_commit": commit, "source_blobs": json.dumps(blobs),
                "torch": torch.__version__, "numpy": np.__version__, "pillow": __import__("PIL").__version__}
    cmd = "tests/tools/gen_qwen3_vl_fixtures.py " + " ".join(a for a in sys.argv[1:] if not a.startswith("--out"))
    meta = {"description": "Qwen3-VL forward (transformers, eager, float32) on two scenarios; see README.md",
            "generator": cmd, **versions, "shims": json.dumps(SHIMS), "config": json.dumps(config_json),
            "io_processor": json.dumps({"max_pixels": args.max_pixels, "min_pixels": args.min_pixels}),
            "checks": json.dumps(checks, sort_keys=True), "token_ids": json.dumps(TOKEN_IDS, sort_keys=True),
            "single.prompts": json.dumps(single_prompts), "single.texts": json.dumps(texts["single"]),
            "multi.texts": json.dumps(texts["multi"])}
    official_shims.save_safetensors(io, folder / "io.safetensors", meta)

    # image_processor: the slow processor at the real preprocessor_config bounds, one image per call.
    real = processor(hf, PREPROCESSOR["size"]["shortest_edge"], PREPROCESSOR["size"]["longest_edge"])
    ip, diffs = {}, []
    for i, (h, w) in enumerate([(37, 300), (333, 201), (300, 300)]):
        im = make_image(h, w, gen)
        pv, grid = process(real, [im])
        rh, rw = smart_resize(hf, h, w, PREPROCESSOR["size"]["shortest_edge"], PREPROCESSOR["size"]["longest_edge"])
        n = pv.shape[0]
        ip["image.%d" % i] = im
        ip["image_grid_thw.%d" % i] = grid
        ip["resized_hw.%d" % i] = torch.tensor([rh, rw], dtype=torch.int64)
        full = pv.reshape(n, 3, 2, args.patch_size, args.patch_size)
        assert torch.equal(full[:, :, 0], full[:, :, 1])
        ip["pixel_values_t0.%d" % i] = full[:, :, 0].contiguous()
        mx, frac = pil_vs_torch(im, (rh, rw))
        diffs.append({"image": i, "size": [h, w], "resized": [rh, rw], "pil_vs_torch_antialias_max_abs_u8": mx,
                      "pixels_differing_fraction": frac})
    official_shims.save_safetensors(ip, folder / "image_processor.safetensors", {
        "description": "Qwen2VLImageProcessor (slow, PIL) at the Qwen3-VL settings; see README.md",
        "generator": cmd, **versions, "shims": json.dumps(SHIMS), "processor": json.dumps(PREPROCESSOR),
        "processor_class": "Qwen2VLImageProcessor (slow)", "pil_vs_torch_bicubic_antialias": json.dumps(diffs)})

    save_weights(folder, weights)
    (folder / "config.json").write_text(json.dumps(config_json, indent=2) + "\n")
    (folder / "preprocessor_config.json").write_text(json.dumps(PREPROCESSOR, indent=2) + "\n")
    write_readme(folder, args, config_json, io, ip, checks, versions, diffs)
    print("wrote", folder)


def write_readme(folder, args, config_json, io, ip, checks, versions, diffs):
    t, v = config_json["text_config"], config_json["vision_config"]
    lines = [
        "# Qwen3-VL parity fixtures (second set)", "",
        "Written by `tests/tools/gen_qwen3_vl_fixtures.py` (seed %d) from Hugging Face transformers %s (commit %s), "
        "imported from source under torch %s with the shims in the metadata `shims`. Layout, tensor meanings and "
        "weight draws as in ../shared/fixtures/parity/qwen3_vl/README.md; only the sizes, seeds, images and prompts "
        "differ." % (args.seed, versions["transformers_version"], versions["transformers_commit"] or "unknown",
                     versions["torch"]), "",
        "Text: vocab %d, hidden %d, %d layers, %d heads / %d KV heads, head_dim %d, SwiGLU %d, eps %g, rope_theta %g, "
        "mrope_section %s. Vision: depth %d, hidden %d, %d heads, MLP %d, %d position embeddings, deepstack %s. "
        "io processor bounds %d..%d pixels." % (
            t["vocab_size"], t["hidden_size"], t["num_hidden_layers"], t["num_attention_heads"],
            t["num_key_value_heads"], t["head_dim"], t["intermediate_size"], t["rms_norm_eps"], t["rope_theta"],
            t["rope_scaling"]["mrope_section"], v["depth"], v["hidden_size"], v["num_heads"], v["intermediate_size"],
            v["num_position_embeddings"], v["deepstack_visual_indexes"], args.min_pixels, args.max_pixels), "",
        "| file | tensor | shape | dtype |", "|---|---|---|---|"]
    for fname, tensors in (("io.safetensors", io), ("image_processor.safetensors", ip)):
        for k in sorted(tensors):
            d = describe(tensors[k])
            lines.append("| %s | `%s` | %s | %s |" % (fname, k, d["shape"], d["dtype"]))
    lines += ["", "Checks made by the generator:", "", "```", json.dumps(checks, indent=1, sort_keys=True), "```", "",
              "PIL vs torch antialiased bicubic on the processor images: " + json.dumps(diffs), ""]
    (folder / "README.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
