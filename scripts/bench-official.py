#!/usr/bin/env python3
"""Times the official ST-WAM Python implementation against stwam-serve on the same weights.

Builds the official model (classes from a checkout of
github.com/Thu-WangMX/ST-WAM-Semantic-Temporal-World-Action-Model, never vendored here) at the
"official demo size" -- 4 layers, 4 heads of dim 32, video/DINO/action hidden
256/128/128, two 96x96 views side by side (96x192), Wan2.2 VAE base dim 32, "Dual-Space w/o CAIR" --
with random weights from --seed, writes a model directory that stwam-serve loads (config.json,
dataset_stats.json, model.pt written by the official save_checkpoint, dino.safetensors,
vae.safetensors, umt5.safetensors + spiece.model), times one action chunk of the official
inference at each --batch, and optionally runs the C++ side (stwam-bench for timings, stwam-act for
a numerical check on the same inputs and initial noise) in the same run.

Usage (the Debian python3, which has python3-torch; run from the repository root):

  git --git-dir=<mirror of the official repo> archive HEAD | tar -x -C /tmp/stwam-official
  /usr/bin/python3 scripts/bench-official.py --official_dir=/tmp/stwam-official --official_commit=df335b0 \
      --out=out/official --batch=1,4 --threads=2 --blas_threads=1 --iters=20 --warmup=3 --seed=0

  --official_dir    checkout of the official repo (needs src/fastwam)
  --official_commit recorded in the JSON when --official_dir has no .git (a git archive)
  --out             output folder: model/ (the exported model directory), official_b<N>.json,
                    cxx_b<N>.json, parity_{inputs,official,cxx}.safetensors, summary.json
  --batch           comma-separated batch sizes (default 1,4)
  --threads         torch.set_num_threads on the Python side, --threads for stwam-bench / stwam-act
  --blas_threads    OPENBLAS_NUM_THREADS set before torch loads, inherited by the C++ runs (default 1;
                    0 leaves the environment alone)
  --iters/--warmup  timed repeats and warm-ups per batch size (defaults 20 and 3, as the official
                    scripts/benchmark_action_chunk_latency.py)
  --seed            weights seed (the model is rebuilt identically from it); also the noise seed
  --cxx_bench       stwam-bench: 'auto' (default) = build/ci/model/stwam-bench if built, 'none', or a path;
                    run on the exported model at each batch size, right after the Python side
  --cxx_act         stwam-act: same default; the parity check (same inputs + noise on both sides)
  --parity_only / --no_parity / --export_only   run only parts
  --sequential      also time batch N as N separate official infer_action calls
  --rounds          alternate the Python and C++ timing this many times (default 1); the ratio is
                    median(official medians) / median(C++ medians) over the rounds
  --layers, --heads, --video_hidden, ... the sizes (defaults: the official demo size)

What is timed on the Python side: the official protocol (random image in [-1, 1] and random text
context from Generator(20260721), proprio zeros, 10 flow steps, static K/V cache on, seed=--seed,
`time.perf_counter` around each call; mean and median of --iters repeats after --warmup). At batch
1 the call is the official `FastWAMVAEDinoMoT.infer_action`. It accepts batch 1 only, so batch N>1
runs `batched_infer_action` below: the same steps as infer_action for a model without CAIR, calling
the official methods (vae.encode on the list of frames, _encode_single_frame_dino,
_append_proprio_to_context, _prefill_action_static_cache, _predict_action_noise_with_static_cache,
the official scheduler) with B queries at once; the script checks it against N separate
infer_action calls. Text encoding is outside the timed chunk on both sides (the official benchmark
passes a precomputed context; stwam-bench encodes once per instruction and reports it separately).
Per-stage times (vae, dino, prefill, denoise) come from thin timing wrappers around those official
methods on the model instance; the math is unchanged.

Shims (installed only when the real package is missing; Debian bookworm has none of these):
  * F.scaled_dot_product_attention (torch >= 2.0) -- a plain math implementation (softmax(q k^T /
    sqrt(d) masked) v; boolean masks: True = may attend), as used for the parity fixtures.
  * einops.rearrange/repeat -- a small reshape/permute implementation of the patterns.
  * safetensors -- a minimal reader/writer (the official loaders that use it are not called).
  * transformers, imageio -- import stubs (the text tokenizer and fastwam.utils.save_mp4, unused).
The Wan VAE decoder is built with base dim 32 instead of 256 (it is never run on the action path;
the default would allocate ~1 GB of random weights).
"""

