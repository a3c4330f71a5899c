#!/usr/bin/env python3
"""Times the official ST-WAM Python implementation against stwam-serve at the same configuration.

Builds the official model (classes from a checkout of
github.com/Thu-WangMX/ST-WAM-Semantic-Temporal-World-Action-Model, never vendored here; see
scripts/bench_official_model.py) with random weights from --seed and times one action chunk of the
official inference at each --batch, on --device in --dtype. Two modes:

* Export (the default; CPU or CUDA, float32): the "official demo size" -- 4 layers, 4
  heads of dim 32, video/DINO/action hidden 256/128/128, two 96x96 views side by side (96x192),
  Wan2.2 VAE base dim 32, "Dual-Space w/o CAIR" -- or the size flags; writes a model directory that
  stwam-serve loads (config.json, dataset_stats.json, model.pt written by the official
  save_checkpoint, dino.safetensors, vae.safetensors, umt5.safetensors + spiece.model) and
  optionally runs the C++ side on the same weights (stwam-bench for timings, stwam-act for a
  numerical check on the same inputs and initial noise) in the same run.
* --no_export (implied by --config and --preset): every size from one of our config.json files
  (--config, or --preset through `stwam-bench --preset=NAME --print_config`), CAIR included when the config has
  it, built directly on the device in the dtype; times only (paper sizes are billions of
  parameters). The caller runs stwam-bench at the same preset (scripts/gpu-check.sh does).

Usage (run from the repository root; the Debian python3 has python3-torch, and the script
re-executes itself with /usr/bin/python3 when `python3` has no torch):

  git --git-dir=<mirror of the official repo> archive HEAD | tar -x -C /tmp/stwam-official
  /usr/bin/python3 scripts/bench-official.py --official_dir=/tmp/stwam-official --official_commit=df335b0 \
      --out=out/official --batch=1,4 --threads=2 --blas_threads=1 --iters=20 --warmup=3 --seed=0
  python3 scripts/bench-official.py --official_dir=... --out=out/gpu/official --preset=paper-libero \
      --cxx_bench=build/gpu/model/stwam-bench --device=cuda --dtype=bf16 --batch=1,4,8,16

  --official_dir    checkout of the official repo (needs src/fastwam)
  --official_commit recorded in the JSON when --official_dir has no .git (a git archive)
  --out             output folder: model/ (the exported model directory), official_b<N>.json,
                    cxx_b<N>.json, parity_{inputs,official,cxx}.safetensors, summary.json
  --batch           comma-separated batch sizes (default 1,4)
  --device          cpu (default), cuda or cuda:N; CUDA timings are synchronised (below)
  --dtype           fp32 (default) or bf16 (bf16 needs --no_export)
  --config FILE     our config.json: every size from it (implies --no_export)
  --preset NAME     our preset: its config.json from `--cxx_bench --print_config` (implies --no_export)
  --no_export       build on the device and time only: no model directory, parity or C++ runs
  --no_cair         build the official model without CAIR even when the config has it
  --cair_prompt     the instruction CAIR's VLM reads (default: the official benchmark's)
  --threads         torch.set_num_threads on the Python side, --threads for stwam-bench / stwam-act
  --blas_threads    OPENBLAS_NUM_THREADS set before torch loads, inherited by the C++ runs (default 1;
                    0 leaves the environment alone)
  --malloc          keep (default): the Python side gets the glibc malloc setting that every stwam binary
                    applies (model/cpu_threads.h: freed blocks up to 32 MiB stay in the heap, so large
                    tensors do not page-fault in afresh); default: the Python side keeps glibc's defaults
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
  --layers, --heads, --video_hidden, ... the sizes of the export mode (defaults: the official demo size)

What is timed on the Python side: the official protocol of scripts/benchmark_action_chunk_latency.py
(random image in [-1, 1] and random text context from Generator(20260721), put on the device in the
dtype before timing, proprio zeros, the config's flow steps (10), static K/V cache on, seed=--seed,
`time.perf_counter` around each call, on CUDA with torch.cuda.synchronize() before and after; mean
and median of --iters repeats after --warmup). With CAIR the VLM reads --cair_prompt and the
current image, and the DINO history is a random [B, D, T, h, w] tensor passed as
history_dino_latents (stwam-bench passes a random one too; the server keeps them from past frames).
At batch 1 the call is the official `FastWAMVAEDinoMoT.infer_action`. It accepts batch 1 only, so
batch N>1 runs `batched_infer_action` below: the same steps as infer_action, calling the official
methods (vae.encode on the list of frames, _encode_single_frame_dino, _append_proprio_to_context,
_encode_semantic_history_tokens and _append_intent_to_context with CAIR,
_prefill_action_static_cache, _predict_action_noise_with_static_cache, the official scheduler) with
B queries at once; the export mode checks it against N separate infer_action calls. Text encoding
is outside the timed chunk on both sides (the official benchmark passes a precomputed context;
stwam-bench encodes once per instruction and reports it separately). Per-stage times (vae, dino,
vlm, cair, prefill, denoise) come from thin timing wrappers around those official methods on the
model instance, synchronised on CUDA like the whole call; the math is unchanged.

Shims (installed only when the real package is missing; Debian bookworm has none of these):
  * F.scaled_dot_product_attention (torch >= 2.0) -- a plain math implementation (softmax(q k^T /
    sqrt(d) masked) v; boolean masks: True = may attend), as used for the parity fixtures.
  * einops.rearrange/repeat -- a small reshape/permute implementation of the patterns.
  * safetensors -- a minimal reader/writer (the official loaders that use it are not called).
  * transformers, imageio -- import stubs (the text tokenizer and fastwam.utils.save_mp4, unused);
    CAIR needs the real transformers (with Qwen3-VL), else the model is built without it.
The Wan VAE decoder is built with base dim 32 instead of 256 (it is never run on the action path;
the default would allocate ~1 GB of random weights).
"""

