#!/usr/bin/env python3
"""Writes a set of ST-WAM parity fixtures at other sizes and seeds, by running the official code.

The files have the names, tensor names and `config` metadata of the public set
(../shared/fixtures/parity, README.md there), so the C++ parity tests run on them unchanged:

  /usr/bin/python3 tests/tools/gen_parity_fixtures.py --official_dir=/tmp/stwam-official --out=/tmp/parity-b
  STWAM_PARITY_DIR=/tmp/parity-b build/ci/tests/stwam_model_tests --gtest_filter='Parity*'

--official_dir is a checkout of github.com/Thu-WangMX/ST-WAM-Semantic-Temporal-World-Action-Model
(`git --git-dir=<mirror> archive HEAD | tar -x -C /tmp/stwam-official`); nothing of it is copied
here. Its modules run on Debian's python3-torch 1.13 with the shims of tests/tools/official_shims.py
(plain-math scaled_dot_product_attention, an einops subset, import stubs), which change no arithmetic.

Written (the default sizes differ from the public set in every dimension the issue names: layer and
head counts, head dim 24, a 96x64 image (transposed grid), batch 3 where the code allows it, 7 flow
steps at shift 3): scheduler, attention_mask, dino_encoder (io + native and timm weights),
wan_vae_encoder, umt5_encoder, cair, stwam_action_path (io, weights, official save_checkpoint .pt),
training_loss. Not written: qwen3_vl/, which tests/tools/gen_qwen3_vl_fixtures.py makes from Hugging Face
transformers into the same --out folder.
"""

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import official_shims  # noqa: E402  (re-executes under /usr/bin/python3 when torch is missing)

import torch  # noqa: E402


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--official_dir", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--image_hw", default="96,64", help="H,W (multiples of 32)")
    p.add_argument("--steps", type=int, default=7)
    p.add_argument("--shift", type=float, default=3.0)
    p.add_argument("--batch", type=int, default=3)
    return p.parse_args()


ARGS = parse_args()
H, W = (int(v) for v in ARGS.image_hw.split(","))
OUT = Path(ARGS.out)
GEN = torch.Generator().manual_seed(ARGS.seed)

# Sizes (head dim 24 in the DINO ViT, the umT5 encoder, CAIR and the MoT experts).
DINO = dict(embed_dim=72, num_heads=3, num_layers=3, patch_size=16, num_register_tokens=4, mlp_ratio=4.0)
VAE_DIM = 12
T5 = dict(vocab=320, dim=48, dim_attn=48, dim_ffn=80, num_heads=2, num_layers=3, num_buckets=32)
MOT = dict(num_layers=3, num_heads=3, attn_head_dim=24, freq_dim=48, text_dim=48, eps=1e-6)
EXPERTS = dict(video=(72, 144), dino=(48, 96), action=(48, 96))
ACTION_DIM, PROPRIO_DIM, HORIZON = 6, 5, 12
CAIR = dict(d_q=40, resampler_dim=48, num_heads=2, num_resampler_layers=3, num_output_tokens=6,
            history_offsets=[-12, -6, -1])
L_Q = 15
TEXT_LEN, TEXT_VALID = 12, 7


def randn(*shape, dtype=torch.float32):
    return torch.randn(*shape, generator=GEN, dtype=dtype)


@torch.no_grad()
def randomize(module):
    """Every parameter perturbed by its own std (constant inits by 0.2; LayerScale ~0.3), as the
    public fixtures do, so a dropped bias, norm weight or scale shows."""
    for name, p in module.named_parameters():
        noise = randn(*p.shape)
        if "layer_scale" in name:
            p.copy_(0.3 + 0.1 * noise)
            continue
        std = float(p.float().std()) if p.numel() > 1 else 0.0
        p.add_((std if math.isfinite(std) and std > 1e-6 else 0.2) * noise)


def save(name, tensors, config, description, **extra):
    meta = {"config": json.dumps(config), "description": description,
            "generator": "tests/tools/gen_parity_fixtures.py seed %d" % ARGS.seed}
    meta.update({k: json.dumps(v) if not isinstance(v, str) else v for k, v in extra.items()})
    official_shims.save_safetensors(tensors, OUT / name, meta)
    print(f"[gen] {name}: {len(tensors)} tensors", flush=True)