import argparse
import hashlib
import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--official_dir", required=True)
    p.add_argument("--official_commit", default=None,
                   help="recorded in the JSON when --official_dir is not a git work tree (e.g. a git archive)")
    p.add_argument("--out", required=True)
    p.add_argument("--batch", default="1,4", help="comma-separated batch sizes")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--blas_threads", type=int, default=1,
                   help="OPENBLAS_NUM_THREADS (and GOTO/BLIS) set before torch loads; 0 leaves the environment alone")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num_inference_steps", type=int, default=10)
    p.add_argument("--cxx_bench", default="auto",
                   help="path to stwam-bench; 'auto' = build/ci/model/stwam-bench if built, 'none' = skip")
    p.add_argument("--cxx_act", default="auto",
                   help="path to stwam-act; 'auto' = build/ci/model/stwam-act if built, 'none' = skip")
    p.add_argument("--parity_batch", type=int, default=4)
    p.add_argument("--parity_only", action="store_true")
    p.add_argument("--no_parity", action="store_true")
    p.add_argument("--export_only", action="store_true")
    p.add_argument("--sequential", action="store_true")
    p.add_argument("--rounds", type=int, default=1,
                   help="alternate Python and C++ timing this many times; the ratio uses the medians over rounds")
    # Sizes (defaults: the official demo size; the unspecified ones follow our demo preset).
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--head_dim", type=int, default=32)
    p.add_argument("--video_hidden", type=int, default=256)
    p.add_argument("--dino_hidden", type=int, default=128)
    p.add_argument("--action_hidden", type=int, default=128)
    p.add_argument("--ffn_mult", type=int, default=2, help="expert FFN width = ffn_mult * hidden")
    p.add_argument("--freq_dim", type=int, default=64)
    p.add_argument("--text_dim", type=int, default=128)
    p.add_argument("--text_len", type=int, default=64)
    p.add_argument("--view", type=int, default=96, help="square camera view size; two side by side")
    p.add_argument("--vae_dim", type=int, default=32)
    p.add_argument("--dino_embed", type=int, default=96)
    p.add_argument("--dino_heads", type=int, default=2)
    p.add_argument("--dino_layers", type=int, default=4)
    p.add_argument("--action_dim", type=int, default=7)
    p.add_argument("--state_dim", type=int, default=8)
    p.add_argument("--horizon", type=int, default=32)
    return p.parse_args()


ARGS = parse_args()


def _resolve_tool(value, name):
    if value in (None, "", "none"):
        return None
    if value == "auto":
        path = REPO_ROOT / "build" / "ci" / "model" / name
        return str(path) if os.access(path, os.X_OK) else None
    if not os.access(value, os.X_OK):
        sys.exit(f"{value} is not an executable ({name})")
    return value


ARGS.cxx_bench = _resolve_tool(ARGS.cxx_bench, "stwam-bench")
ARGS.cxx_act = _resolve_tool(ARGS.cxx_act, "stwam-act")

# BLAS threads must be fixed before libtorch (and with it libblas) is loaded.
if ARGS.blas_threads > 0:
    os.environ["OPENBLAS_NUM_THREADS"] = str(ARGS.blas_threads)
    os.environ["GOTO_NUM_THREADS"] = str(ARGS.blas_threads)
    os.environ["BLIS_NUM_THREADS"] = str(ARGS.blas_threads)

try:
    import torch
except ImportError:
    if sys.executable != "/usr/bin/python3" and os.path.exists("/usr/bin/python3"):
        os.execv("/usr/bin/python3", ["/usr/bin/python3"] + sys.argv)
    raise


def log(msg):
    print(f"[bench-official] {msg}", flush=True)


# The shims for what torch 1.13 / Debian bookworm lack, shared with the fixture generators.
sys.path.insert(0, str(REPO_ROOT / "tests" / "tools"))
from official_shims import SHIMS, load_safetensors, save_safetensors  # noqa: E402
from official_shims import import_official as _import_official  # noqa: E402


def import_official(official_dir):
    """The official modules (official_shims installs the shims first), with their logging quietened."""
    off = _import_official(official_dir)
    import logging
    for name in ["fastwam"] + list(logging.root.manager.loggerDict):
        if name.startswith("fastwam"):
            logging.getLogger(name).setLevel(logging.WARNING)
    return off


def official_provenance(official_dir):
    info = {"path": str(Path(official_dir).resolve())}
    try:
        info["commit"] = subprocess.run(["git", "-C", str(official_dir), "rev-parse", "HEAD"], capture_output=True,
                                        text=True, check=True).stdout.strip()
    except Exception:
        info["commit"] = None
    if ARGS.official_commit:
        info["commit"] = ARGS.official_commit
    h = hashlib.sha256()
    wan = Path(official_dir) / "src/fastwam/models/wan22"
    for f in sorted(wan.rglob("*.py")):
        h.update(f.relative_to(wan).as_posix().encode())
        h.update(f.read_bytes())
    info["src_fastwam_models_wan22_sha256"] = h.hexdigest()
    return info


def sizes():
    a = ARGS
    return dict(
        H=a.view, W=2 * a.view, layers=a.layers, heads=a.heads, head_dim=a.head_dim, freq_dim=a.freq_dim,
        text_dim=a.text_dim, text_len=a.text_len, video=(a.video_hidden, a.ffn_mult * a.video_hidden),
        dino=(a.dino_hidden, a.ffn_mult * a.dino_hidden), action=(a.action_hidden, a.ffn_mult * a.action_hidden),
        vae_dim=a.vae_dim, dino_embed=a.dino_embed, dino_heads=a.dino_heads, dino_layers=a.dino_layers,
        action_dim=a.action_dim, state_dim=a.state_dim, horizon=a.horizon)


