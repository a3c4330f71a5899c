"""The official ST-WAM model built from its classes at a given size, for scripts/bench-official.py.

Sizes come either from bench-official.py's size flags (the "official demo size") or from one of our
config.json files (model/config.h; `stwam-bench --preset=NAME --print_config` writes a preset's), so
that the official code and stwam-bench run the same configuration. The model is built directly on
the target device: each part is constructed there in float32 (what the official constructors
compute their tables in) and cast to the target dtype right away, so a paper-size model never
exists in float32 on the CPU.

With CAIR (`cair.enabled` in the config) the official QwenDINOHistoryActionAdapter is built with a
random Qwen3-VL from the installed transformers (its Qwen3VLConfig at our `vlm` sizes) and a
stand-in processor (SyntheticQwenProcessor): the real Qwen2VLImageProcessor at the config's pixel
bounds, and byte-level token ids as our random models' test tokenizer uses, since no tokenizer files
can be downloaded. Every official method runs unchanged.
"""

import contextlib
import json
import math
import re
import shutil
import sys
from pathlib import Path

import torch

# Token ids of the project's byte-level test tokenizer (model/encoders/bpe_tokenizer.cc,
# ByteLevelTestTokenizerJson): bytes 0-255, then the chat and vision special tokens.
QWEN_SPECIAL_IDS = {"<|endoftext|>": 256, "<|im_start|>": 257, "<|im_end|>": 258, "<|vision_start|>": 259,
                    "<|vision_end|>": 260, "<|image_pad|>": 261}
QWEN_VIDEO_PAD_ID = 262  # In the config only; no video is passed.


def sizes_from_flags(a):
    """The size dict from bench-official.py's size flags (defaults: the official demo size)."""
    return dict(
        name="stwam-official-demo", preset="official-demo", H=a.view, W=2 * a.view, view=a.view, layers=a.layers,
        heads=a.heads, head_dim=a.head_dim, freq_dim=a.freq_dim, eps=1e-6, text_dim=a.text_dim, text_len=a.text_len,
        video=(a.video_hidden, a.ffn_mult * a.video_hidden), dino=(a.dino_hidden, a.ffn_mult * a.dino_hidden),
        action=(a.action_hidden, a.ffn_mult * a.action_hidden), vae_dim=a.vae_dim, dino_embed=a.dino_embed,
        dino_heads=a.dino_heads, dino_layers=a.dino_layers, dino_registers=4, dino_mlp_ratio=4.0,
        action_dim=a.action_dim, state_dim=a.state_dim, horizon=a.horizon, num_inference_steps=a.num_inference_steps,
        sigma_shift=5.0, history_offsets=[-24, -16, -8, -1], cair=None)


def _require(ok, what):
    if not ok:
        raise ValueError(f"config not representable by the official classes: {what}")


def sizes_from_config(c):
    """The size dict from our config.json (a dict). Raises ValueError for what the official
    architecture fixes differently (VAE layout, patch sizes, RoPE bases)."""
    m, v, d = c["mot"], c["vae"], c["dino"]
    _require(list(m["video"]["patch_size"]) == [1, 2, 2], "mot.video.patch_size must be [1, 2, 2]")
    _require(list(m["dino"]["patch_size"]) == [1, 1, 1], "mot.dino.patch_size must be [1, 1, 1]")
    _require(v["z_dim"] == 48 and list(v["dim_mult"]) == [1, 2, 4, 4] and v["num_res_blocks"] == 2
             and list(v["temporal_downsample"]) == [False, True, True], "the Wan2.2 VAE38 layout")
    _require(d["patch_size"] == 16 and float(m["rope_theta"]) == 10000.0 and float(d["rope_theta"]) == 100.0,
             "DINO patch 16, RoPE bases 10000 (MoT) and 100 (DINO)")
    s = dict(
        name=c.get("name", ""), preset=c.get("preset", ""), H=c["image_height"], W=c["image_width"],
        layers=m["num_layers"], heads=m["num_heads"], head_dim=m["head_dim"], freq_dim=m["freq_dim"], eps=m["eps"],
        text_dim=m["text_dim"], text_len=c["text"]["max_length"],
        video=(m["video"]["hidden_dim"], m["video"]["ffn_dim"]), dino=(m["dino"]["hidden_dim"], m["dino"]["ffn_dim"]),
        action=(m["action"]["hidden_dim"], m["action"]["ffn_dim"]), vae_dim=v["base_dim"], dino_embed=d["embed_dim"],
        dino_heads=d["num_heads"], dino_layers=d["num_layers"], dino_registers=d["num_register_tokens"],
        dino_mlp_ratio=d["mlp_ratio"], action_dim=c["action_dim"], state_dim=c["state_dim"],
        horizon=c["action_horizon"], num_inference_steps=c["num_inference_steps"], sigma_shift=c["sigma_shift"],
        history_offsets=list(c["history_offsets"]), cair=None)
    if c.get("cair", {}).get("enabled", True):
        cair, vlm = c["cair"], c["vlm"]
        _require(not vlm.get("hf_dir"), "vlm.hf_dir (a downloaded Qwen3-VL) is not used here")
        s["cair"] = {k: cair[k] for k in ("vlm_dim", "resampler_dim", "num_heads", "num_layers", "num_output_tokens")}
        s["cair"]["vlm"] = dict(vlm)
    return s