def gen_scheduler(off):
    s = off.Scheduler(num_train_timesteps=1000, shift=ARGS.shift)
    t, d = s.build_inference_schedule(ARGS.steps, torch.device("cpu"), torch.float32)
    u = torch.linspace(1.0, 0.0, ARGS.steps + 1, dtype=torch.float32)
    u64 = torch.linspace(1.0, 0.0, ARGS.steps + 1, dtype=torch.float64)
    grid = torch.linspace(0, 1000, 11, dtype=torch.float32)
    train_u = torch.linspace(0, 1, 11, dtype=torch.float32)
    save("scheduler.io.safetensors", {
        "inference_timesteps": t, "inference_deltas": d, "inference_sigmas": s._phi(u, ARGS.shift),
        "inference_sigmas_f64": s._phi(u64, ARGS.shift), "weight_t_grid": grid,
        "training_weight": s.training_weight(grid), "weight_y_min": torch.tensor([s._y_min], dtype=torch.float64),
        "weight_norm_const": torch.tensor([s._weight_norm_const], dtype=torch.float64), "train_u_grid": train_u,
        "train_t_from_u": (s._phi(train_u, ARGS.shift) * 1000.0).to(torch.float32),
    }, {"shift": ARGS.shift, "steps": ARGS.steps, "weight_grid": 11}, "WanContinuousFlowMatchScheduler")


def gen_attention_mask(off, model):
    cases = {"brief_2cur_3fut": (2, 3, 3, 2, 5), "train_like_vae2_dino5": (2, 2, 5, 4, 7),
             "inference_current_only": (1, 3, 1, 4, 6)}
    tensors, config = {}, {}
    for name, (vae_frames, vae_tpf, dino_frames, dino_tpf, actions) in cases.items():
        mask = model._build_tribranch_attention_mask(vae_frames * vae_tpf, dino_frames * dino_tpf, actions, vae_tpf,
                                                     dino_tpf, torch.device("cpu"))
        tensors[name + ".mask"] = mask
        tensors[name + ".segments"] = torch.tensor(
            [vae_frames * vae_tpf, dino_frames * dino_tpf, actions, vae_tpf, dino_tpf], dtype=torch.int64)
        config[name] = {"action_tokens": actions, "dino_frames": dino_frames, "dino_tokens_per_frame": dino_tpf,
                        "vae_frames": vae_frames, "vae_tokens_per_frame": vae_tpf}
    save("attention_mask.io.safetensors", tensors, config, "FastWAMVAEDinoMoT._build_tribranch_attention_mask")


def to_timm(native, layers):
    """The timm (Eva) naming of a native DINO state dict: fused qkv (k bias zero), gamma_1/2."""
    t = {"cls_token": native["embeddings.cls_token"], "reg_token": native["embeddings.register_tokens"],
         "patch_embed.proj.weight": native["embeddings.patch_embeddings.weight"],
         "patch_embed.proj.bias": native["embeddings.patch_embeddings.bias"],
         "norm.weight": native["norm.weight"], "norm.bias": native["norm.bias"]}
    for i in range(layers):
        n, b = f"layer.{i}.", f"blocks.{i}."
        a = n + "attention."
        t[b + "attn.qkv.weight"] = torch.cat([native[a + "q_proj.weight"], native[a + "k_proj.weight"],
                                              native[a + "v_proj.weight"]])
        qb = native[a + "q_proj.bias"]
        t[b + "attn.qkv.bias"] = torch.cat([qb, torch.zeros_like(qb), native[a + "v_proj.bias"]])
        t[b + "attn.proj.weight"], t[b + "attn.proj.bias"] = native[a + "o_proj.weight"], native[a + "o_proj.bias"]
        for ours, theirs in (("up_proj", "fc1"), ("down_proj", "fc2")):
            for k in ("weight", "bias"):
                t[f"{b}mlp.{theirs}.{k}"] = native[f"{n}mlp.{ours}.{k}"]
        t[b + "gamma_1"], t[b + "gamma_2"] = native[n + "layer_scale1.lambda1"], native[n + "layer_scale2.lambda1"]
        for k in ("norm1.weight", "norm1.bias", "norm2.weight", "norm2.bias"):
            t[b + k] = native[n + k]
    return t