@torch.no_grad()
def randomize(module, generator):
    """Deterministic random weights: every parameter perturbed (like the parity fixtures), so a
    dropped bias, norm weight or LayerScale would show; constant inits get +-0.2 noise."""
    for name, p in module.named_parameters():
        noise = torch.randn(p.shape, generator=generator, dtype=torch.float32)
        if "layer_scale" in name:
            p.copy_(0.3 + 0.1 * noise)
            continue
        std = float(p.float().std()) if p.numel() > 1 else 0.0
        if not math.isfinite(std) or std < 1e-6:
            std = 0.2
        p.add_(std * noise)


def build_official_model(off, seed):
    s = sizes()
    torch.manual_seed(seed)
    common = dict(num_heads=s["heads"], attn_head_dim=s["head_dim"], num_layers=s["layers"], eps=1e-6,
                  freq_dim=s["freq_dim"], text_dim=s["text_dim"])
    video = off.WanVideoDiT(
        hidden_dim=s["video"][0], in_dim=48, ffn_dim=s["video"][1], out_dim=48, patch_size=(1, 2, 2),
        has_image_input=False, seperated_timestep=True, require_vae_embedding=False, require_clip_embedding=False,
        fuse_vae_embedding_in_latents=True, video_attention_mask_mode="first_frame_causal", action_conditioned=False,
        action_dim=s["action_dim"], action_group_causal_mask_mode="group_diagonal", use_gradient_checkpointing=False,
        **common)
    dino_expert = off.DinoVideoDiT(
        hidden_dim=s["dino"][0], dino_dim=s["dino_embed"], ffn_dim=s["dino"][1],
        video_attention_mask_mode="first_frame_causal", use_gradient_checkpointing=False, latent_patch_size=(1, 1, 1),
        latent_patch_mode="flat", latent_num_views=1, output_patch_space="dense", **common)
    action = off.ActionDiT(hidden_dim=s["action"][0], action_dim=s["action_dim"], ffn_dim=s["action"][1],
                           use_gradient_checkpointing=False, **common)
    mot = off.MoT(mixtures={"video": video, "dino": dino_expert, "action": action}, mot_checkpoint_mixed_attn=False)

    # Wan2.2 VAE (z_dim 48) with encoder base dim --vae_dim. Its decoder never runs on the action
    # path; build it at base dim 32 rather than the default 256 (same modules, far fewer weights).
    orig_decoder = off.wan_video_vae.Decoder3d_38
    off.wan_video_vae.Decoder3d_38 = lambda dim, *a, **k: orig_decoder(32, *a, **k)
    try:
        vae = off.wan_video_vae.WanVideoVAE38(z_dim=48, dim=s["vae_dim"])
    finally:
        off.wan_video_vae.Decoder3d_38 = orig_decoder

    dino_encoder = off.DinoVideoEncoder(
        model_name="dinov3-vits16-timm", model_path=None, input_resolution=(s["H"], s["W"]), patch_size=16,
        feature_dim=s["dino_embed"], use_cls_token=False, normalize_features=False, encode_microbatch_size=144)
    backbone = off.DinoViT(image_size=s["H"], patch_size=16, embed_dim=s["dino_embed"], num_heads=s["dino_heads"],
                           num_layers=s["dino_layers"], mlp_ratio=4.0, num_register_tokens=4, layer_scale_init=1e-5)
    text_encoder = off.WanTextEncoder(vocab=512, dim=s["text_dim"], dim_attn=s["text_dim"], dim_ffn=2 * s["text_dim"],
                                      num_heads=4, num_layers=2, num_buckets=32, shared_pos=False, dropout=0.0)

    g = torch.Generator().manual_seed(seed + 1)
    for m in (mot, vae.model.encoder, vae.model.conv1, backbone, text_encoder):
        randomize(m, g)
    backbone.eval().requires_grad_(False)
    dino_encoder.backbone = backbone
    dino_encoder._loaded = True  # what DinoVideoEncoder.load_backbone sets after loading a file

    model = off.FastWAMVAEDinoMoT(
        video_expert=video, dino_video_expert=dino_expert, action_expert=action, mot=mot, vae=vae,
        dino_encoder=dino_encoder, text_encoder=None, tokenizer=None, text_dim=s["text_dim"],
        proprio_dim=s["state_dim"], device="cpu", torch_dtype=torch.float32)
    randomize(model.proprio_encoder, g)
    model.eval().requires_grad_(False)
    return model, text_encoder