import argparse
import gc
import hashlib
import json
import math
import os
import re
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
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    p.add_argument("--config", default=None, help="our config.json: every size from it (implies --no_export)")
    p.add_argument("--preset", default=None,
                   help="our preset, through `--cxx_bench --print_config` (implies --no_export)")
    p.add_argument("--no_export", action="store_true", help="build on the device and time only")
    p.add_argument("--no_cair", action="store_true", help="no CAIR on the official side even when the config has it")
    p.add_argument("--cair_prompt", default="Adjust the bottle.")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--blas_threads", type=int, default=1,
                   help="OPENBLAS_NUM_THREADS (and GOTO/BLIS) set before torch loads; 0 leaves the environment alone")
    p.add_argument("--malloc", choices=["keep", "default"], default="keep",
                   help="keep: the Python side gets the stwam binaries' glibc malloc setting; default: glibc's")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num_inference_steps", type=int, default=10, help="export mode; --config/--preset use theirs")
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
    # Sizes of the export mode (defaults: the official demo size; the unspecified ones follow our
    # demo preset).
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
    a = p.parse_args()
    if a.config and a.preset:
        p.error("give one of --config and --preset")
    if a.config or a.preset:
        a.no_export = True
    if a.dtype != "fp32" and not a.no_export:
        p.error("--dtype=bf16 needs --no_export (the export and parity compare float32 weights)")
    if a.no_export and (a.parity_only or a.export_only):
        p.error("--parity_only and --export_only need the export mode")
    if a.iters < 1 or a.warmup < 0:
        p.error("--iters must be >= 1 and --warmup >= 0")
    return a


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


# --preset asks stwam-bench for the preset's config.json, also when it is not run for timings.
CONFIG_TOOL = _resolve_tool(ARGS.cxx_bench, "stwam-bench") if ARGS.preset else None
ARGS.cxx_bench = None if ARGS.no_export else _resolve_tool(ARGS.cxx_bench, "stwam-bench")
ARGS.cxx_act = None if ARGS.no_export else _resolve_tool(ARGS.cxx_act, "stwam-act")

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

import bench_official_model as bom  # noqa: E402  (scripts/, next to this file)

DEVICE = torch.device(ARGS.device)
DTYPE = {"fp32": torch.float32, "bf16": torch.bfloat16}[ARGS.dtype]
if DEVICE.type == "cuda" and not torch.cuda.is_available():
    sys.exit(f"--device={ARGS.device}: torch {torch.__version__} sees no CUDA device")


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


