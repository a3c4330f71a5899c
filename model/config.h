// Hyper-parameters of an ST-WAM model: one plain struct, read from and written to a model
// directory's config.json. Presets cover the paper's configurations and small test/demo sizes.
#pragma once

#include <array>
#include <string>
#include <vector>

namespace stwam {

// One Mixture-of-Transformers expert (Wan-style DiT). All experts of a model share the layer
// count and the attention geometry (num_heads x head_dim), since they attend jointly.
struct ExpertConfig {
  int hidden_dim = 1024;
  int ffn_dim = 4096;
  int in_dim = 0;                          // Latent channels (video 48, DINO 384) or action dim.
  int out_dim = 0;                         // Per-token output channels before unpatchify.
  std::array<int, 3> patch_size{1, 1, 1};  // (t, h, w); video uses (1, 2, 2).
};

struct MoTConfig {
  int num_layers = 30;
  int num_heads = 24;
  int head_dim = 128;
  int freq_dim = 256;   // Sinusoidal timestep embedding width.
  int text_dim = 4096;  // Context token width (umT5 output, proprio token, CAIR tokens).
  double eps = 1e-6;
  double rope_theta = 10000.0;
  ExpertConfig video{3072, 14336, 48, 48, {1, 2, 2}};
  ExpertConfig dino{1024, 4096, 384, 384, {1, 1, 1}};
  ExpertConfig action{1024, 4096, 7, 7, {1, 1, 1}};
};

// DINOv3 ViT (ST-WAM's re-implementation): CLS | registers | patches, RoPE on patches.
struct DinoConfig {
  int embed_dim = 384;
  int num_heads = 6;
  int num_layers = 12;
  int patch_size = 16;
  int num_register_tokens = 4;
  double mlp_ratio = 4.0;
  double rope_theta = 100.0;
  double eps = 1e-6;
  std::string weights = "dino.safetensors";  // Relative to the model directory, or absolute.
};

// Wan2.2 VAE encoder (z_dim 48, 2x2 pixel patchify, 16x spatial / 4x temporal downsampling).
struct VaeConfig {
  int z_dim = 48;
  int base_dim = 160;
  std::vector<int> dim_mult{1, 2, 4, 4};
  int num_res_blocks = 2;
  std::vector<bool> temporal_downsample{false, true, true};
  std::string weights = "vae.safetensors";  // Encoder + conv1 keys, Wan2.2_VAE naming.
};

// umT5 encoder and its sentencepiece tokenizer.
struct TextEncoderConfig {
  int vocab_size = 256384;
  int dim = 4096;
  int dim_attn = 4096;
  int ffn_dim = 10240;
  int num_heads = 64;
  int num_layers = 24;
  int num_buckets = 32;
  int max_distance = 128;
  int max_length = 128;  // Prompts are padded/truncated to this many tokens.
  double eps = 1e-6;
  std::string prompt_template =
      "A video recorded from a robot's point of view executing the following instruction: {task}";
  std::string weights = "umt5.safetensors";
  std::string tokenizer = "spiece.model";  // sentencepiece model.
};

// CAIR: intent tokens from vision-language hidden states and the DINO history.
struct CairConfig {
  bool enabled = true;  // false = the paper's "Dual-Space w/o CAIR" variant.
  int vlm_dim = 2560;   // Hidden width of the vision-language model's final states.
  int resampler_dim = 1024;
  int num_heads = 8;
  int num_layers = 2;
  int num_output_tokens = 8;
  double eps = 1e-5;  // PyTorch LayerNorm default, as in the official adapter.
};

// Qwen3-VL (the frozen vision-language model whose final hidden states CAIR reads): a ViT vision tower
// with 2x2 patch merging and DeepStack features, and a Qwen3 text decoder with interleaved M-RoPE.
// Defaults are Qwen3-VL-4B-Instruct. Weight files use the Hugging Face key names.
struct VlmConfig {
  // Text decoder.
  int vocab_size = 151936;
  int hidden_dim = 2560;
  int ffn_dim = 9728;
  int num_layers = 36;
  int num_heads = 32;
  int num_kv_heads = 8;
  int head_dim = 128;
  double rope_theta = 5000000.0;
  std::vector<int> mrope_section{24, 20, 20};  // Rotary frequency pairs for (t, h, w); sums to head_dim / 2.
  double eps = 1e-6;                           // RMSNorm epsilon (layers, q/k norms, final norm).
  // Vision tower.
  int vision_layers = 24;
  int vision_dim = 1024;
  int vision_ffn_dim = 4096;
  int vision_heads = 16;
  int patch_size = 16;
  int temporal_patch_size = 2;
  int spatial_merge_size = 2;
  int num_position_embeddings = 2304;  // A square grid of learned position embeddings, interpolated.
  std::vector<int> deepstack_layers{5, 11, 17};
  // Image processor (Qwen2-VL smart resize to multiples of patch_size * spatial_merge_size). The
  // defaults are ST-WAM's (processor_max_pixels 100352, the checkpoint's min); 0 = take the value of
  // hf_dir's preprocessor_config.json.
  int min_pixels = 65536;
  int max_pixels = 100352;
  // The hidden state CAIR reads: "last_layer" (the last decoder layer's output before the final
  // RMSNorm, what hidden_states[-1] is in transformers 4.57) or "final_norm" (after it, as in
  // transformers >= 5). See docs/qwen3-vl.md for why "last_layer" is the default.
  std::string hidden_state = "last_layer";
  // A .safetensors file or a Hugging Face shard index (model.safetensors.index.json), and the
  // tokenizer.json; relative to the model directory, or absolute.
  std::string weights = "qwen3-vl/model.safetensors.index.json";
  std::string tokenizer = "qwen3-vl/tokenizer.json";
  // A downloaded Hugging Face Qwen3-VL folder (relative to the model directory, or absolute), empty =
  // none. When set, StwamModel::Load reads the architecture from its config.json and the pixel bounds
  // left at 0 from its preprocessor_config.json (ReadHfQwen3VlConfig), and the weights and tokenizer
  // from the folder; `weights` and `tokenizer` are then ignored and Save writes no VLM files.
  std::string hf_dir;
};

// One camera as it appears in the composite model input (pixels, top-left origin).
struct CameraConfig {
  std::string name;
  int width = 0;
  int height = 0;
  int x = 0;  // Placement inside the composite image.
  int y = 0;
  bool rotate_180 = false;  // LIBERO renders upside down.
};

// Real-time chunking (Black, Galliker, Levine 2025): how the sampler keeps a new chunk consistent
// with the actions that run while it is computed (PolicyQuery::rtc).
struct RtcConfig {
  // Guided RTC: the guidance weight min(beta, ((1-sigma)^2 + sigma^2) / ((1-sigma) sigma)) is clipped
  // at beta (the paper's 5). 0 turns guidance off: the plain sampler, the frozen prefix still returned.
  double beta = 5.0;
  // Training-time RTC (Black et al. 2025, arXiv 2512.05964): 0 = not trained for it; D > 0 = trained
  // with a random delay 0..D per sample, the first d actions given clean (flow time 0) and left out of
  // the loss (stwam-train --rtc_max_delay). Such a model takes a prefix with delay <= D by conditioning
  // alone, without the backward pass of guided RTC; larger delays fall back to guidance.
  int training_max_delay = 0;
};

struct ModelConfig {
  std::string name = "stwam";
  std::string version = "0";
  std::string preset;  // Which preset this came from, informational.