def cxx_config(s):
    """Our ModelConfig (model/config.h) for the same sizes."""
    v = s["view"] if "view" in s else s["H"]
    return {
        "name": "stwam-official-demo", "version": "0", "preset": "official-demo",
        "image_height": s["H"], "image_width": s["W"],
        "cameras": [{"name": "front", "width": v, "height": v, "x": 0, "y": 0, "rotate_180": False},
                    {"name": "wrist", "width": v, "height": v, "x": v, "y": 0, "rotate_180": False}],
        "action_dim": s["action_dim"], "state_dim": s["state_dim"], "action_horizon": s["horizon"],
        "normalization": "min_max", "control_hz": 20.0, "replan_steps": min(8, s["horizon"]),
        "history_offsets": [-24, -16, -8, -1], "num_inference_steps": ARGS.num_inference_steps, "sigma_shift": 5.0,
        "action_noise_scale": 1.0, "num_train_timesteps": 1000,
        "mot": {
            "num_layers": s["layers"], "num_heads": s["heads"], "head_dim": s["head_dim"], "freq_dim": s["freq_dim"],
            "text_dim": s["text_dim"], "eps": 1e-6, "rope_theta": 10000.0,
            "video": {"hidden_dim": s["video"][0], "ffn_dim": s["video"][1], "in_dim": 48, "out_dim": 48,
                      "patch_size": [1, 2, 2]},
            "dino": {"hidden_dim": s["dino"][0], "ffn_dim": s["dino"][1], "in_dim": s["dino_embed"],
                     "out_dim": s["dino_embed"], "patch_size": [1, 1, 1]},
            "action": {"hidden_dim": s["action"][0], "ffn_dim": s["action"][1], "in_dim": s["action_dim"],
                       "out_dim": s["action_dim"], "patch_size": [1, 1, 1]},
        },
        "dino": {"embed_dim": s["dino_embed"], "num_heads": s["dino_heads"], "num_layers": s["dino_layers"],
                 "patch_size": 16, "num_register_tokens": 4, "mlp_ratio": 4.0, "rope_theta": 100.0, "eps": 1e-6,
                 "weights": "dino.safetensors"},
        "vae": {"z_dim": 48, "base_dim": s["vae_dim"], "dim_mult": [1, 2, 4, 4], "num_res_blocks": 2,
                "temporal_downsample": [False, True, True], "weights": "vae.safetensors"},
        "text": {"vocab_size": 512, "dim": s["text_dim"], "dim_attn": s["text_dim"], "ffn_dim": 2 * s["text_dim"],
                 "num_heads": 4, "num_layers": 2, "num_buckets": 32, "max_distance": 128,
                 "max_length": s["text_len"], "eps": 1e-6, "prompt_template": "{task}",
                 "weights": "umt5.safetensors", "tokenizer": "spiece.model"},
        "cair": {"enabled": False},
        "checkpoint": "model.pt", "dataset_stats": "dataset_stats.json",
    }


def identity_stats(dim):
    return {"global_min": [-1.0] * dim, "global_max": [1.0] * dim, "global_q01": [-1.0] * dim,
            "global_q99": [1.0] * dim, "global_mean": [0.0] * dim, "global_std": [1.0] * dim}


def export_model_dir(model, text_encoder, out_dir):
    s = sizes()
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(cxx_config(s), indent=2) + "\n")
    # Identity normalisation ([-1, 1] min/max): the official infer_action works in normalised space,
    # so both sides see the same numbers.
    stats = {"action": {"default": identity_stats(s["action_dim"])},
             "state": {"default": identity_stats(s["state_dim"])}}
    (out_dir / "dataset_stats.json").write_text(json.dumps(stats, indent=1) + "\n")
    model.save_checkpoint(str(out_dir / "model.pt"))  # the official writer
    save_safetensors(dict(model.dino_encoder.backbone.state_dict()), out_dir / "dino.safetensors")
    # Wan2.2_VAE.safetensors naming (no `model.` prefix; the official converter adds it): encoder + conv1.
    vae_state = {k: v for k, v in model.vae.model.state_dict().items() if k.startswith(("encoder.", "conv1."))}
    save_safetensors(vae_state, out_dir / "vae.safetensors")
    # A random umT5 (official WanTextEncoder naming) + the bundled character-level sentencepiece model,
    # only so that stwam-bench can encode its instruction; not part of the timed chunk.
    save_safetensors(dict(text_encoder.state_dict()), out_dir / "umt5.safetensors")
    spm = REPO_ROOT / "models" / "default" / "spiece.model"
    if not spm.is_file():
        sys.exit(f"{spm} is missing (the character-level sentencepiece model with 512 pieces)")
    shutil.copyfile(spm, out_dir / "spiece.model")
    n_mot = sum(p.numel() for p in model.mot.parameters())
    log(f"exported {out_dir}: config.json, dataset_stats.json, model.pt (official save_checkpoint, "
        f"{n_mot / 1e6:.2f}M MoT params), dino.safetensors, vae.safetensors, umt5.safetensors, spiece.model")