def load_sizes():
    """The size dict (bench_official_model) and, with --config/--preset, our config.json as a dict."""
    if ARGS.preset:
        tool = CONFIG_TOOL
        if not tool:
            sys.exit("--preset needs stwam-bench (build it, or give --cxx_bench=PATH or --config=FILE)")
        r = subprocess.run([tool, f"--preset={ARGS.preset}", "--print_config"], capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"{tool} --preset={ARGS.preset} failed (rc {r.returncode}): {r.stderr.strip()}")
        config = json.loads(r.stdout)
    elif ARGS.config:
        config = bom.load_config(ARGS.config)
    else:
        return bom.sizes_from_flags(ARGS), None
    try:
        s = bom.sizes_from_config(config)
    except (KeyError, ValueError) as e:
        sys.exit(f"{ARGS.config or ARGS.preset}: {e}")
    if ARGS.no_cair:
        s["cair"] = None
    return s, config


S, CONFIG = load_sizes()


def sync():
    """Waits for the device (CUDA) so that a perf_counter reading covers the work queued before it."""
    if DEVICE.type == "cuda":
        torch.cuda.synchronize(DEVICE)


# ----------------------------------------------------------------------------------------------
# Inference: the official infer_action (batch 1) and its batched counterpart
# ----------------------------------------------------------------------------------------------
class StageTimer:
    """Wraps official methods on the model instance with perf_counter accumulators (synchronised
    on CUDA). `vae` covers the VAE encode whichever path calls it; `cair` covers
    _encode_semantic_history_tokens less its VLM forward, which is `vlm`."""

    def __init__(self, model):
        self.t = {}
        self._depth = {}
        self._wrap(model, "_encode_input_image_latents_tensor", "vae")
        self._wrap(model.vae, "encode", "vae")  # Called directly by the batched path.
        self._wrap(model, "_encode_single_frame_dino", "dino")
        self._wrap(model, "_prefill_action_static_cache", "prefill")
        self._wrap(model, "_predict_action_noise_with_static_cache", "denoise")
        self._wrap(model.infer_action_scheduler, "step", "denoise")
        if getattr(model, "semantic_history_encoder", None) is not None:
            self._wrap(model, "_encode_semantic_history_tokens", "cair")
            self._wrap(model.semantic_history_encoder, "encode_qwen_hidden", "vlm")

    def _wrap(self, obj, attr, stage):
        orig = getattr(obj, attr)
        timer = self

        def wrapped(*a, **k):
            if timer._depth.get(stage, 0):  # Nested in a wrapper of the same stage: counted there.
                return orig(*a, **k)
            timer._depth[stage] = 1
            sync()
            t0 = time.perf_counter()
            try:
                return orig(*a, **k)
            finally:
                sync()
                timer.t[stage] = timer.t.get(stage, 0.0) + time.perf_counter() - t0
                timer._depth[stage] = 0

        setattr(obj, attr, wrapped)

    def reset(self):
        self.t = {}

    def ms(self):
        out = {k: 1000.0 * v for k, v in self.t.items()}
        if "cair" in out:
            out["cair"] -= out.get("vlm", 0.0)
        return out