def load_config(path):
    return json.loads(Path(path).read_text())


@torch.no_grad()
def randomize(module, generator):
    """Deterministic random weights: every parameter perturbed (like the parity fixtures), so a
    dropped bias, norm weight or LayerScale would show; constant inits get +-0.2 noise. The noise
    is drawn on the CPU, so the weights do not depend on the device."""
    for name, p in module.named_parameters():
        noise = torch.randn(p.shape, generator=generator, dtype=torch.float32).to(device=p.device, dtype=p.dtype)
        if "layer_scale" in name:
            p.copy_(0.3 + 0.1 * noise)
            continue
        std = float(p.float().std()) if p.numel() > 1 else 0.0
        if not math.isfinite(std) or std < 1e-6:
            std = 0.2
        p.add_(std * noise)


def on_device(device):
    """Context in which factory calls allocate on `device` (torch >= 2.0); the CPU needs none."""
    if device.type == "cpu":
        return contextlib.nullcontext()
    if not hasattr(torch, "set_default_device"):
        raise RuntimeError(f"torch {torch.__version__} cannot build on {device} (needs torch >= 2.0)")
    return device


def _experts(off, s, dtype):
    common = dict(num_heads=s["heads"], attn_head_dim=s["head_dim"], num_layers=s["layers"], eps=s["eps"],
                  freq_dim=s["freq_dim"], text_dim=s["text_dim"])
    video = off.WanVideoDiT(
        hidden_dim=s["video"][0], in_dim=48, ffn_dim=s["video"][1], out_dim=48, patch_size=(1, 2, 2),
        has_image_input=False, seperated_timestep=True, require_vae_embedding=False, require_clip_embedding=False,
        fuse_vae_embedding_in_latents=True, video_attention_mask_mode="first_frame_causal", action_conditioned=False,
        action_dim=s["action_dim"], action_group_causal_mask_mode="group_diagonal", use_gradient_checkpointing=False,
        **common).to(dtype)
    dino_expert = off.DinoVideoDiT(
        hidden_dim=s["dino"][0], dino_dim=s["dino_embed"], ffn_dim=s["dino"][1],
        video_attention_mask_mode="first_frame_causal", use_gradient_checkpointing=False, latent_patch_size=(1, 1, 1),
        latent_patch_mode="flat", latent_num_views=1, output_patch_space="dense", **common).to(dtype)
    action = off.ActionDiT(hidden_dim=s["action"][0], action_dim=s["action_dim"], ffn_dim=s["action"][1],
                           use_gradient_checkpointing=False, **common).to(dtype)
    return video, dino_expert, action


def _vae(off, s, dtype):
    # Wan2.2 VAE (z_dim 48) with encoder base dim vae_dim. Its decoder never runs on the action
    # path; build it at base dim 32 rather than the default 256 (same modules, far fewer weights).
    orig_decoder = off.wan_video_vae.Decoder3d_38
    off.wan_video_vae.Decoder3d_38 = lambda dim, *a, **k: orig_decoder(32, *a, **k)
    try:
        return off.wan_video_vae.WanVideoVAE38(z_dim=48, dim=s["vae_dim"]).to(dtype)
    finally:
        off.wan_video_vae.Decoder3d_38 = orig_decoder