@torch.no_grad()
def gen_dino(off, encoder):
    vit = encoder.backbone
    frames = 2
    video = torch.rand(ARGS.batch, 3, frames, H, W, generator=GEN) * 2 - 1
    flat = video.permute(0, 2, 1, 3, 4).reshape(ARGS.batch * frames, 3, H, W)
    hidden = []
    hooks = [blk.register_forward_hook(lambda m, i, o: hidden.append(o)) for blk in vit.layer]
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    out = vit.forward_features(((flat + 1.0) * 0.5 - mean) / std)
    for h in hooks:
        h.remove()
    final = vit.norm(hidden[-1])
    cos, sin = off.dino_rope(H, W, DINO["patch_size"], DINO["embed_dim"] // DINO["num_heads"], torch.float32,
                             torch.device("cpu"))
    config = dict(DINO, batch=ARGS.batch, frames=frames, image_hw=[H, W], layer_scale_init_in_loader=1e-5,
                  layernorm_eps=1e-6, rope_theta=100.0)
    native = {k: v.detach().clone() for k, v in vit.state_dict().items()}
    save("dino_encoder.weights.safetensors", native, config, "_DinoViT state dict (native naming)")
    save("dino_encoder.timm.weights.safetensors", to_timm(native, DINO["num_layers"]), config, "timm naming")
    save("dino_encoder.io.safetensors", {
        "video": video, "rope_cos": cos, "rope_sin": sin, "hidden_after_each_layer": torch.stack(hidden),
        "final_norm_all_tokens": final, "cls_token_out": out["x_norm_clstoken"],
        "patch_tokens": out["x_norm_patchtokens"], "latents": encoder.encode_video_to_latent(video),
    }, config, "DinoVideoEncoder.encode_video_to_latent")


@torch.no_grad()
def gen_vae(off, vae):
    frames = 5
    image = torch.rand(1, 3, H, W, generator=GEN) * 2 - 1
    video = torch.rand(1, 3, frames, H, W, generator=GEN) * 2 - 1
    zero = [torch.zeros(48), torch.ones(48)]
    state = {k: v for k, v in vae.model.state_dict().items() if k.startswith(("encoder.", "conv1."))}
    config = {"dim": VAE_DIM, "dim_mult": [1, 2, 4, 4], "image_hw": [H, W], "num_res_blocks": 2, "patch_size": 2,
              "spatial_factor": 16, "temperal_downsample": [False, True, True], "temporal_factor": 4,
              "video_frames": frames, "z_dim": 48}
    save("wan_vae_encoder.weights.safetensors", state, config, "Wan2.2 VAE encoder + conv1 (no model. prefix)")
    save("wan_vae_encoder.io.safetensors", {
        "image": image, "image_latents": vae.encode([image[0].unsqueeze(1)], device="cpu"),
        "image_mu_unnormalized": vae.model.encode(image.unsqueeze(2), zero),
        "image_patchified_2x2": off.patchify(image.unsqueeze(2), patch_size=2), "video": video,
        "video_latents": vae.encode([video[0]], device="cpu"), "video_mu_unnormalized": vae.model.encode(video, zero),
        "latents_mean": vae.mean, "latents_std": vae.std,
    }, config, "WanVideoVAE38.encode")


@torch.no_grad()
def gen_umt5(off):
    enc = off.WanTextEncoder(dropout=0.0, shared_pos=False, **T5).eval()
    randomize(enc)
    seq_len, lengths = 24, [5, 17, 24][:ARGS.batch] + [9] * max(0, ARGS.batch - 3)
    ids = torch.zeros(ARGS.batch, seq_len, dtype=torch.int64)
    mask = torch.zeros(ARGS.batch, seq_len, dtype=torch.int64)
    for i, n in enumerate(lengths):
        ids[i, :n - 1] = torch.randint(2, T5["vocab"], (n - 1,), generator=GEN)
        ids[i, n - 1] = 1
        mask[i, :n] = 1
    raw = enc(ids, mask)
    context = raw.clone()
    for i, n in enumerate(lengths):  # FastWAMVAEDinoMoT.encode_prompt's post-processing.
        context[i, n:] = 0
    rel = enc.blocks[0].pos_embedding
    positions = torch.arange(seq_len).unsqueeze(0) - torch.arange(seq_len).unsqueeze(1)
    config = {"dim": T5["dim"], "dim_attn": T5["dim_attn"], "dim_ffn": T5["dim_ffn"], "eos_id": 1, "eps": 1e-6,
              "lengths": lengths, "max_dist": 128, "num_buckets": T5["num_buckets"], "num_heads": T5["num_heads"],
              "num_layers": T5["num_layers"], "pad_id": 0, "seq_len": seq_len, "vocab": T5["vocab"]}
    save("umt5_encoder.weights.safetensors", enc.state_dict(), config, "WanTextEncoder state dict")
    save("umt5_encoder.io.safetensors", {
        "input_ids": ids, "attention_mask": mask, "encoder_output_raw": raw, "context": context,
        "context_mask": torch.ones(ARGS.batch, seq_len, dtype=torch.bool),
        "rel_pos_buckets": rel._relative_position_bucket(positions), "block0_pos_bias": rel(seq_len, seq_len),
    }, config, "WanTextEncoder.forward + encode_prompt zeroing")