@torch.no_grad()
def batched_infer_action(model, input_image, proprio, context, context_mask, seeds, num_inference_steps,
                         cair_inputs=None):
    """FastWAMVAEDinoMoT.infer_action for B queries at once (a model with CAIR or none, no intent
    encoder): the same calls in the same order, with the batch-1 checks lifted. The initial noise
    of query i is torch.randn((1, H, A), generator=Generator("cpu").manual_seed(seeds[i])), as
    infer_action draws it. `cair_inputs` = (prompts, history_dino_latents [B, D, T, h, w])."""
    B = input_image.shape[0]
    dev, dt = model.device, model.torch_dtype
    context = context.to(device=dev, dtype=dt)
    context_mask = context_mask.to(device=dev, dtype=torch.bool)
    context, context_mask = model._append_proprio_to_context(context, context_mask, proprio.to(device=dev, dtype=dt))
    H = int(S["horizon"])
    latents_action = torch.cat([
        torch.randn((1, H, model.action_expert.action_dim), generator=torch.Generator(device="cpu").manual_seed(int(s)),
                    device="cpu", dtype=torch.float32) for s in seeds]).to(device=dev, dtype=dt)
    input_image = input_image.to(device=dev, dtype=dt)
    # _encode_input_image_latents_tensor for B images: vae.encode over the list of [3,1,H,W] frames.
    first_frame_vae_latents = model.vae.encode([input_image[i].unsqueeze(1) for i in range(B)], device=dev,
                                               tiled=False, tile_size=(30, 52), tile_stride=(15, 26))
    first_frame_dino_latents = model._encode_single_frame_dino(input_image)
    fuse_flag = bool(getattr(model.video_expert, "fuse_vae_embedding_in_latents", False))
    context_action, context_action_mask = context, context_mask
    if getattr(model, "semantic_history_encoder", None) is not None:
        prompts, history = cair_inputs
        tokens = model._encode_semantic_history_tokens(prompts=prompts, semantic_image=input_image,
                                                       history_dino_latents=history, tiled=False)
        context_action, context_action_mask = model._append_intent_to_context(context, context_mask, tokens)
    static_kv_cache, static_attention_mask, static_seq_len = model._prefill_action_static_cache(
        first_frame_vae_latents=first_frame_vae_latents, first_frame_dino_latents=first_frame_dino_latents,
        latents_action=latents_action, context_video=context, context_video_mask=context_mask,
        context_dino=context, context_dino_mask=context_mask, fuse_vae_embedding_in_latents=fuse_flag)
    timesteps, deltas = model.infer_action_scheduler.build_inference_schedule(
        num_inference_steps=num_inference_steps, device=dev, dtype=latents_action.dtype, shift_override=None)
    for step_t, step_delta in zip(timesteps, deltas):
        timestep_action = step_t.unsqueeze(0).to(dtype=latents_action.dtype, device=dev)
        pred = model._predict_action_noise_with_static_cache(
            latents_action=latents_action, timestep_action=timestep_action, context_action=context_action,
            context_action_mask=context_action_mask, static_kv_cache=static_kv_cache,
            attention_mask=static_attention_mask, static_seq_len=static_seq_len)
        latents_action = model.infer_action_scheduler.step(pred, step_delta, latents_action)
    return {"action": latents_action.detach().to(device="cpu", dtype=torch.float32),
            "vae_latents": first_frame_vae_latents, "dino_latents": first_frame_dino_latents}


def benchmark_inputs(model, batch):
    """The official benchmark's inputs (scripts/benchmark_action_chunk_latency.py build_inputs), on
    the device in the model's dtype; with CAIR also the prompts and a random DINO history."""
    g = torch.Generator(device="cpu").manual_seed(20260721)
    image = torch.rand((batch, 3, S["H"], S["W"]), generator=g, dtype=torch.float32).mul(2.0).sub(1.0)
    context = torch.randn((batch, S["text_len"], int(model.text_dim)), generator=g, dtype=torch.float32)
    context_mask = torch.ones((batch, S["text_len"]), dtype=torch.bool)
    proprio = torch.zeros((batch, int(model.proprio_dim)), dtype=torch.float32)
    to = dict(device=model.device, dtype=model.torch_dtype)
    cair = None
    if getattr(model, "semantic_history_encoder", None) is not None:
        history = torch.randn((batch, S["dino_embed"], len(S["history_offsets"]), S["H"] // 16, S["W"] // 16),
                              generator=g, dtype=torch.float32)
        cair = ([ARGS.cair_prompt] * batch, history.to(**to))
    return image.to(**to), context.to(**to), context_mask.to(device=model.device), proprio.to(**to), cair


def summarize(values):
    values = list(values)
    if not values:
        return None
    ordered = sorted(values)
    return {"mean": statistics.mean(values), "median": statistics.median(values),
            "p90": ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))], "min": ordered[0]}


