#include "model/config.h"

#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>

namespace stwam {

NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(ExpertConfig, hidden_dim, ffn_dim, in_dim, out_dim, patch_size)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(MoTConfig, num_layers, num_heads, head_dim, freq_dim, text_dim, eps,
                                                rope_theta, video, dino, action)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(DinoConfig, embed_dim, num_heads, num_layers, patch_size,
                                                num_register_tokens, mlp_ratio, rope_theta, eps, weights)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(VaeConfig, z_dim, base_dim, dim_mult, num_res_blocks,
                                                temporal_downsample, weights)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(TextEncoderConfig, vocab_size, dim, dim_attn, ffn_dim, num_heads,
                                                num_layers, num_buckets, max_distance, max_length, eps, prompt_template,
                                                weights, tokenizer)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(CairConfig, enabled, vlm_dim, resampler_dim, num_heads, num_layers,
                                                num_output_tokens, eps)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(VlmConfig, vocab_size, hidden_dim, ffn_dim, num_layers, num_heads,
                                                num_kv_heads, head_dim, rope_theta, mrope_section, eps, vision_layers,
                                                vision_dim, vision_ffn_dim, vision_heads, patch_size,
                                                temporal_patch_size, spatial_merge_size, num_position_embeddings,
                                                deepstack_layers, min_pixels, max_pixels, hidden_state, weights,
                                                tokenizer, hf_dir)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(RtcConfig, beta, training_max_delay)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(CameraConfig, name, width, height, x, y, rotate_180)
NLOHMANN_DEFINE_TYPE_NON_INTRUSIVE_WITH_DEFAULT(ModelConfig, name, version, preset, image_height, image_width, cameras,
                                                action_dim, state_dim, action_horizon, normalization, control_hz,
                                                replan_steps, history_offsets, num_inference_steps, sigma_shift,
                                                action_noise_scale, num_train_timesteps, rtc, mot, dino, vae, text,
                                                cair, vlm, checkpoint, dataset_stats)

namespace {

void Require(bool ok, const std::string& what) {
  if (!ok) throw std::invalid_argument("invalid model config: " + what);
}

// Rejects keys in `given` that the schema (a default-constructed config) does not have.
void CheckKnownKeys(const nlohmann::json& given, const nlohmann::json& schema, const std::string& path) {
  if (!given.is_object() || !schema.is_object()) return;
  for (auto it = given.begin(); it != given.end(); ++it) {
    auto s = schema.find(it.key());
    if (s == schema.end()) throw std::invalid_argument("unknown config field '" + path + it.key() + "'");
    CheckKnownKeys(it.value(), *s, path + it.key() + ".");
  }
}

// Side-by-side cameras of equal size, left to right.
std::vector<CameraConfig> SideBySide(const std::vector<std::string>& names, int width, int height, bool rotate) {
  std::vector<CameraConfig> cams;
  for (size_t i = 0; i < names.size(); ++i) {
    cams.push_back({names[i], width, height, static_cast<int>(i) * width, 0, rotate});
  }
  return cams;
}

ModelConfig PaperLibero() {
  ModelConfig c;
  c.name = "stwam-libero";
  c.preset = "paper-libero";
  c.image_height = 224;
  c.image_width = 448;
  c.cameras = SideBySide({"agentview", "wrist"}, 224, 224, /*rotate=*/true);
  c.action_dim = 7;
  c.state_dim = 8;
  c.normalization = "min_max";
  c.control_hz = 20.0;
  c.replan_steps = 10;
  c.mot.action.in_dim = c.mot.action.out_dim = 7;
  return c;
}

ModelConfig PaperRobotwin() {
  ModelConfig c = PaperLibero();
  c.name = "stwam-robotwin";
  c.preset = "paper-robotwin";
  c.image_height = 384;
  c.image_width = 320;
  // Head camera on top, the two wrist cameras side by side below it.
  c.cameras = {{"head", 320, 256, 0, 0, false},
               {"left_wrist", 160, 128, 0, 256, false},
               {"right_wrist", 160, 128, 160, 256, false}};
  c.action_dim = c.state_dim = 14;
  c.mot.action.in_dim = c.mot.action.out_dim = 14;
  c.normalization = "z_score";
  c.replan_steps = 24;
  return c;
}

// A random Qwen3-VL small enough for unit tests, with every structural feature of the real one
// (GQA, q/k norms, interleaved M-RoPE, 2x2 merging, DeepStack) and the byte-level tokenizer that
// StwamModel::Random writes (vocabulary: 256 bytes + the chat/vision special tokens).
VlmConfig TinyVlm(int hidden_dim) {
  VlmConfig v;
  v.vocab_size = 272;
  v.hidden_dim = hidden_dim;
  v.ffn_dim = 2 * hidden_dim;
  v.num_layers = 2;
  v.num_heads = 4;
  v.num_kv_heads = 2;
  v.head_dim = 16;
  v.mrope_section = {4, 2, 2};
  v.vision_layers = 4;
  v.vision_dim = 32;
  v.vision_ffn_dim = 64;
  v.vision_heads = 2;
  v.patch_size = 8;
  v.num_position_embeddings = 64;
  v.deepstack_layers = {1, 3};
  v.min_pixels = 1024;
  v.max_pixels = 8192;
  v.weights = "vlm.safetensors";
  v.tokenizer = "vlm_tokenizer.json";
  return v;
}

// Same structure as the paper model at the sizes of the parity fixtures.
ModelConfig Tiny() {
  ModelConfig c;
  c.name = "stwam-tiny";
  c.preset = "tiny";
  c.image_height = 64;
  c.image_width = 96;
  c.cameras = SideBySide({"front", "wrist"}, 48, 64, false);
  c.action_dim = 7;
  c.state_dim = 8;
  c.mot.num_layers = 2;
  c.mot.num_heads = 2;
  c.mot.head_dim = 32;
  c.mot.freq_dim = 32;
  c.mot.text_dim = 40;
  c.mot.video = {96, 192, 48, 48, {1, 2, 2}};
  c.mot.dino = {64, 128, 64, 64, {1, 1, 1}};
  c.mot.action = {64, 128, 7, 7, {1, 1, 1}};
  c.dino.embed_dim = 64;
  c.dino.num_heads = 2;
  c.dino.num_layers = 2;
  c.vae.base_dim = 8;
  c.text = TextEncoderConfig{};
  c.text.vocab_size = 256;
  c.text.dim = c.text.dim_attn = 40;
  c.text.ffn_dim = 80;
  c.text.num_heads = 4;
  c.text.num_layers = 2;
  c.text.max_length = 16;
  // CAIR stays off here: the trainer (used with this preset by its tests) cannot compute VLM states yet.
  // Set cair.enabled = true for full ST-WAM with the tiny Qwen3-VL below.
  c.cair.enabled = false;
  c.cair.vlm_dim = 48;
  c.cair.resampler_dim = 64;
  c.cair.num_heads = 4;
  c.cair.num_layers = 2;
  c.cair.num_output_tokens = 8;
  c.vlm = TinyVlm(c.cair.vlm_dim);
  return c;
}

// Small enough for a few queries per second on a 2-core CPU; trained by the project itself.
ModelConfig Demo() {
  ModelConfig c;
  c.name = "stwam-demo";
  c.preset = "demo";
  // Two 64x64 cameras: small enough that the MuJoCo client renders, the server answers and the
  // trainer trains at interactive rates on a 2-core CPU.
  c.image_height = 64;
  c.image_width = 128;
  c.cameras = SideBySide({"front", "wrist"}, 64, 64, false);
  c.replan_steps = 8;
  c.action_dim = 7;
  c.state_dim = 8;
  c.mot.num_layers = 4;
  c.mot.num_heads = 4;
  c.mot.head_dim = 32;
  c.mot.freq_dim = 64;
  c.mot.text_dim = 128;
  c.mot.video = {128, 256, 48, 48, {1, 2, 2}};
  c.mot.dino = {128, 256, 96, 96, {1, 1, 1}};
  c.mot.action = {128, 256, 7, 7, {1, 1, 1}};
  c.dino.embed_dim = 96;
  c.dino.num_heads = 2;
  c.dino.num_layers = 4;
  c.vae.base_dim = 8;  // The encoder runs over every training clip: its cost bounds the trainer.
  c.text.vocab_size = 512;
  c.text.dim = c.text.dim_attn = 128;
  c.text.ffn_dim = 256;
  c.text.num_heads = 4;
  c.text.num_layers = 2;
  // The bundled model reads the bare instruction, character by character (no umT5 vocabulary to
  // ship): the official prompt template alone would fill the token budget.
  c.text.max_length = 64;
  c.text.prompt_template = "{task}";
  c.cair.enabled = false;  // The bundled demo model was trained without CAIR; `vlm` is ready when it is on.
  c.cair.vlm_dim = 128;
  c.cair.resampler_dim = 128;
  c.cair.num_heads = 4;
  c.cair.num_layers = 2;
  c.cair.num_output_tokens = 8;
  c.vlm = TinyVlm(c.cair.vlm_dim);
  c.vlm.head_dim = 32;
  c.vlm.mrope_section = {8, 4, 4};
  c.vlm.vision_dim = 64;
  c.vlm.vision_ffn_dim = 128;
  c.vlm.patch_size = 16;
  c.vlm.min_pixels = 4096;
  c.vlm.max_pixels = 16384;
  return c;
}

// Qwen3-VL checks; `cair_vlm_dim` is the width CAIR expects when it is enabled (0 = not enabled).
void ValidateVlm(const VlmConfig& v, int cair_vlm_dim) {
  Require(v.vocab_size > 0 && v.hidden_dim > 0 && v.ffn_dim > 0 && v.num_layers > 0,
          "vlm.vocab_size, hidden_dim, ffn_dim and num_layers must be > 0");
  Require(v.num_heads > 0 && v.num_kv_heads > 0 && v.num_heads % v.num_kv_heads == 0,
          "vlm.num_heads must be a positive multiple of vlm.num_kv_heads");
  Require(v.head_dim > 0 && v.head_dim % 2 == 0, "vlm.head_dim must be positive and even");
  Require(v.mrope_section.size() == 3, "vlm.mrope_section must have 3 entries (t, h, w)");
  const int half = v.head_dim / 2;
  Require(v.mrope_section[0] >= 0 && v.mrope_section[1] >= 0 && v.mrope_section[2] >= 0 &&
              v.mrope_section[0] + v.mrope_section[1] + v.mrope_section[2] == half,
          "vlm.mrope_section must be non-negative and sum to vlm.head_dim / 2");
  Require(3 * v.mrope_section[1] <= half + 1 && 3 * v.mrope_section[2] <= half,
          "vlm.mrope_section h/w entries are too large for the interleaved layout (3 * section <= head_dim / 2)");
  Require(v.rope_theta > 0 && v.eps > 0, "vlm.rope_theta and vlm.eps must be > 0");
  Require(v.vision_layers > 0 && v.vision_dim > 0 && v.vision_ffn_dim > 0 && v.vision_heads > 0,
          "vlm.vision_layers, vision_dim, vision_ffn_dim and vision_heads must be > 0");
  Require(v.vision_dim % v.vision_heads == 0 && (v.vision_dim / v.vision_heads) % 4 == 0,
          "vlm.vision_dim / vlm.vision_heads must be a multiple of 4 (2D rotary embedding)");
  Require(v.patch_size > 0 && v.temporal_patch_size > 0 && v.spatial_merge_size > 0,
          "vlm.patch_size, temporal_patch_size and spatial_merge_size must be > 0");
  int side = 1;
  while (side * side < v.num_position_embeddings) ++side;
  Require(v.num_position_embeddings > 0 && side * side == v.num_position_embeddings,
          "vlm.num_position_embeddings must be a positive square number");
  Require(static_cast<int>(v.deepstack_layers.size()) <= v.num_layers,
          "vlm.deepstack_layers cannot have more entries than vlm.num_layers");
  for (size_t i = 0; i < v.deepstack_layers.size(); ++i) {
    Require(v.deepstack_layers[i] >= 0 && v.deepstack_layers[i] < v.vision_layers,
            "vlm.deepstack_layers entries must be in [0, vlm.vision_layers)");
    Require(i == 0 || v.deepstack_layers[i] > v.deepstack_layers[i - 1], "vlm.deepstack_layers must be increasing");
  }
  const int factor = v.patch_size * v.spatial_merge_size;
  const bool from_hf = !v.hf_dir.empty() && (v.min_pixels == 0 || v.max_pixels == 0);
  Require(from_hf || (v.min_pixels > 0 && v.min_pixels <= v.max_pixels && v.max_pixels >= factor * factor),
          "vlm.min_pixels must be in (0, vlm.max_pixels] and vlm.max_pixels >= (patch_size * spatial_merge_size)^2 "
          "(0 only with vlm.hf_dir)");
  Require(v.min_pixels >= 0 && v.max_pixels >= 0, "vlm.min_pixels and vlm.max_pixels must be >= 0");
  Require(v.hidden_state == "last_layer" || v.hidden_state == "final_norm",
          "vlm.hidden_state must be \"last_layer\" or \"final_norm\"");
  if (cair_vlm_dim > 0) {
    Require(v.hidden_dim == cair_vlm_dim, "vlm.hidden_dim must equal cair.vlm_dim when cair.enabled");
    Require(!v.hf_dir.empty() || (!v.weights.empty() && !v.tokenizer.empty()),
            "vlm.weights and vlm.tokenizer (or vlm.hf_dir) must be set when cair.enabled");
  }
}

}  // namespace

void ModelConfig::Validate() const {
  Require(image_height > 0 && image_height % 16 == 0, "image_height must be a positive multiple of 16");
  Require(image_width > 0 && image_width % 16 == 0, "image_width must be a positive multiple of 16");
  Require(dino.patch_size == 16, "dino.patch_size must be 16 (the DINO grid must match the VAE latent grid)");
  Require(VaeGridHeight() % mot.video.patch_size[1] == 0 && VaeGridWidth() % mot.video.patch_size[2] == 0,
          "the VAE latent grid must be divisible by mot.video.patch_size");
  Require(action_dim > 0 && state_dim > 0 && action_horizon > 0,
          "action_dim, state_dim and action_horizon must be > 0");
  Require(mot.action.in_dim == action_dim && mot.action.out_dim == action_dim,
          "mot.action.in_dim/out_dim must equal action_dim");
  Require(mot.video.in_dim == vae.z_dim, "mot.video.in_dim must equal vae.z_dim");
  Require(mot.dino.in_dim == dino.embed_dim, "mot.dino.in_dim must equal dino.embed_dim");
  Require(mot.num_layers > 0 && mot.num_heads > 0 && mot.head_dim > 0, "mot layers/heads/head_dim must be > 0");
  Require((mot.head_dim / 3) % 2 == 0 && mot.head_dim % 2 == 0, "mot.head_dim//3 must be even for 3D RoPE");
  Require(mot.freq_dim % 2 == 0, "mot.freq_dim must be even");
  Require(text.dim == mot.text_dim, "text.dim must equal mot.text_dim");
  Require(text.dim_attn % text.num_heads == 0, "text.dim_attn must be divisible by text.num_heads");
  Require(dino.embed_dim % dino.num_heads == 0 && (dino.embed_dim / dino.num_heads) % 4 == 0,
          "dino head_dim must be a multiple of 4");
  Require(cair.resampler_dim % cair.num_heads == 0, "cair.resampler_dim must be divisible by cair.num_heads");
  ValidateVlm(vlm, cair.enabled ? cair.vlm_dim : 0);
  Require(!history_offsets.empty(), "history_offsets must not be empty");
  for (size_t i = 0; i < history_offsets.size(); ++i) {
    Require(history_offsets[i] < 0, "history_offsets must be negative");
    Require(i == 0 || history_offsets[i] > history_offsets[i - 1], "history_offsets must be increasing");
  }
  Require(normalization == "min_max" || normalization == "z_score", "normalization must be min_max or z_score");
  Require(num_inference_steps > 0 && sigma_shift > 0, "num_inference_steps and sigma_shift must be > 0");
  Require(action_noise_scale >= 0 && action_noise_scale <= 2, "action_noise_scale must be in [0, 2]");
  Require(rtc.beta >= 0 && rtc.beta <= 100, "rtc.beta must be in [0, 100]");
  Require(rtc.training_max_delay >= 0 && 2 * rtc.training_max_delay <= action_horizon,
          "rtc.training_max_delay must be in [0, action_horizon / 2]");
  Require(control_hz > 0 && replan_steps > 0 && replan_steps <= action_horizon,
          "control_hz > 0 and 0 < replan_steps <= action_horizon");
  for (const auto& cam : cameras) {
    Require(!cam.name.empty() && cam.width > 0 && cam.height > 0, "every camera needs a name and a size");
    Require(cam.x >= 0 && cam.y >= 0 && cam.x + cam.width <= image_width && cam.y + cam.height <= image_height,
            "camera '" + cam.name + "' does not fit inside the composite image");
  }
}

std::vector<std::string> PresetNames() { return {"paper-libero", "paper-robotwin", "tiny", "tiny-cair", "demo"}; }

ModelConfig PresetConfig(const std::string& name) {
  if (name == "paper-libero") return PaperLibero();
  if (name == "paper-robotwin") return PaperRobotwin();
  if (name == "tiny") return Tiny();
  if (name == "tiny-cair") {
    // Full ST-WAM at the tiny sizes: CAIR on, fed by the tiny Qwen3-VL.
    ModelConfig c = Tiny();
    c.name = "stwam-tiny-cair";
    c.preset = "tiny-cair";
    c.cair.enabled = true;
    c.Validate();
    return c;
  }
  if (name == "demo") return Demo();
  std::string known;
  for (const auto& n : PresetNames()) known += (known.empty() ? "" : ", ") + n;
  throw std::invalid_argument("unknown preset '" + name + "' (known: " + known + ")");
}

std::string ConfigToJson(const ModelConfig& config) { return nlohmann::json(config).dump(2); }

ModelConfig ConfigFromJson(const std::string& json_text) {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(json_text);
  } catch (const std::exception& e) {
    throw std::invalid_argument(std::string("config is not valid JSON: ") + e.what());
  }
  CheckKnownKeys(j, nlohmann::json(ModelConfig{}), "");
  ModelConfig config;
  try {
    config = j.get<ModelConfig>();
  } catch (const std::exception& e) {
    throw std::invalid_argument(std::string("config has a field of the wrong type: ") + e.what());
  }
  config.Validate();
  return config;
}

