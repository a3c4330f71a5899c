#include "model/encoders/qwen3_vl/hf_config.h"

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <stdexcept>

namespace stwam {

namespace {

namespace fs = std::filesystem;
using nlohmann::json;

json ReadJson(const fs::path& path) {
  std::ifstream in(path);
  if (!in) throw std::invalid_argument("cannot open " + path.string());
  try {
    return json::parse(in);
  } catch (const std::exception& e) {
    throw std::invalid_argument(path.string() + ": not valid JSON: " + e.what());
  }
}

// Typed access to one JSON object, naming the file and key path in every error.
class Fields {
 public:
  Fields(const json& j, std::string where) : j_(j), where_(std::move(where)) {
    if (!j_.is_object()) throw std::invalid_argument(where_ + " must be a JSON object");
  }
  bool Has(const std::string& key) const { return j_.contains(key) && !j_.at(key).is_null(); }
  template <typename T>
  T Get(const std::string& key) const {
    if (!Has(key)) throw std::invalid_argument(where_ + ": missing field '" + key + "'");
    try {
      return j_.at(key).get<T>();
    } catch (const std::exception& e) {
      throw std::invalid_argument(where_ + ": field '" + key + "' has the wrong type: " + e.what());
    }
  }
  template <typename T>
  T Get(const std::string& key, const T& fallback) const {
    return Has(key) ? Get<T>(key) : fallback;
  }
  Fields Sub(const std::string& key) const { return Fields(Get<json>(key), where_ + "." + key); }
  void Require(bool ok, const std::string& what) const {
    if (!ok) throw std::invalid_argument(where_ + ": " + what + " (not implemented by the port)");
  }

 private:
  json j_;
  std::string where_;
};

void ReadText(const Fields& t, VlmConfig& v) {
  v.vocab_size = t.Get<int>("vocab_size");
  v.hidden_dim = t.Get<int>("hidden_size");
  v.ffn_dim = t.Get<int>("intermediate_size");
  v.num_layers = t.Get<int>("num_hidden_layers");
  v.num_heads = t.Get<int>("num_attention_heads");
  v.num_kv_heads = t.Get<int>("num_key_value_heads", v.num_heads);
  v.head_dim = t.Get<int>("head_dim", v.num_heads > 0 ? v.hidden_dim / v.num_heads : 0);
  v.eps = t.Get<double>("rms_norm_eps");
  t.Require(t.Get<std::string>("hidden_act", "silu") == "silu", "hidden_act must be silu");
  t.Require(!t.Get<bool>("attention_bias", false), "attention_bias must be false");
  // transformers 5 keeps both in rope_parameters; the hub files of 4.57 use rope_theta + rope_scaling.
  const Fields rope = t.Has("rope_parameters") ? t.Sub("rope_parameters") : t.Sub("rope_scaling");
  v.rope_theta = rope.Has("rope_theta") ? rope.Get<double>("rope_theta") : t.Get<double>("rope_theta");
  v.mrope_section = rope.Get<std::vector<int>>("mrope_section");
  rope.Require(rope.Get<bool>("mrope_interleaved", false), "mrope_interleaved must be true");
  rope.Require(rope.Get<std::string>("rope_type", "default") == "default", "rope_type must be default");
}

void ReadVision(const Fields& vis, VlmConfig& v) {
  v.vision_layers = vis.Get<int>("depth");
  v.vision_dim = vis.Get<int>("hidden_size");
  v.vision_ffn_dim = vis.Get<int>("intermediate_size");
  v.vision_heads = vis.Get<int>("num_heads");
  v.patch_size = vis.Get<int>("patch_size");
  v.temporal_patch_size = vis.Get<int>("temporal_patch_size");
  v.spatial_merge_size = vis.Get<int>("spatial_merge_size");
  v.num_position_embeddings = vis.Get<int>("num_position_embeddings");
  v.deepstack_layers = vis.Get<std::vector<int>>("deepstack_visual_indexes");
  vis.Require(vis.Get<int>("in_channels", 3) == 3, "in_channels must be 3");
  vis.Require(vis.Get<std::string>("hidden_act", "gelu_pytorch_tanh") == "gelu_pytorch_tanh",
              "hidden_act must be gelu_pytorch_tanh");
  vis.Require(vis.Get<int>("out_hidden_size") == v.hidden_dim, "out_hidden_size must equal text_config.hidden_size");
}

void ReadProcessor(const Fields& p, VlmConfig& v) {
  int min_pixels = p.Get<int>("min_pixels", 0), max_pixels = p.Get<int>("max_pixels", 0);
  if (p.Has("size")) {
    const Fields size = p.Sub("size");
    min_pixels = size.Get<int>("shortest_edge", min_pixels);
    max_pixels = size.Get<int>("longest_edge", max_pixels);
  }
  if (v.min_pixels == 0) v.min_pixels = min_pixels;
  if (v.max_pixels == 0) v.max_pixels = max_pixels;
  p.Require(v.min_pixels > 0 && v.max_pixels > 0, "size.shortest_edge and size.longest_edge must be positive");
  p.Require(p.Get<int>("patch_size", v.patch_size) == v.patch_size, "patch_size must equal vision_config's");
  p.Require(p.Get<int>("merge_size", v.spatial_merge_size) == v.spatial_merge_size,
            "merge_size must equal vision_config.spatial_merge_size");
  p.Require(p.Get<int>("temporal_patch_size", v.temporal_patch_size) == v.temporal_patch_size,
            "temporal_patch_size must equal vision_config's");
  for (const char* key : {"image_mean", "image_std"}) {
    p.Require(p.Get<std::vector<double>>(key, {0.5, 0.5, 0.5}) == std::vector<double>{0.5, 0.5, 0.5},
              std::string(key) + " must be [0.5, 0.5, 0.5]");
  }
}

}  // namespace

VlmConfig ReadHfQwen3VlConfig(const std::string& dir, const VlmConfig& base) {
  const fs::path root = fs::absolute(dir);
  VlmConfig v = base;
  const fs::path config_path = root / "config.json";
  const Fields config(ReadJson(config_path), config_path.string());
  ReadText(config.Sub("text_config"), v);
  ReadVision(config.Sub("vision_config"), v);
  const fs::path processor_path = root / "preprocessor_config.json";
  if (fs::exists(processor_path)) {
    ReadProcessor(Fields(ReadJson(processor_path), processor_path.string()), v);
  } else if (v.min_pixels == 0 || v.max_pixels == 0) {
    throw std::invalid_argument("cannot open " + processor_path.string() + " (needed for vlm.min_pixels/max_pixels)");
  }
  const fs::path index = root / "model.safetensors.index.json";
  v.weights = (fs::exists(index) ? index : root / "model.safetensors").string();
  v.tokenizer = (root / "tokenizer.json").string();
  v.hf_dir = root.string();
  return v;
}

VlmConfig ReadHfQwen3VlConfig(const std::string& dir) {
  VlmConfig base;
  base.min_pixels = base.max_pixels = 0;
  return ReadHfQwen3VlConfig(dir, base);
}

}  // namespace stwam