def official_call(model, batch, mode):
    """The timed call: infer_action (batch 1), N infer_action calls, or batched_infer_action."""
    image, context, context_mask, proprio, cair = benchmark_inputs(model, batch)
    seeds = [ARGS.seed + i for i in range(batch)]
    steps, horizon = S["num_inference_steps"], S["horizon"]

    def one(i):
        extra = {} if cair is None else {"semantic_prompt": cair[0][i], "history_dino_latents": cair[1][i:i + 1]}
        return model.infer_action(
            prompt=None, input_image=image[i:i + 1], action_horizon=horizon, proprio=proprio[i:i + 1],
            context=context[i:i + 1], context_mask=context_mask[i:i + 1], text_cfg_scale=1.0,
            num_inference_steps=steps, seed=seeds[i], rand_device="cpu", tiled=False, use_static_kv_cache=True,
            **extra)

    if mode == "infer_action":
        return lambda: one(0)
    if mode == "sequential":
        return lambda: [one(i) for i in range(batch)]
    return lambda: batched_infer_action(model, image, proprio, context, context_mask, seeds, steps, cair)


def time_official(model, timer, batch, mode):
    run = official_call(model, batch, mode)
    for i in range(ARGS.warmup):
        run()
    if DEVICE.type == "cuda":
        torch.cuda.reset_peak_memory_stats(DEVICE)
    totals, stages = [], {}
    for i in range(ARGS.iters):
        timer.reset()
        sync()
        t0 = time.perf_counter()
        run()
        sync()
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
    out = {"side": "official-python", "mode": mode, "batch": batch, "iters": ARGS.iters, "warmup": ARGS.warmup,
           "device": str(DEVICE), "dtype": ARGS.dtype, "cuda_synchronized": DEVICE.type == "cuda",
           "threads": torch.get_num_threads(), "num_inference_steps": S["num_inference_steps"],
           "action_horizon": S["horizon"], "static_cache": True,
           "cair": getattr(model, "semantic_history_encoder", None) is not None, "stages_ms": stages_ms,
           "mean_ms_per_action_chunk": stages_ms["total"]["mean"], "median_ms_per_action_chunk": med,
           "chunks_per_second": 1000.0 * batch / med if med > 0 else 0.0, "latencies_ms": totals}
    if DEVICE.type == "cuda":
        out["peak_memory_bytes"] = torch.cuda.max_memory_allocated(DEVICE)
    return out


def time_official_or_error(model, timer, batch, mode):
    """time_official, or {"error": ...} when the batch fails (out of device memory at a large
    batch, say), so that the other batch sizes still run."""
    try:
        return time_official(model, timer, batch, mode)
    except Exception as e:  # noqa: BLE001  (recorded in the JSON; the next batch size runs)
        log(f"official {mode} at batch {batch} failed: {type(e).__name__}: {str(e)[:500]}")
        gc.collect()
        if DEVICE.type == "cuda":
            torch.cuda.empty_cache()
        return {"side": "official-python", "mode": mode, "batch": batch, "device": str(DEVICE),
                "dtype": ARGS.dtype, "error": f"{type(e).__name__}: {str(e)[:2000]}"}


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
    s = S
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
            prompt=None, input_image=image[i:i + 1], action_horizon=S["horizon"], proprio=state[i:i + 1],
            context=context[i:i + 1], context_mask=context_mask[i:i + 1], num_inference_steps=S["num_inference_steps"],
            seed=int(seeds[i]), rand_device="cpu", tiled=False, use_static_kv_cache=True)["action"])
    single = torch.stack(single)
    uncached = model.infer_action(
        prompt=None, input_image=image[:1], action_horizon=S["horizon"], proprio=state[:1], context=context[:1],
        context_mask=context_mask[:1], num_inference_steps=S["num_inference_steps"], seed=int(seeds[0]),
        rand_device="cpu", tiled=False, use_static_kv_cache=False)["action"]
    batched = batched_infer_action(model, image, state, context, context_mask, seeds.tolist(),
                                   S["num_inference_steps"])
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
                                         S["num_inference_steps"])["action"]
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