# ----------------------------------------------------------------------------------------------
# Inference: the official infer_action (batch 1) and its batched counterpart
# ----------------------------------------------------------------------------------------------
class StageTimer:
    """Wraps official methods on the model instance with perf_counter accumulators."""

    def __init__(self, model):
        self.t = {}
        self.model = model
        self._wrap("vae", "_encode_input_image_latents_tensor")
        self._wrap("dino", "_encode_single_frame_dino")
        self._wrap("prefill", "_prefill_action_static_cache")
        self._wrap("denoise", "_predict_action_noise_with_static_cache")
        sched = model.infer_action_scheduler
        orig_step = sched.step
        timer = self

        def step(*a, **k):
            t0 = time.perf_counter()
            r = orig_step(*a, **k)
            timer.t["denoise"] = timer.t.get("denoise", 0.0) + time.perf_counter() - t0
            return r

        sched.step = step
        # vae.encode is called directly by the batched path.
        orig_vae = model.vae.encode

        def vae_encode(*a, **k):
            if self._inside_vae_wrapper:
                return orig_vae(*a, **k)
            t0 = time.perf_counter()
            r = orig_vae(*a, **k)
            timer.t["vae"] = timer.t.get("vae", 0.0) + time.perf_counter() - t0
            return r

        self._inside_vae_wrapper = False
        model.vae.encode = vae_encode

    def _wrap(self, stage, attr):
        orig = getattr(self.model, attr)
        timer = self

        def wrapped(*a, **k):
            if stage == "vae":
                timer._inside_vae_wrapper = True
            t0 = time.perf_counter()
            try:
                return orig(*a, **k)
            finally:
                timer.t[stage] = timer.t.get(stage, 0.0) + time.perf_counter() - t0
                if stage == "vae":
                    timer._inside_vae_wrapper = False

        setattr(self.model, attr, wrapped)

    def reset(self):
        self.t = {}

    def ms(self):
        return {k: 1000.0 * v for k, v in self.t.items()}


@torch.no_grad()
def batched_infer_action(model, input_image, proprio, context, context_mask, seeds, num_inference_steps):
    """FastWAMVAEDinoMoT.infer_action for B queries at once (model without CAIR/intent): the same
    calls in the same order, with the batch-1 checks lifted. The initial noise of query i is
    torch.randn((1, H, A), generator=Generator("cpu").manual_seed(seeds[i])), as infer_action draws it."""
    B = input_image.shape[0]
    dev, dt = model.device, model.torch_dtype
    context = context.to(device=dev, dtype=dt)
    context_mask = context_mask.to(device=dev, dtype=torch.bool)
    context, context_mask = model._append_proprio_to_context(context, context_mask, proprio.to(device=dev, dtype=dt))
    H = int(ARGS.horizon)
    latents_action = torch.cat([
        torch.randn((1, H, model.action_expert.action_dim), generator=torch.Generator(device="cpu").manual_seed(int(s)),
                    device="cpu", dtype=torch.float32) for s in seeds]).to(device=dev, dtype=dt)
    input_image = input_image.to(device=dev, dtype=dt)
    # _encode_input_image_latents_tensor for B images: vae.encode over the list of [3,1,H,W] frames.
    first_frame_vae_latents = model.vae.encode([input_image[i].unsqueeze(1) for i in range(B)], device=dev,
                                               tiled=False, tile_size=(30, 52), tile_stride=(15, 26))
    first_frame_dino_latents = model._encode_single_frame_dino(input_image)
    fuse_flag = bool(getattr(model.video_expert, "fuse_vae_embedding_in_latents", False))
    static_kv_cache, static_attention_mask, static_seq_len = model._prefill_action_static_cache(
        first_frame_vae_latents=first_frame_vae_latents, first_frame_dino_latents=first_frame_dino_latents,
        latents_action=latents_action, context_video=context, context_video_mask=context_mask,
        context_dino=context, context_dino_mask=context_mask, fuse_vae_embedding_in_latents=fuse_flag)
    timesteps, deltas = model.infer_action_scheduler.build_inference_schedule(
        num_inference_steps=num_inference_steps, device=dev, dtype=latents_action.dtype, shift_override=None)
    for step_t, step_delta in zip(timesteps, deltas):
        timestep_action = step_t.unsqueeze(0).to(dtype=latents_action.dtype, device=dev)
        pred = model._predict_action_noise_with_static_cache(
            latents_action=latents_action, timestep_action=timestep_action, context_action=context,
            context_action_mask=context_mask, static_kv_cache=static_kv_cache, attention_mask=static_attention_mask,
            static_seq_len=static_seq_len)
        latents_action = model.infer_action_scheduler.step(pred, step_delta, latents_action)
    return {"action": latents_action.detach().to(device="cpu", dtype=torch.float32),
            "vae_latents": first_frame_vae_latents, "dino_latents": first_frame_dino_latents}


def benchmark_inputs(model, batch):
    """The official benchmark's inputs (scripts/benchmark_action_chunk_latency.py build_inputs)."""
    s = sizes()
    g = torch.Generator(device="cpu").manual_seed(20260721)
    image = torch.rand((batch, 3, s["H"], s["W"]), generator=g, dtype=torch.float32).mul(2.0).sub(1.0)
    context = torch.randn((batch, s["text_len"], int(model.text_dim)), generator=g, dtype=torch.float32)
    context_mask = torch.ones((batch, s["text_len"]), dtype=torch.bool)
    proprio = torch.zeros((batch, int(model.proprio_dim)), dtype=torch.float32)
    return image, context, context_mask, proprio


def summarize(values):
    values = list(values)
    if not values:
        return None
    ordered = sorted(values)
    return {"mean": statistics.mean(values), "median": statistics.median(values),
            "p90": ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))], "min": ordered[0]}