def build_official_model(off, s, seed, device=torch.device("cpu"), dtype=torch.float32, perturb=True):
    """FastWAMVAEDinoMoT(WanVideoDiT, DinoVideoDiT, ActionDiT in MoT, WanVideoVAE38, DinoVideoEncoder
    with a _DinoViT backbone, CAIR when s["cair"]) on `device` in `dtype`, and a random official
    WanTextEncoder (float32, on the CPU; only the export uses it). `perturb` adds randomize() noise
    (the export and parity need it; timing does not). Returns (model, text_encoder, notes)."""
    torch.manual_seed(seed)
    notes = {}
    with on_device(device):
        video, dino_expert, action = _experts(off, s, dtype)
        mot = off.MoT(mixtures={"video": video, "dino": dino_expert, "action": action}, mot_checkpoint_mixed_attn=False)
        vae = _vae(off, s, dtype)
        dino_encoder = off.DinoVideoEncoder(
            model_name="dinov3-vits16-timm", model_path=None, input_resolution=(s["H"], s["W"]), patch_size=16,
            feature_dim=s["dino_embed"], use_cls_token=False, normalize_features=False, encode_microbatch_size=144)
        backbone = off.DinoViT(image_size=s["H"], patch_size=16, embed_dim=s["dino_embed"], num_heads=s["dino_heads"],
                               num_layers=s["dino_layers"], mlp_ratio=s["dino_mlp_ratio"],
                               num_register_tokens=s["dino_registers"], layer_scale_init=1e-5).to(dtype)
        adapter = None
        if s["cair"]:
            adapter = build_cair_adapter(off, s, device, dtype)
            notes["cair"] = "official QwenDINOHistoryActionAdapter, random Qwen3-VL (transformers), synthetic processor"
    text_encoder = None
    if perturb:
        text_encoder = off.WanTextEncoder(vocab=512, dim=s["text_dim"], dim_attn=s["text_dim"],
                                          dim_ffn=2 * s["text_dim"], num_heads=4, num_layers=2, num_buckets=32,
                                          shared_pos=False, dropout=0.0)
        g = torch.Generator().manual_seed(seed + 1)
        for m in (mot, vae.model.encoder, vae.model.conv1, backbone, text_encoder):
            randomize(m, g)
    backbone.eval().requires_grad_(False)
    dino_encoder.backbone = backbone
    dino_encoder._loaded = True  # what DinoVideoEncoder.load_backbone sets after loading a file
    semantic = ({"enabled": True, "source": "dino", "use_history": True, "history_offsets": s["history_offsets"],
                 "injection_mode": "action_context_after_proprio"} if adapter is not None else None)
    with on_device(device):
        model = off.FastWAMVAEDinoMoT(
            video_expert=video, dino_video_expert=dino_expert, action_expert=action, mot=mot, vae=vae,
            dino_encoder=dino_encoder, semantic_history_encoder=adapter, semantic_history_config=semantic,
            text_encoder=None, tokenizer=None, text_dim=s["text_dim"], proprio_dim=s["state_dim"], device=str(device),
            torch_dtype=dtype, action_infer_shift=s["sigma_shift"])
    if perturb:
        randomize(model.proprio_encoder, g)
    model.eval().requires_grad_(False)
    return model, text_encoder, notes


# ----------------------------------------------------------------------------------------------
# CAIR: the official adapter around a random Qwen3-VL
# ----------------------------------------------------------------------------------------------
def qwen3_vl_config_dict(v):
    """A Hugging Face Qwen3-VL config.json (hub layout) for our VlmConfig fields `v`."""
    return {
        "architectures": ["Qwen3VLForConditionalGeneration"], "model_type": "qwen3_vl",
        "image_token_id": QWEN_SPECIAL_IDS["<|image_pad|>"], "video_token_id": QWEN_VIDEO_PAD_ID,
        "vision_start_token_id": QWEN_SPECIAL_IDS["<|vision_start|>"],
        "vision_end_token_id": QWEN_SPECIAL_IDS["<|vision_end|>"], "tie_word_embeddings": True,
        "text_config": {
            "model_type": "qwen3_vl_text", "vocab_size": v["vocab_size"], "hidden_size": v["hidden_dim"],
            "intermediate_size": v["ffn_dim"], "num_hidden_layers": v["num_layers"],
            "num_attention_heads": v["num_heads"], "num_key_value_heads": v["num_kv_heads"], "head_dim": v["head_dim"],
            "hidden_act": "silu", "rms_norm_eps": v["eps"], "rope_theta": v["rope_theta"],
            "rope_scaling": {"rope_type": "default", "mrope_section": list(v["mrope_section"]),
                             "mrope_interleaved": True},
            "max_position_embeddings": 32768, "attention_bias": False, "attention_dropout": 0.0,
            "tie_word_embeddings": True, "bos_token_id": 256, "eos_token_id": 258},
        "vision_config": {
            "model_type": "qwen3_vl", "depth": v["vision_layers"], "hidden_size": v["vision_dim"],
            "intermediate_size": v["vision_ffn_dim"], "num_heads": v["vision_heads"], "patch_size": v["patch_size"],
            "temporal_patch_size": v["temporal_patch_size"], "spatial_merge_size": v["spatial_merge_size"],
            "num_position_embeddings": v["num_position_embeddings"],
            "deepstack_visual_indexes": list(v["deepstack_layers"]), "out_hidden_size": v["hidden_dim"],
            "in_channels": 3, "hidden_act": "gelu_pytorch_tanh"},
    }