def build_model(off, notes):
    """The official model of S on DEVICE in DTYPE. When CAIR cannot be built (no Qwen3-VL in the
    installed transformers, say), builds it without CAIR and records why in `notes`."""
    t0 = time.perf_counter()
    try:
        model, text_encoder, built = bom.build_official_model(off, S, ARGS.seed, DEVICE, DTYPE,
                                                              perturb=not ARGS.no_export)
    except Exception as e:  # noqa: BLE001  (only the CAIR part may fail over to the model without it)
        if not S["cair"]:
            raise
        notes["cair_error"] = f"{type(e).__name__}: {e}"
        log(f"CAIR could not be built ({notes['cair_error']}); building the official model without CAIR")
        S["cair"] = None
        gc.collect()
        if DEVICE.type == "cuda":
            torch.cuda.empty_cache()
        model, text_encoder, built = bom.build_official_model(off, S, ARGS.seed, DEVICE, DTYPE,
                                                              perturb=not ARGS.no_export)
    notes.update(built)
    notes["build_s"] = time.perf_counter() - t0
    n = sum(p.numel() for p in model.parameters())
    log(f"built FastWAMVAEDinoMoT (WanVideoDiT + DinoVideoDiT + ActionDiT in MoT, WanVideoVAE38, DinoVideoEncoder, "
        f"{'CAIR' if S['cair'] else 'no CAIR'}; {n / 1e6:.1f}M parameters) on {DEVICE} in {ARGS.dtype} "
        f"in {notes['build_s']:.1f} s")
    notes["parameters"] = n
    return model, text_encoder


def write_json(path, value):
    path.write_text(json.dumps(value, indent=2) + "\n")