def time_official(model, timer, batch, mode):
    image, context, context_mask, proprio = benchmark_inputs(model, batch)
    seeds = [ARGS.seed + i for i in range(batch)]

    if mode == "infer_action":
        def run():
            return model.infer_action(
                prompt=None, input_image=image, action_horizon=ARGS.horizon, proprio=proprio, context=context,
                context_mask=context_mask, text_cfg_scale=1.0, num_inference_steps=ARGS.num_inference_steps,
                seed=seeds[0], rand_device="cpu", tiled=False, use_static_kv_cache=True)
    elif mode == "sequential":
        def run():
            return [model.infer_action(
                prompt=None, input_image=image[i:i + 1], action_horizon=ARGS.horizon, proprio=proprio[i:i + 1],
                context=context[i:i + 1], context_mask=context_mask[i:i + 1], text_cfg_scale=1.0,
                num_inference_steps=ARGS.num_inference_steps, seed=seeds[i], rand_device="cpu", tiled=False,
                use_static_kv_cache=True) for i in range(batch)]
    else:
        def run():
            return batched_infer_action(model, image, proprio, context, context_mask, seeds, ARGS.num_inference_steps)

    for i in range(ARGS.warmup):
        run()
    totals, stages = [], {}
    for i in range(ARGS.iters):
        timer.reset()
        t0 = time.perf_counter()
        run()
        ms = 1000.0 * (time.perf_counter() - t0)
        totals.append(ms)
        st = timer.ms()
        st["other"] = ms - sum(st.values())
        for k, v in st.items():
            stages.setdefault(k, []).append(v)
        print(f"\r  official {mode} batch={batch}: iteration {i + 1}/{ARGS.iters}: {ms:.1f} ms", end="", flush=True)
    print(flush=True)
    stages_ms = {k: summarize(v) for k, v in stages.items()}
    stages_ms["total"] = summarize(totals)
    med = stages_ms["total"]["median"]
    return {"side": "official-python", "mode": mode, "batch": batch, "iters": ARGS.iters, "warmup": ARGS.warmup,
            "threads": torch.get_num_threads(), "num_inference_steps": ARGS.num_inference_steps,
            "action_horizon": ARGS.horizon, "static_cache": True, "stages_ms": stages_ms,
            "mean_ms_per_action_chunk": stages_ms["total"]["mean"], "median_ms_per_action_chunk": med,
            "chunks_per_second": 1000.0 * batch / med if med > 0 else 0.0, "latencies_ms": totals}


def run_cxx_bench(model_dir, batch):
    cmd = [ARGS.cxx_bench, f"--model_dir={model_dir}", f"--batch={batch}", f"--iters={ARGS.iters}",
           f"--warmup={ARGS.warmup}", f"--threads={ARGS.threads}", "--json"]
    log("running " + " ".join(cmd))
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        log(f"stwam-bench failed (rc {r.returncode}): {r.stderr.strip()[-2000:]}")
        return {"error": r.stderr.strip()[-2000:], "cmd": cmd}
    text = r.stdout[r.stdout.find("{"):]
    out = json.loads(text)
    out["cmd"] = cmd
    return out