ModelConfig LoadConfigFile(const std::string& path) {
  std::ifstream in(path);
  if (!in) throw std::invalid_argument("cannot open model config " + path);
  std::stringstream buffer;
  buffer << in.rdbuf();
  try {
    return ConfigFromJson(buffer.str());
  } catch (const std::invalid_argument& e) {
    throw std::invalid_argument(path + ": " + e.what());
  }
}

ModelConfig PatchConfig(const ModelConfig& config, const std::string& merge_patch_json) {
  nlohmann::json patch;
  try {
    patch = nlohmann::json::parse(merge_patch_json);
  } catch (const std::exception& e) {
    throw std::invalid_argument(std::string("config patch is not valid JSON: ") + e.what());
  }
  if (!patch.is_object()) throw std::invalid_argument("config patch must be a JSON object, got " + patch.dump());
  auto j = nlohmann::json::parse(ConfigToJson(config));
  j.merge_patch(patch);
  return ConfigFromJson(j.dump());
}

void SaveConfigFile(const ModelConfig& config, const std::string& path) {
  std::ofstream out(path, std::ios::trunc);
  if (!out) throw std::runtime_error("cannot write " + path);
  out << ConfigToJson(config) << "\n";
  if (!out) throw std::runtime_error("write failed: " + path);
}

}  // namespace stwam