def run_timing(model, out_dir, model_dir, batches, summary):
    """Times every batch size (and the C++ side on the exported model) --rounds times; writes
    official_b<N>.json (cxx_b<N>.json) as each finishes and the median round's at the end."""
    timer = StageTimer(model)
    rounds = {}  # batch -> list of per-round entries
    def key(e):  # A batch that failed sorts last.
        return e["official"]["stages_ms"]["total"]["median"] if "stages_ms" in e["official"] else math.inf

    for rnd in range(ARGS.rounds):
        for b in batches:
            modes = ["infer_action"] if b == 1 else (["batched"] + (["sequential"] if ARGS.sequential else []))
            entry = {}
            for mode in modes:
                log(f"round {rnd + 1}/{ARGS.rounds}: timing official {mode} at batch {b} "
                    f"({ARGS.warmup} warm-up + {ARGS.iters} timed)")
                entry["official" if mode != "sequential" else "official_sequential"] = \
                    time_official_or_error(model, timer, b, mode)
            if ARGS.cxx_bench:
                entry["cxx"] = run_cxx_bench(model_dir, b)
            rounds.setdefault(b, []).append(entry)
            write_json(out_dir / f"official_b{b}.json", entry["official"])
            summary["results"].setdefault(str(b), entry)
            write_json(out_dir / "summary.json", summary)
    for b, entries in rounds.items():
        # One round: that round's numbers. Several (alternating Python and C++ runs, which evens
        # out a shared machine's load): the round with the median official total.
        entry = dict(sorted(entries, key=key)[(len(entries) - 1) // 2])
        for side in ("official", "official_sequential", "cxx"):
            if side in entry:
                suffix = {"official": "", "official_sequential": "_sequential", "cxx": ""}[side]
                name = ("cxx" if side == "cxx" else "official") + f"_b{b}{suffix}.json"
                write_json(out_dir / name, entry[side])
        off_meds = [key(e) for e in entries if "stages_ms" in e["official"]]
        cxx_meds = [e["cxx"]["stages_ms"]["total"]["median"] for e in entries if "stages_ms" in e.get("cxx", {})]
        if cxx_meds and off_meds:
            entry["ratio_official_over_cxx"] = statistics.median(off_meds) / statistics.median(cxx_meds)
        if len(entries) > 1:
            entry["rounds"] = {"official_total_medians_ms": off_meds, "cxx_total_medians_ms": cxx_meds}
        summary["results"][str(b)] = entry


def print_table(summary, out_dir):
    print("\n=== official Python" + (" vs stwam-serve C++" if ARGS.cxx_bench else "") +
          f" (median ms per call; {DEVICE}, {ARGS.dtype}) ===")
    print(f"threads={ARGS.threads} OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')} "
          f"iters={ARGS.iters} warmup={ARGS.warmup}")
    for b, e in summary["results"].items():
        if "error" in e["official"]:
            print(f"batch {b}: official FAILED: {e['official']['error'][:200]}")
            continue
        o = e["official"]["stages_ms"]
        line = f"batch {b}: official {o['total']['median']:.1f} ms ("
        line += ", ".join(f"{k} {o[k]['median']:.1f}" for k in ("vae", "dino", "vlm", "cair", "prefill", "denoise",
                                                                 "other") if k in o)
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


def describe_official_config():
    what = ("built from its classes FastWAMVAEDinoMoT(WanVideoDiT, DinoVideoDiT, ActionDiT, MoT, WanVideoVAE38, "
            "DinoVideoEncoder/_DinoViT" + (", QwenDINOHistoryActionAdapter with a random Qwen3-VL)" if S["cair"]
                                          else "), no CAIR"))
    if CONFIG is None:
        return "none: the official repo has no demo/tiny config (configs/model/*.yaml are paper-sized); " + what
    return f"our {ARGS.preset or ARGS.config} config.json (sizes mapped by scripts/bench_official_model.py); " + what


def keep_freed_memory():
    """The glibc malloc setting of model/cpu_threads.cc (ConfigureCpuThreads), in this process."""
    if ARGS.malloc != "keep":
        return "glibc defaults"
    if any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")) or \
            "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", ""):
        return "as the environment set it"
    import ctypes
    libc = ctypes.CDLL("libc.so.6")
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    if libc.mallopt(m_mmap_threshold, 32 << 20) != 1:
        return "glibc defaults (mallopt refused)"
    libc.mallopt(m_trim_threshold, 1 << 30)
    return "keeps freed blocks up to 32 MiB"


def main():
    out_dir = Path(ARGS.out).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    model_dir = out_dir / "model"
    batches = [int(b) for b in str(ARGS.batch).split(",") if b.strip()]
    torch.set_num_threads(ARGS.threads)
    malloc = keep_freed_memory()
    off = import_official(ARGS.official_dir)
    prov = official_provenance(ARGS.official_dir)
    log(f"official code: {prov['path']} (commit {prov['commit'] or 'unknown'}, wan22 sha256 "
        f"{prov['src_fastwam_models_wan22_sha256'][:12]})")
    log("shims: " + ("; ".join(SHIMS) if SHIMS else "none needed"))
    log(f"torch {torch.__version__}, threads {torch.get_num_threads()}, OPENBLAS_NUM_THREADS="
        f"{os.environ.get('OPENBLAS_NUM_THREADS')}, BLAS {loaded_blas()}, malloc {malloc}")
    if ARGS.no_export:
        log("--no_export: built on the device and timed only (no model directory, parity or C++ runs)")
    else:
        log(f"C++ side: stwam-bench {ARGS.cxx_bench or '(not run: not built or --cxx_bench=none)'}, "
            f"stwam-act {ARGS.cxx_act or '(not run: not built or --cxx_act=none)'}")
    if CONFIG is not None:
        write_json(out_dir / "stwam_config.json", CONFIG)
    notes = {}
    model, text_encoder = build_model(off, notes)
    summary = {"official": prov, "official_config": describe_official_config(), "shims": SHIMS, "sizes": S,
               "device": str(DEVICE), "dtype": ARGS.dtype, "build": notes,
               "device_name": torch.cuda.get_device_name(DEVICE) if DEVICE.type == "cuda" else None,
               "torch": torch.__version__, "torch_cuda": getattr(torch.version, "cuda", None),
               "threads": ARGS.threads, "blas_threads_env": os.environ.get("OPENBLAS_NUM_THREADS"), "malloc": malloc,
               "blas": loaded_blas(), "iters": ARGS.iters, "warmup": ARGS.warmup, "seed": ARGS.seed, "results": {}}
    if not ARGS.no_export:
        bom.export_model_dir(model, text_encoder, S, model_dir, save_safetensors,
                             REPO_ROOT / "models" / "default" / "spiece.model", log)
        summary["model_dir"] = str(model_dir)
    if ARGS.export_only:
        write_json(out_dir / "summary.json", summary)
        return
    if not ARGS.no_parity and not ARGS.no_export:
        summary["parity"] = parity(model, out_dir, model_dir)
    if not ARGS.parity_only:
        run_timing(model, out_dir, model_dir, batches, summary)
    write_json(out_dir / "summary.json", summary)
    print_table(summary, out_dir)


if __name__ == "__main__":
    main()