# ----------------------------------------------------------------------------------------------
# Parity: same inputs + same initial noise on both sides
# ----------------------------------------------------------------------------------------------
def parity(model, out_dir, model_dir):
    s = sizes()
    B = ARGS.parity_batch
    g = torch.Generator().manual_seed(ARGS.seed + 777)
    image = torch.rand((B, 3, s["H"], s["W"]), generator=g) * 2 - 1
    state = torch.randn((B, s["state_dim"]), generator=g) * 0.5  # identity stats: normalised == raw (|x| < 5)
    context = torch.randn((B, s["text_len"], s["text_dim"]), generator=g)
    context[:, s["text_len"] // 2:] = 0  # padded tail zeroed, mask all True (as encode_prompt leaves it)
    context_mask = torch.ones((B, s["text_len"]), dtype=torch.bool)
    seeds = torch.tensor([1000 + ARGS.seed + i for i in range(B)], dtype=torch.int64)

    log(f"parity: official infer_action on {B} queries one by one, and batched")
    single = []
    for i in range(B):
        single.append(model.infer_action(
            prompt=None, input_image=image[i:i + 1], action_horizon=ARGS.horizon, proprio=state[i:i + 1],
            context=context[i:i + 1], context_mask=context_mask[i:i + 1], num_inference_steps=ARGS.num_inference_steps,
            seed=int(seeds[i]), rand_device="cpu", tiled=False, use_static_kv_cache=True)["action"])
    single = torch.stack(single)
    uncached = model.infer_action(
        prompt=None, input_image=image[:1], action_horizon=ARGS.horizon, proprio=state[:1], context=context[:1],
        context_mask=context_mask[:1], num_inference_steps=ARGS.num_inference_steps, seed=int(seeds[0]),
        rand_device="cpu", tiled=False, use_static_kv_cache=False)["action"]
    batched = batched_infer_action(model, image, state, context, context_mask, seeds.tolist(),
                                   ARGS.num_inference_steps)
    res = {
        "queries": B,
        "official_batched_vs_one_by_one_max_abs": float((batched["action"] - single).abs().max()),
        "official_cached_vs_uncached_max_abs": float((uncached - single[0]).abs().max()),
        "official_action_abs_max": float(single.abs().max()),
    }
    # How much the chunk moves when one input stream is scaled by 0.9: the agreement below is
    # meaningful only if it is far smaller than these.
    sens = {}
    for what, attr in (("vae_latents_x0.9", "vae"), ("dino_latents_x0.9", "dino")):
        if attr == "vae":
            orig = model.vae.encode
            model.vae.encode = lambda *a, **k: orig(*a, **k) * 0.9
        else:
            orig = model._encode_single_frame_dino
            model._encode_single_frame_dino = lambda *a, **k: orig(*a, **k) * 0.9
        try:
            moved = batched_infer_action(model, image, state, context, context_mask, seeds.tolist(),
                                         ARGS.num_inference_steps)["action"]
        finally:
            if attr == "vae":
                model.vae.encode = orig
            else:
                model._encode_single_frame_dino = orig
        sens[what] = float((moved - batched["action"]).abs().max())
    res["action_change_when_scaled"] = sens
    save_safetensors({"image": image, "state": state, "context": context, "noise_seed": seeds},
                     out_dir / "parity_inputs.safetensors", {"description": "stwam-act inputs (bench-official.py)"})
    save_safetensors({"actions": single, "actions_batched": batched["action"],
                      "vae_latents": batched["vae_latents"][:, :, 0].float(),
                      "dino_latents": batched["dino_latents"][:, :, 0].float()},
                     out_dir / "parity_official.safetensors", {"description": "official outputs (normalised = "
                                                                              "raw actions, identity stats)"})
    log("parity: official batched vs one by one max abs %.3g, static cache vs uncached %.3g; the chunk moves by "
        "%.3g / %.3g when the VAE / DINO latents are scaled by 0.9" % (
            res["official_batched_vs_one_by_one_max_abs"], res["official_cached_vs_uncached_max_abs"],
            sens["vae_latents_x0.9"], sens["dino_latents_x0.9"]))
    if ARGS.cxx_act:
        cmd = [ARGS.cxx_act, f"--model_dir={model_dir}", f"--inputs={out_dir / 'parity_inputs.safetensors'}",
               f"--out={out_dir / 'parity_cxx.safetensors'}", f"--threads={ARGS.threads}", "--one_by_one"]
        log("running " + " ".join(cmd))
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            log(f"stwam-act failed (rc {r.returncode}): {r.stderr.strip()[-2000:]}")
            res["cxx_error"] = r.stderr.strip()[-2000:]
            return res
        cxx, meta = load_safetensors(out_dir / "parity_cxx.safetensors")
        a = cxx["actions"]
        d = (a - single).abs()
        res.update({
            "cxx_batched_vs_official_max_abs": float(d.max()),
            "cxx_batched_vs_official_mean_abs": float(d.mean()),
            "cxx_batched_vs_official_max_rel": float(d.max() / single.abs().max().clamp_min(1e-12)),
            "cxx_one_by_one_vs_official_max_abs": float((cxx["actions_one_by_one"] - single).abs().max()),
            "cxx_batched_vs_cxx_one_by_one_max_abs": float((cxx["actions_one_by_one"] - a).abs().max()),
            "cxx_dino_vs_official_max_abs": float(
                (cxx["current_dino"] - batched["dino_latents"][:, :, 0]).abs().max()),
            "tolerance": 1e-4,
        })
        res["agree"] = (res["cxx_batched_vs_official_max_abs"] <= 1e-4
                        and res["cxx_one_by_one_vs_official_max_abs"] <= 1e-4)
        log("parity: C++ vs official actions max abs %.3g (mean %.3g, |official| max %.3g), one by one %.3g, "
            "DINO latents %.3g -> %s" % (
                res["cxx_batched_vs_official_max_abs"], res["cxx_batched_vs_official_mean_abs"],
                res["official_action_abs_max"], res["cxx_one_by_one_vs_official_max_abs"],
                res["cxx_dino_vs_official_max_abs"], "AGREE (<= 1e-4)" if res["agree"] else "DIFFER"))
    return res


def loaded_blas():
    libs = set()
    try:
        for line in open("/proc/self/maps"):
            name = line.strip().split()[-1] if "/" in line else ""
            if re.search(r"lib(open)?blas|libblis|libmkl|liblapack", os.path.basename(name)):
                libs.add(os.path.realpath(name))
    except OSError:
        pass
    return sorted(libs)


def main():
    out_dir = Path(ARGS.out).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    model_dir = out_dir / "model"
    batches = [int(b) for b in str(ARGS.batch).split(",") if b.strip()]
    torch.set_num_threads(ARGS.threads)
    off = import_official(ARGS.official_dir)
    prov = official_provenance(ARGS.official_dir)
    log(f"official code: {prov['path']} (commit {prov['commit'] or 'unknown'}, wan22 sha256 "
        f"{prov['src_fastwam_models_wan22_sha256'][:12]})")
    log("shims: " + ("; ".join(SHIMS) if SHIMS else "none needed"))
    log(f"torch {torch.__version__}, threads {torch.get_num_threads()}, OPENBLAS_NUM_THREADS="
        f"{os.environ.get('OPENBLAS_NUM_THREADS')}, BLAS {loaded_blas()}")
    log(f"C++ side: stwam-bench {ARGS.cxx_bench or '(not run: not built or --cxx_bench=none)'}, "
        f"stwam-act {ARGS.cxx_act or '(not run: not built or --cxx_act=none)'}")
    t0 = time.perf_counter()
    model, text_encoder = build_official_model(off, ARGS.seed)
    log(f"built FastWAMVAEDinoMoT (WanVideoDiT + DinoVideoDiT + ActionDiT in MoT, WanVideoVAE38, DinoVideoEncoder, "
        f"no CAIR) at {sizes()} in {time.perf_counter() - t0:.1f} s")
    export_model_dir(model, text_encoder, model_dir)
    summary = {"official": prov,
               "official_config": "none: the official repo has no demo/tiny config (configs/model/*.yaml are "
                                  "paper-sized); built from its classes FastWAMVAEDinoMoT(WanVideoDiT, DinoVideoDiT, "
                                  "ActionDiT, MoT, WanVideoVAE38, DinoVideoEncoder/_DinoViT), no CAIR",
               "shims": SHIMS, "sizes": sizes(), "model_dir": str(model_dir),
               "torch": torch.__version__, "threads": ARGS.threads, "blas_threads_env": os.environ.get(
                   "OPENBLAS_NUM_THREADS"), "blas": loaded_blas(), "iters": ARGS.iters, "warmup": ARGS.warmup,
               "seed": ARGS.seed, "results": {}}
    if ARGS.export_only:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        return
    if not ARGS.no_parity:
        summary["parity"] = parity(model, out_dir, model_dir)
    if not ARGS.parity_only:
        timer = StageTimer(model)
        rounds = {}  # batch -> list of per-round entries
        for rnd in range(ARGS.rounds):
            for b in batches:
                modes = ["infer_action"] if b == 1 else (["batched"] + (["sequential"] if ARGS.sequential else []))
                entry = {}
                for mode in modes:
                    log(f"round {rnd + 1}/{ARGS.rounds}: timing official {mode} at batch {b} "
                        f"({ARGS.warmup} warm-up + {ARGS.iters} timed)")
                    entry["official" if mode != "sequential" else "official_sequential"] = \
                        time_official(model, timer, b, mode)
                if ARGS.cxx_bench:
                    entry["cxx"] = run_cxx_bench(model_dir, b)
                rounds.setdefault(b, []).append(entry)
        for b, entries in rounds.items():
            # One round: that round's numbers. Several (alternating Python and C++ runs, which evens
            # out a shared machine's load): the round with the median official total.
            key = lambda e: e["official"]["stages_ms"]["total"]["median"]
            entry = dict(sorted(entries, key=key)[(len(entries) - 1) // 2])
            for side in ("official", "official_sequential", "cxx"):
                if side in entry:
                    suffix = {"official": "", "official_sequential": "_sequential", "cxx": ""}[side]
                    name = ("cxx" if side == "cxx" else "official") + f"_b{b}{suffix}.json"
                    (out_dir / name).write_text(json.dumps(entry[side], indent=2) + "\n")
            off_meds = [key(e) for e in entries]
            cxx_meds = [e["cxx"]["stages_ms"]["total"]["median"] for e in entries
                        if "stages_ms" in e.get("cxx", {})]
            if cxx_meds:
                entry["ratio_official_over_cxx"] = statistics.median(off_meds) / statistics.median(cxx_meds)
            if len(entries) > 1:
                entry["rounds"] = {"official_total_medians_ms": off_meds, "cxx_total_medians_ms": cxx_meds}
            summary["results"][str(b)] = entry
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    # Summary table.
    print("\n=== official Python vs stwam-serve C++ (median ms per call; same weights, same machine) ===")
    print(f"threads={ARGS.threads} OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')} "
          f"iters={ARGS.iters} warmup={ARGS.warmup}")
    for b, e in summary["results"].items():
        o = e["official"]["stages_ms"]
        line = f"batch {b}: official {o['total']['median']:.1f} ms ("
        line += ", ".join(f"{k} {o[k]['median']:.1f}" for k in ("vae", "dino", "prefill", "denoise", "other") if k in o)
        line += ")"
        if "official_sequential" in e:
            line += f"; {b} x infer_action {e['official_sequential']['stages_ms']['total']['median']:.1f} ms"
        c = e.get("cxx", {}).get("stages_ms")
        if c:
            line += f"\n         C++      {c['total']['median']:.1f} ms ("
            line += ", ".join(f"{k} {c[k]['median']:.1f}" for k in ("vae", "dino", "prefill", "denoise"))
            line += f")  -> official / C++ = {e['ratio_official_over_cxx']:.2f}x"
        print(line)
    if "parity" in summary:
        p = summary["parity"]
        if "cxx_batched_vs_official_max_abs" in p:
            print(f"parity ({p['queries']} queries): C++ vs official max abs "
                  f"{p['cxx_batched_vs_official_max_abs']:.3g} "
                  f"(one by one {p['cxx_one_by_one_vs_official_max_abs']:.3g}); "
                  f"{'agree' if p['agree'] else 'DIFFER'} at 1e-4")
        else:
            print(f"parity: official side only (pass --cxx_act); batched vs one by one "
                  f"{p['official_batched_vs_one_by_one_max_abs']:.3g}")
    print(f"written: {out_dir}/summary.json")


if __name__ == "__main__":
    main()