def make_adapter(off, dino_dim, text_dim):
    """QwenDINOHistoryActionAdapter with the VLM bypassed (its processor/model loaders stubbed); the
    Qwen hidden states are fed through encode_qwen_hidden, as in the public fixtures."""
    cls = off.QwenAdapter
    saved = (cls._load_processor, cls._load_vlm_model, cls._infer_vlm_hidden_dim)
    cls._load_processor = lambda self, **k: None
    cls._load_vlm_model = lambda self, **k: torch.nn.Module()
    cls._infer_vlm_hidden_dim = staticmethod(lambda model: CAIR["d_q"])
    try:
        adapter = cls(vlm_model_name_or_path="Qwen/Qwen3-VL-4B-Instruct", dino_dim=dino_dim, text_dim=text_dim,
                      history_offsets=CAIR["history_offsets"], num_output_tokens=CAIR["num_output_tokens"],
                      resampler_dim=CAIR["resampler_dim"], num_layers=CAIR["num_resampler_layers"],
                      num_heads=CAIR["num_heads"], torch_dtype=torch.float32)
    finally:
        cls._load_processor, cls._load_vlm_model, cls._infer_vlm_hidden_dim = saved
    randomize(adapter)
    return adapter.eval()


def qwen_standin(batch, lengths):
    hidden = randn(batch, L_Q, CAIR["d_q"])
    mask = torch.zeros(batch, L_Q, dtype=torch.int64)
    for i, n in enumerate(lengths):
        mask[i, :n] = 1
    return hidden, mask