def random_qwen3_vl(transformers, v, dtype):
    """Qwen3VLForConditionalGeneration with transformers' own random init at our sizes, in `dtype`,
    on the current default device."""
    config = transformers.Qwen3VLConfig(**qwen3_vl_config_dict(v))
    cls = transformers.Qwen3VLForConditionalGeneration
    if not hasattr(torch.nn.functional, "scaled_dot_product_attention") or torch.__version__ < "2":
        config._attn_implementation = "eager"
    for kwargs in ({"dtype": dtype}, {"torch_dtype": dtype}):
        try:
            return cls._from_config(config, **kwargs).eval()
        except TypeError:
            continue
    return cls(config).to(dtype).eval()


class SyntheticQwenProcessor:
    """Stands in for AutoProcessor.from_pretrained(<Qwen3-VL>): the real Qwen2VLImageProcessor of
    transformers at the config's pixel bounds, and the chat template tokenised to byte ids plus the
    special ids above (the token count of our byte-level test tokenizer, up to its ten merges)."""

    def __init__(self, transformers, v):
        bounds = {"shortest_edge": int(v["min_pixels"]), "longest_edge": int(v["max_pixels"])}
        kw = dict(patch_size=v["patch_size"], temporal_patch_size=v["temporal_patch_size"],
                  merge_size=v["spatial_merge_size"], image_mean=[0.5] * 3, image_std=[0.5] * 3)
        try:
            self.image_processor = transformers.Qwen2VLImageProcessor(size=bounds, **kw)
        except (TypeError, ValueError):
            self.image_processor = transformers.Qwen2VLImageProcessor(
                min_pixels=bounds["shortest_edge"], max_pixels=bounds["longest_edge"], **kw)
        self.merge = int(v["spatial_merge_size"])
        self.with_token_types = False  # Set when the model's forward takes mm_token_type_ids (transformers 5).

    def apply_chat_template(self, messages, tokenize=False, add_generation_prompt=True):
        content = ""
        for part in messages[0]["content"]:
            content += "<|vision_start|><|image_pad|><|vision_end|>" if part["type"] == "image" else part["text"]
        return "<|im_start|>user\n" + content + "<|im_end|>\n" + ("<|im_start|>assistant\n" if add_generation_prompt
                                                                   else "")

    def _ids(self, text, grid):
        pads = int(grid.prod()) // (self.merge * self.merge)
        ids = []
        for piece in re.split(r"(<\|[a-z_]+\|>)", text):
            if piece in QWEN_SPECIAL_IDS:
                ids += [QWEN_SPECIAL_IDS[piece]] * (pads if piece == "<|image_pad|>" else 1)
            else:
                ids += list(piece.encode("utf-8"))
        return ids

    def __call__(self, text, images, padding=True, return_tensors="pt"):
        out = self.image_processor(images=images, return_tensors="pt")
        grid = out["image_grid_thw"]
        rows = [self._ids(t, grid[i]) for i, t in enumerate(text)]
        width = max(len(r) for r in rows)
        input_ids = torch.full((len(rows), width), QWEN_SPECIAL_IDS["<|endoftext|>"], dtype=torch.long)
        mask = torch.zeros((len(rows), width), dtype=torch.long)
        for i, r in enumerate(rows):  # Left padding, as Qwen3-VL's processor pads for generation.
            input_ids[i, width - len(r):] = torch.tensor(r)
            mask[i, width - len(r):] = 1
        result = {"input_ids": input_ids, "attention_mask": mask, "pixel_values": out["pixel_values"],
                  "image_grid_thw": grid}
        if self.with_token_types:
            result["mm_token_type_ids"] = (input_ids == QWEN_SPECIAL_IDS["<|image_pad|>"]).long()
        return result