  // Observation/action interface.
  int image_height = 224;  // Composite input size, multiple of 16.
  int image_width = 448;
  std::vector<CameraConfig> cameras;
  int action_dim = 7;
  int state_dim = 8;
  int action_horizon = 32;
  std::string normalization = "min_max";  // "min_max" ([-1,1] from min/max) or "z_score".
  double control_hz = 20.0;
  int replan_steps = 10;
  std::vector<int> history_offsets{-24, -16, -8, -1};

  // Flow matching.
  int num_inference_steps = 10;
  double sigma_shift = 5.0;
  // Scale of the Gaussian noise the action flow starts from at inference (1 = the official
  // sampler). Below 1 the sampler leans toward the conditional mean (at 0 a chunk no longer
  // depends on the noise seed). Not used in training.
  double action_noise_scale = 1.0;
  int num_train_timesteps = 1000;
  RtcConfig rtc;

  MoTConfig mot;
  DinoConfig dino;
  VaeConfig vae;
  TextEncoderConfig text;
  CairConfig cair;
  VlmConfig vlm;  // Used only when cair.enabled.

  // Weight files inside the model directory.
  std::string checkpoint = "model.safetensors";  // mot / proprio_encoder / semantic_history_encoder.
  std::string dataset_stats = "dataset_stats.json";

  // Derived sizes.
  int VaeGridHeight() const { return image_height / 16; }
  int VaeGridWidth() const { return image_width / 16; }
  int VaeTokens() const {
    return (VaeGridHeight() / mot.video.patch_size[1]) * (VaeGridWidth() / mot.video.patch_size[2]);
  }
  int DinoGridHeight() const { return image_height / dino.patch_size; }
  int DinoGridWidth() const { return image_width / dino.patch_size; }
  int DinoTokens() const { return DinoGridHeight() * DinoGridWidth(); }
  int HistoryFrames() const { return static_cast<int>(history_offsets.size()); }

  // Throws std::invalid_argument naming the first inconsistent field.
  void Validate() const;
};

// Known presets: "paper-libero", "paper-robotwin", "tiny", "demo". Throws std::invalid_argument
// listing the known names for anything else.
ModelConfig PresetConfig(const std::string& name);
std::vector<std::string> PresetNames();

// JSON round trip. Unknown fields are rejected so typos are caught; missing fields keep defaults.
std::string ConfigToJson(const ModelConfig& config);
ModelConfig ConfigFromJson(const std::string& json_text);
ModelConfig LoadConfigFile(const std::string& path);

// `config` with a JSON merge patch (RFC 7386) applied: objects merge key by key, anything else (arrays
// included) replaces, null removes the key (it then takes ModelConfig's default, not the preset's). Throws
// std::invalid_argument for invalid JSON, a patch that is not an object, an unknown key outside the arrays
// (as ConfigFromJson) or an inconsistent result.
ModelConfig PatchConfig(const ModelConfig& config, const std::string& merge_patch_json);
void SaveConfigFile(const ModelConfig& config, const std::string& path);

}  // namespace stwam