@torch.no_grad()
def gen_cair(off):
    grid = (H // 16, W // 16)
    adapter = make_adapter(off, DINO["embed_dim"], MOT["text_dim"])
    lengths = [L_Q, 9, 4][:ARGS.batch] + [L_Q] * max(0, ARGS.batch - 3)
    hidden, mask = qwen_standin(ARGS.batch, lengths)
    adapter.encode_qwen_hidden = lambda prompts, image: (hidden, mask)
    history = randn(ARGS.batch, DINO["embed_dim"], len(CAIR["history_offsets"]), *grid)
    out = {"qwen_hidden_states": hidden, "qwen_attention_mask": mask, "history_dino_latents": history}
    out["qwen_resampled_tokens"] = adapter._resample_qwen(hidden, mask)
    out["history_tokens"] = adapter._history_tokens(history)
    out["intent_tokens"] = adapter(prompts=["p"] * ARGS.batch, semantic_image=torch.zeros(ARGS.batch, 3, H, W),
                                   history_dino_latents=history)
    config = {"L_q": L_Q, "d_q": CAIR["d_q"], "dino_dim": DINO["embed_dim"], "grid_hw": list(grid),
              "history_offsets": CAIR["history_offsets"], "layernorm_eps": 1e-5,
              "max_history_frames": len(CAIR["history_offsets"]), "num_heads": CAIR["num_heads"],
              "num_output_tokens": CAIR["num_output_tokens"], "num_resampler_layers": CAIR["num_resampler_layers"],
              "qwen_lengths": lengths, "resampler_dim": CAIR["resampler_dim"], "text_dim": MOT["text_dim"]}
    save("cair.weights.safetensors", adapter.adapter_state_dict(), config, "adapter_state_dict")
    save("cair.io.safetensors", out, config, "QwenDINOHistoryActionAdapter.forward, VLM bypassed")


def build_model(off):
    common = dict(num_heads=MOT["num_heads"], attn_head_dim=MOT["attn_head_dim"], num_layers=MOT["num_layers"],
                  eps=MOT["eps"], freq_dim=MOT["freq_dim"], text_dim=MOT["text_dim"])
    video = off.WanVideoDiT(
        hidden_dim=EXPERTS["video"][0], in_dim=48, ffn_dim=EXPERTS["video"][1], out_dim=48, patch_size=(1, 2, 2),
        has_image_input=False, seperated_timestep=True, require_vae_embedding=False, require_clip_embedding=False,
        fuse_vae_embedding_in_latents=True, video_attention_mask_mode="first_frame_causal", action_conditioned=False,
        action_dim=ACTION_DIM, action_group_causal_mask_mode="group_diagonal", use_gradient_checkpointing=False,
        **common)
    dino = off.DinoVideoDiT(
        hidden_dim=EXPERTS["dino"][0], dino_dim=DINO["embed_dim"], ffn_dim=EXPERTS["dino"][1],
        video_attention_mask_mode="first_frame_causal", use_gradient_checkpointing=False, latent_patch_size=(1, 1, 1),
        latent_patch_mode="flat", latent_num_views=1, output_patch_space="dense", **common)
    action = off.ActionDiT(hidden_dim=EXPERTS["action"][0], action_dim=ACTION_DIM, ffn_dim=EXPERTS["action"][1],
                           use_gradient_checkpointing=False, **common)
    mot = off.MoT(mixtures={"video": video, "dino": dino, "action": action}, mot_checkpoint_mixed_attn=False)
    orig = off.wan_video_vae.Decoder3d_38
    off.wan_video_vae.Decoder3d_38 = lambda dim, *a, **k: orig(8, *a, **k)  # never run; keep it small
    try:
        vae = off.wan_video_vae.WanVideoVAE38(z_dim=48, dim=VAE_DIM)
    finally:
        off.wan_video_vae.Decoder3d_38 = orig
    encoder = off.DinoVideoEncoder(model_name="dinov3-vits16-timm", model_path=None, input_resolution=(H, W),
                                   patch_size=16, feature_dim=DINO["embed_dim"], use_cls_token=False,
                                   normalize_features=False, encode_microbatch_size=144)
    vit = off.DinoViT(image_size=H, layer_scale_init=1e-5, **DINO)
    for m in (mot, vae.model.encoder, vae.model.conv1, vit):
        randomize(m)
    encoder.backbone = vit.eval().requires_grad_(False)
    encoder._loaded = True
    adapter = make_adapter(off, DINO["embed_dim"], MOT["text_dim"])
    history_config = {"enabled": True, "injection_mode": "action_context_after_proprio", "vlm_family": "qwen3_vl",
                      "vlm_model_name_or_path": "Qwen/Qwen3-VL-4B-Instruct", "trust_remote_code": True,
                      "freeze_vlm": True, "processor_min_pixels": None, "processor_max_pixels": 100352,
                      "history_offsets": CAIR["history_offsets"], "max_history_frames": len(CAIR["history_offsets"]),
                      "num_output_tokens": CAIR["num_output_tokens"], "resampler_dim": CAIR["resampler_dim"],
                      "num_resampler_layers": CAIR["num_resampler_layers"], "num_heads": CAIR["num_heads"],
                      "dropout": 0.0, "use_history": True, "source": "dino"}
    model = off.FastWAMVAEDinoMoT(
        video_expert=video, dino_video_expert=dino, action_expert=action, mot=mot, vae=vae, dino_encoder=encoder,
        semantic_history_encoder=adapter, semantic_history_config=history_config, text_dim=MOT["text_dim"],
        proprio_dim=PROPRIO_DIM, device="cpu", torch_dtype=torch.float32, action_infer_shift=ARGS.shift,
        action_train_shift=ARGS.shift, video_infer_shift=ARGS.shift, video_train_shift=ARGS.shift)
    randomize(model.proprio_encoder)
    return model.eval().requires_grad_(False)


@torch.no_grad()
def run_action_path(model, inputs, cached, trace):
    """infer_action with thin recording wrappers around the official per-step methods."""
    originals = {}

    def wrap(name, record):
        fn = getattr(model, name)
        originals[name] = fn

        def wrapper(*a, **k):
            out = fn(*a, **k)
            record(a, k, out)
            return out
        setattr(model, name, wrapper)

    def on_step(a, k, out):
        trace.setdefault("step_latents_input", []).append(k["latents_action"].clone())
        trace.setdefault("step_timestep_input", []).append(k["timestep_action"].clone())
        trace.setdefault("step_velocity", []).append(out.clone())
    wrap("_predict_action_noise_with_static_cache" if cached else "_predict_action_noise", on_step)
    wrap("_encode_input_image_latents_tensor", lambda a, k, out: trace.__setitem__("first_frame_vae_latents", out))
    wrap("_encode_single_frame_dino", lambda a, k, out: trace.__setitem__("first_frame_dino_latents", out))
    wrap("_encode_semantic_history_tokens", lambda a, k, out: trace.__setitem__("intent_tokens", out))
    wrap("_prefill_action_static_cache", lambda a, k, out: trace.update(
        static_k=torch.stack([layer["k"][0] for layer in out[0]]).unsqueeze(1),
        static_v=torch.stack([layer["v"][0] for layer in out[0]]).unsqueeze(1),
        static_seq_len=torch.tensor([out[2]], dtype=torch.int64)))
    try:
        result = model.infer_action(
            prompt=None, input_image=inputs["input_image"], action_horizon=HORIZON, proprio=inputs["proprio"],
            context=inputs["context"], context_mask=inputs["context_mask"], num_inference_steps=ARGS.steps,
            seed=int(inputs["noise_seed"][0]), rand_device="cpu", history_dino_latents=inputs["history_dino_latents"],
            semantic_prompt="pick up the black bowl", use_static_kv_cache=cached)
    finally:
        for name, fn in originals.items():
            setattr(model, name, fn)
    return result["action"]


def action_path_config(noise_seed):
    """The `config` metadata of stwam_action_path.* (the layout of the public set)."""
    return {"L_q": L_Q, "action_dim": ACTION_DIM, "action_dit": dict(zip(("hidden_dim", "ffn_dim"), EXPERTS["action"])),
              "action_horizon": HORIZON, "attn_head_dim": MOT["attn_head_dim"],
              "cair": {"d_q": CAIR["d_q"], "history_offsets": CAIR["history_offsets"],
                       "max_history_frames": len(CAIR["history_offsets"]), "num_heads": CAIR["num_heads"],
                       "num_output_tokens": CAIR["num_output_tokens"],
                       "num_resampler_layers": CAIR["num_resampler_layers"], "resampler_dim": CAIR["resampler_dim"]},
              "dino": dict(DINO, image_hw=[H, W]), "dino_dit": {"ffn_dim": EXPERTS["dino"][1],
                                                                 "hidden_dim": EXPERTS["dino"][0],
                                                                 "latent_patch_size": [1, 1, 1]},
              "dtype": "float32", "eps": MOT["eps"], "freq_dim": MOT["freq_dim"], "image_hw": [H, W],
              "noise_seed": noise_seed, "num_heads": MOT["num_heads"],
              "num_layers": MOT["num_layers"], "proprio_dim": PROPRIO_DIM, "shift": ARGS.shift, "steps": ARGS.steps,
              "text_dim": MOT["text_dim"], "text_len": TEXT_LEN, "text_valid": TEXT_VALID, "vae_dim": VAE_DIM,
              "video": {"ffn_dim": EXPERTS["video"][1], "hidden_dim": EXPERTS["video"][0], "in_dim": 48,
                        "out_dim": 48, "patch_size": [1, 2, 2]},
              "video_attention_mask_mode": "first_frame_causal"}


def gen_action_path(off, model):
    adapter = model.semantic_history_encoder
    hidden, mask = qwen_standin(1, [L_Q - 4])
    adapter.encode_qwen_hidden = lambda prompts, image: (hidden, mask)
    context = torch.zeros(1, TEXT_LEN, MOT["text_dim"])
    context[:, :TEXT_VALID] = randn(1, TEXT_VALID, MOT["text_dim"])
    inputs = {"input_image": torch.rand(1, 3, H, W, generator=GEN) * 2 - 1, "proprio": randn(1, PROPRIO_DIM) * 0.5,
              "context": context, "context_mask": torch.ones(1, TEXT_LEN, dtype=torch.bool),
              "history_dino_latents": randn(1, DINO["embed_dim"], len(CAIR["history_offsets"]), H // 16, W // 16),
              "qwen_hidden_states": hidden, "qwen_attention_mask": mask,
              "noise_seed": torch.tensor([4321], dtype=torch.int64)}
    inputs["initial_noise"] = torch.randn(1, HORIZON, ACTION_DIM,
                                          generator=torch.Generator("cpu").manual_seed(int(inputs["noise_seed"][0])))
    cached, uncached = {}, {}
    action = run_action_path(model, inputs, True, cached)
    action_uncached = run_action_path(model, inputs, False, uncached)
    t, d = model.infer_action_scheduler.build_inference_schedule(ARGS.steps, torch.device("cpu"), torch.float32)
    ctx, ctx_mask = model._append_proprio_to_context(inputs["context"], inputs["context_mask"], inputs["proprio"])
    ctx_action, _ = model._append_intent_to_context(ctx, ctx_mask, cached["intent_tokens"])
    stack = lambda xs: torch.stack(xs)  # noqa: E731
    out = dict(inputs)
    out.update({
        "first_frame_vae_latents": cached["first_frame_vae_latents"],
        "first_frame_dino_latents": cached["first_frame_dino_latents"], "intent_tokens": cached["intent_tokens"],
        "context_video_dino": ctx, "context_action": ctx_action, "static_k": cached["static_k"],
        "static_v": cached["static_v"], "static_seq_len": cached["static_seq_len"],
        "infer_attention_mask": torch.ones(1, dtype=torch.bool), "timesteps": t, "deltas": d,
        "step_timestep_input": stack(cached["step_timestep_input"]),
        "step_latents_input": stack(cached["step_latents_input"]), "step_velocity": stack(cached["step_velocity"]),
        "velocity_step0": cached["step_velocity"][0], "action": action, "action_uncached": action_uncached,
        "step_velocity_uncached": stack(uncached["step_velocity"]),
        "velocity_step0_uncached": uncached["step_velocity"][0],
    })
    model.double()
    f64 = {}
    inputs64 = {k: (v.double() if v.is_floating_point() else v) for k, v in inputs.items()}
    adapter.encode_qwen_hidden = lambda prompts, image: (hidden.double(), mask)
    model.torch_dtype = torch.float64
    out["action_f64"] = run_action_path(model, inputs64, True, f64).to(torch.float64)
    out["velocity_step0_f64"] = f64["step_velocity"][0]
    model.float()
    model.torch_dtype = torch.float32
    config = action_path_config(int(inputs["noise_seed"][0]))
    ckpt = OUT / "stwam_action_path.ckpt.pt"
    model.save_checkpoint(str(ckpt))
    payload = torch.load(str(ckpt), map_location="cpu")
    flat, non_tensor = {}, {}
    for key, value in payload.items():
        if isinstance(value, dict) and value and all(torch.is_tensor(v) for v in value.values()):
            flat.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            non_tensor[key] = value
    save("stwam_action_path.weights.safetensors", flat, config, "official save_checkpoint payload, flattened",
         checkpoint_non_tensor_entries=non_tensor)
    save("stwam_action_path.io.safetensors", out, config, "FastWAMVAEDinoMoT.infer_action")
    print(f"[gen] stwam_action_path.ckpt.pt: {ckpt.stat().st_size} bytes", flush=True)


@torch.no_grad()
def gen_training_loss(off, model):
    """One official training_loss call on cached latents, its random draws replaced by recorded ones."""
    b, frames, grid = ARGS.batch, 13, (H // 16, W // 16)  # action_T must split over the 12 transitions
    vae_frames = 1 + (frames - 1) // 4
    sample = {"vae_latents": randn(b, 48, vae_frames, *grid), "dino_latents": randn(b, DINO["embed_dim"], frames, *grid),
              "action": randn(b, HORIZON, ACTION_DIM), "context": randn(b, TEXT_LEN, MOT["text_dim"]),
              "context_mask": torch.ones(b, TEXT_LEN, dtype=torch.bool), "proprio": randn(b, 3, PROPRIO_DIM) * 0.5,
              "action_is_pad": torch.zeros(b, HORIZON, dtype=torch.bool),
              "image_is_pad": torch.zeros(b, frames, dtype=torch.bool),
              "history_dino_latents": randn(b, DINO["embed_dim"], len(CAIR["history_offsets"]), *grid),
              "semantic_image": torch.rand(b, 3, H, W, generator=GEN) * 2 - 1,
              "semantic_prompt": ["pick up the black bowl"] * b}
    pad_from = 7
    sample["context_mask"][1:, 8:] = False
    sample["action_is_pad"][1, -4:] = True
    sample["image_is_pad"][1, pad_from:] = True
    if b > 2:
        sample["image_is_pad"][2, 2:] = True
        sample["action_is_pad"][2, -9:] = True
    lengths = [L_Q, 10, 6][:b] + [L_Q] * max(0, b - 3)
    hidden, mask = qwen_standin(b, lengths)
    model.semantic_history_encoder.encode_qwen_hidden = lambda prompts, image: (hidden, mask)
    t_video = torch.tensor([700.0, 250.0, 42.5] + [500.0] * max(0, b - 3))[:b]
    t_action = torch.tensor([930.5, 120.25, 611.0] + [500.0] * max(0, b - 3))[:b]
    noises = [randn(*sample["vae_latents"].shape), randn(*sample["dino_latents"].shape), randn(*sample["action"].shape)]
    draws_t, draws_n, seen = [t_video, t_action], list(noises), {}
    for sched in (model.train_video_scheduler, model.train_action_scheduler):
        sched.sample_training_t = lambda batch_size, device, dtype: draws_t.pop(0).to(dtype)
    originals = {"randn_like": torch.randn_like}
    torch.randn_like = lambda t, **k: draws_n.pop(0).to(t.dtype)

    def record(obj, name, key):
        fn = getattr(obj, name)
        originals[(id(obj), name)] = (obj, name, fn)

        def wrapper(*a, **k):
            out = fn(*a, **k)
            seen[key] = out
            return out
        setattr(obj, name, wrapper)
    record(model, "build_inputs", "inputs")
    record(model, "_build_tribranch_attention_mask", "attention_mask")
    record(model.video_expert, "post_dit", "pred_vae")
    record(model.dino_video_expert, "post_dit", "pred_dino")
    record(model.action_expert, "post_dit", "pred_action")
    try:
        total, log = model.training_loss(sample)
    finally:
        torch.randn_like = originals.pop("randn_like")
        for obj, name, fn in originals.values():
            setattr(obj, name, fn)
        for sched in (model.train_video_scheduler, model.train_action_scheduler):
            del sched.sample_training_t
    assert not draws_t and not draws_n, "training_loss drew a different number of random tensors"
    lambdas = {"video": model.loss_lambda_video, "dino": model.loss_lambda_dino, "action": model.loss_lambda_action}
    inputs = seen["inputs"]
    out = {k: v for k, v in sample.items() if torch.is_tensor(v)}
    out.update({"qwen_hidden_states": hidden, "qwen_attention_mask": mask, "timestep_video": t_video,
                "timestep_action": t_action, "noise_vae": noises[0], "noise_dino": noises[1],
                "noise_action": noises[2], "context_video_dino": inputs["context_video"],
                "context_action": inputs["context_action"], "attention_mask": seen["attention_mask"],
                "pred_vae": seen["pred_vae"], "pred_dino": seen["pred_dino"], "pred_action": seen["pred_action"],
                "training_weight_video": model.train_video_scheduler.training_weight(t_video),
                "training_weight_action": model.train_action_scheduler.training_weight(t_action),
                "loss_total": total.reshape(1)})
    for name, lam in lambdas.items():
        out[f"loss_{name}_scaled"] = torch.tensor([log[f"loss_{name}"]], dtype=torch.float32)
        out[f"loss_{name}"] = torch.tensor([log[f"loss_{name}"] / lam], dtype=torch.float32)
    config = {"action_len": HORIZON, "action_pad_last": 4, "batch": b, "context_mask_false_from": 8,
              "dino_frames": frames, "image_pad_from": pad_from, "lambda_action": lambdas["action"],
              "lambda_dino": lambdas["dino"], "lambda_video": lambdas["video"],
              "model_weights": "stwam_action_path.weights.safetensors", "proprio_T": 3,
              "qwen_valid_last": lengths[-1], "t_action": t_action.tolist(), "t_video": t_video.tolist()}
    save("training_loss.io.safetensors", out, config, "FastWAMVAEDinoMoT.training_loss on cached latents",
         returned_log_dict=log)


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    off = official_shims.import_official(ARGS.official_dir)
    torch.manual_seed(ARGS.seed)
    model = build_model(off)
    gen_scheduler(off)
    gen_attention_mask(off, model)
    gen_dino(off, model.dino_encoder)
    gen_vae(off, model.vae)
    gen_umt5(off)
    gen_cair(off)
    gen_action_path(off, model)
    gen_training_loss(off, model)
    (OUT / "README.md").write_text(
        "Parity fixtures at other sizes, written by tests/tools/gen_parity_fixtures.py (seed %d, official code "
        "at %s). Layout as ../shared/fixtures/parity/README.md; sizes in each file's `config` metadata.\n"
        % (ARGS.seed, ARGS.official_dir))


if __name__ == "__main__":
    main()