def build_cair_adapter(off, s, device, dtype):
    """The official QwenDINOHistoryActionAdapter with its two loaders (AutoProcessor / Qwen3-VL
    from_pretrained, which need downloaded files) replaced for the construction only."""
    import inspect

    import transformers
    if not hasattr(transformers, "Qwen3VLForConditionalGeneration"):
        raise RuntimeError(f"transformers {getattr(transformers, '__version__', '?')} has no Qwen3-VL")
    v, cair = s["cair"]["vlm"], s["cair"]
    cls = off.QwenAdapter
    loaders = cls._load_processor, cls._load_vlm_model
    cls._load_processor = lambda self, **k: SyntheticQwenProcessor(transformers, v)
    cls._load_vlm_model = lambda self, **k: random_qwen3_vl(transformers, v, dtype)
    try:
        adapter = cls(vlm_model_name_or_path="random Qwen3-VL (scripts/bench_official_model.py)",
                      dino_dim=s["dino_embed"], text_dim=s["text_dim"], history_offsets=s["history_offsets"],
                      num_output_tokens=cair["num_output_tokens"], resampler_dim=cair["resampler_dim"],
                      num_layers=cair["num_layers"], num_heads=cair["num_heads"], dropout=0.0,
                      max_history_frames=len(s["history_offsets"]), use_history=True, vlm_family="qwen3_vl",
                      torch_dtype=dtype, history_source="dino")
    finally:
        cls._load_processor, cls._load_vlm_model = loaders
    adapter.processor.with_token_types = "mm_token_type_ids" in inspect.signature(adapter.vlm_model.forward).parameters
    return adapter.to(device=device, dtype=dtype)


# ----------------------------------------------------------------------------------------------
# Export: a model directory stwam-serve loads (official demo size, no CAIR)
# ----------------------------------------------------------------------------------------------
def cxx_config(s):
    """Our ModelConfig (model/config.h) for the same sizes."""
    v = s["view"]
    return {
        "name": s["name"], "version": "0", "preset": s["preset"],
        "image_height": s["H"], "image_width": s["W"],
        "cameras": [{"name": "front", "width": v, "height": v, "x": 0, "y": 0, "rotate_180": False},
                    {"name": "wrist", "width": v, "height": v, "x": v, "y": 0, "rotate_180": False}],
        "action_dim": s["action_dim"], "state_dim": s["state_dim"], "action_horizon": s["horizon"],
        "normalization": "min_max", "control_hz": 20.0, "replan_steps": min(8, s["horizon"]),
        "history_offsets": s["history_offsets"], "num_inference_steps": s["num_inference_steps"],
        "sigma_shift": s["sigma_shift"], "action_noise_scale": 1.0, "num_train_timesteps": 1000,
        "mot": {
            "num_layers": s["layers"], "num_heads": s["heads"], "head_dim": s["head_dim"], "freq_dim": s["freq_dim"],
            "text_dim": s["text_dim"], "eps": s["eps"], "rope_theta": 10000.0,
            "video": {"hidden_dim": s["video"][0], "ffn_dim": s["video"][1], "in_dim": 48, "out_dim": 48,
                      "patch_size": [1, 2, 2]},
            "dino": {"hidden_dim": s["dino"][0], "ffn_dim": s["dino"][1], "in_dim": s["dino_embed"],
                     "out_dim": s["dino_embed"], "patch_size": [1, 1, 1]},
            "action": {"hidden_dim": s["action"][0], "ffn_dim": s["action"][1], "in_dim": s["action_dim"],
                       "out_dim": s["action_dim"], "patch_size": [1, 1, 1]},
        },
        "dino": {"embed_dim": s["dino_embed"], "num_heads": s["dino_heads"], "num_layers": s["dino_layers"],
                 "patch_size": 16, "num_register_tokens": s["dino_registers"], "mlp_ratio": s["dino_mlp_ratio"],
                 "rope_theta": 100.0, "eps": 1e-6, "weights": "dino.safetensors"},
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


def export_model_dir(model, text_encoder, s, out_dir, save_safetensors, spm, log):
    """Writes config.json, dataset_stats.json, model.pt (the official save_checkpoint),
    dino/vae/umt5 safetensors and spiece.model (copied from `spm`) to out_dir."""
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
    if not spm.is_file():
        sys.exit(f"{spm} is missing (the character-level sentencepiece model with 512 pieces)")
    shutil.copyfile(spm, out_dir / "spiece.model")
    n_mot = sum(p.numel() for p in model.mot.parameters())
    log(f"exported {out_dir}: config.json, dataset_stats.json, model.pt (official save_checkpoint, "
        f"{n_mot / 1e6:.2f}M MoT params), dino.safetensors, vae.safetensors, umt5.safetensors, spiece.model")
