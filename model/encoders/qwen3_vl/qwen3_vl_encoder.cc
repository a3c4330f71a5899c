#include "model/encoders/qwen3_vl/qwen3_vl_encoder.h"

#include <algorithm>
#include <filesystem>
#include <fstream>
#include <map>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>

#include "absl/strings/match.h"
#include "model/encoders/qwen3_vl/image_processor.h"
#include "model/io/safetensors.h"

namespace stwam {

namespace {

namespace fs = std::filesystem;

// Qwen3-VL's chat template for one user turn with add_generation_prompt and no system turn: texts as
// they are, each image as <|vision_start|> <|image_pad|> x tokens <|vision_end|>.
constexpr const char* kTurnOpen = "<|im_start|>user\n";
constexpr const char* kImageOpen = "<|vision_start|>";
constexpr const char* kImageClose = "<|vision_end|>";
constexpr const char* kTurnClose = "<|im_end|>\n<|im_start|>assistant\n";

// Appends one token to a row being built, with its (t, h, w) position.
struct RowBuilder {
  std::vector<int64_t> ids, t, h, w;
  std::vector<bool> image;
  int64_t next = 0;  // Position of the next text token.
  void Text(const std::vector<int64_t>& tokens) {
    for (int64_t id : tokens) {
      Put(id, next, next, next, false);
      ++next;
    }
  }
  void Put(int64_t id, int64_t pt, int64_t ph, int64_t pw, bool is_image) {
    ids.push_back(id);
    t.push_back(pt);
    h.push_back(ph);
    w.push_back(pw);
    image.push_back(is_image);
  }
};

}  // namespace

Qwen3VlModelImpl::Qwen3VlModelImpl(const VlmConfig& config) : config_(config) {
  visual = register_module("visual", Qwen3VlVisionTower(config));
  language_model = register_module("language_model", Qwen3VlTextDecoder(config));
}

int64_t Qwen3VlParameterCount(const VlmConfig& c) {
  auto linear = [](int64_t in, int64_t out, bool bias) { return in * out + (bias ? out : 0); };
  const int64_t h = c.hidden_dim, hd = c.head_dim, v = c.vision_dim;
  const int64_t text_layer =
      linear(h, int64_t{c.num_heads} * hd, false) + 2 * linear(h, int64_t{c.num_kv_heads} * hd, false) +
      linear(int64_t{c.num_heads} * hd, h, false) + 2 * hd + 3 * linear(h, c.ffn_dim, false) + 2 * h;
  const int64_t text = int64_t{c.vocab_size} * h + text_layer * c.num_layers + h;
  const int64_t vision_block = 4 * v + linear(v, 3 * v, true) + linear(v, v, true) + linear(v, c.vision_ffn_dim, true) +
                               linear(c.vision_ffn_dim, v, true);
  const int64_t grouped = v * c.spatial_merge_size * c.spatial_merge_size;
  const int64_t merger_mlp = linear(grouped, grouped, true) + linear(grouped, h, true);
  const int64_t patch = 3 * int64_t{c.temporal_patch_size} * c.patch_size * c.patch_size;
  const int64_t vision = linear(patch, v, true) + int64_t{c.num_position_embeddings} * v +
                         vision_block * c.vision_layers + (2 * v + merger_mlp) +
                         static_cast<int64_t>(c.deepstack_layers.size()) * (2 * grouped + merger_mlp);
  return text + vision;
}

void LoadQwen3VlWeights(Qwen3VlModelImpl& model, const std::string& path) {
  std::vector<std::string> files;
  if (absl::EndsWith(path, ".json")) {
    std::ifstream in(path);
    if (!in) throw WeightError("cannot open Qwen3-VL shard index " + path);
    nlohmann::json index;
    try {
      index = nlohmann::json::parse(in);
    } catch (const std::exception& e) {
      throw WeightError(path + ": not valid JSON: " + e.what());
    }
    if (!index.contains("weight_map") || !index["weight_map"].is_object()) {
      throw WeightError(path + ": a shard index needs an object 'weight_map'");
    }
    std::map<std::string, bool> seen;
    for (auto it = index["weight_map"].begin(); it != index["weight_map"].end(); ++it) {
      const std::string shard = (fs::path(path).parent_path() / it.value().get<std::string>()).string();
      if (!seen[shard]) files.push_back(shard);
      seen[shard] = true;
    }
  } else {
    files.push_back(path);
  }
  TensorMap tensors;
  for (const auto& f : files) {
    for (auto& [k, t] : ReadSafetensors(f).tensors) {
      if (k.rfind("lm_head.", 0) == 0) continue;
      if (k.rfind("model.", 0) != 0)
        throw WeightError(f + ": unexpected key " + k + " (expected model.* or lm_head.*)");
      tensors[k.substr(6)] = t;
    }
  }
  LoadStrict(model, tensors, path, {}, "model.");
}

void SaveQwen3VlWeights(const Qwen3VlModelImpl& model, const std::string& path) {
  TensorMap flat;
  for (const auto& [k, t] : StateDict(model)) flat["model." + k] = t.detach().to(torch::kCPU, torch::kFloat32);
  if (!fs::path(path).parent_path().empty()) fs::create_directories(fs::path(path).parent_path());
  if (!absl::EndsWith(path, ".json")) {
    WriteSafetensors(path, flat);
    return;
  }
  const std::string shard = "model-00001-of-00001.safetensors";
  WriteSafetensors((fs::path(path).parent_path() / shard).string(), flat);
  nlohmann::ordered_json index = {{"metadata", nlohmann::ordered_json::object()},
                                  {"weight_map", nlohmann::ordered_json::object()}};
  for (const auto& [k, t] : flat) index["weight_map"][k] = shard;
  std::ofstream out(path, std::ios::trunc);
  out << index.dump(2) << "\n";
  if (!out) throw std::runtime_error("cannot write " + path);
}

Qwen3VlEncoder::Qwen3VlEncoder(Qwen3VlModel model, BpeTokenizer tokenizer)
    : model_(std::move(model)), tokenizer_(std::move(tokenizer)) {
  for (const char* t : {"<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>"}) {
    if (tokenizer_.TokenId(t) < 0) throw std::invalid_argument(std::string("Qwen3-VL tokenizer lacks the token ") + t);
  }
  if (tokenizer_.vocab_size() > model_->config().vocab_size) {
    throw std::invalid_argument("Qwen3-VL tokenizer has " + std::to_string(tokenizer_.vocab_size()) +
                                " ids but vlm.vocab_size is " + std::to_string(model_->config().vocab_size));
  }
  image_pad_ = tokenizer_.TokenId("<|image_pad|>");
  pad_ = std::max<int64_t>(tokenizer_.TokenId("<|endoftext|>"), 0);
}

Qwen3VlInputs Qwen3VlEncoder::BuildInputs(const std::vector<std::vector<Qwen3VlSegment>>& turns) const {
  if (turns.empty()) throw std::invalid_argument("Qwen3-VL BuildInputs: no turns");
  const int64_t m = model_->config().spatial_merge_size;
  Qwen3VlInputs in;
  std::vector<RowBuilder> rows(turns.size());
  for (size_t i = 0; i < turns.size(); ++i) {
    RowBuilder& row = rows[i];
    std::string text = kTurnOpen;  // Text since the last image, tokenised at the next image or the end.
    for (const auto& seg : turns[i]) {
      if (seg.grid.h <= 0) {
        text += seg.text;
        continue;
      }
      const auto& g = seg.grid;
      if (g.t != 1 || g.w <= 0 || g.h % m != 0 || g.w % m != 0) {
        throw std::invalid_argument("Qwen3-VL BuildInputs: an image grid must be 1 x h x w with h, w multiples of " +
                                    std::to_string(m));
      }
      row.Text(tokenizer_.Encode(text + kImageOpen));
      // Image tokens: t fixed, (h, w) over the merged grid, all offset by the text before them.
      const int64_t p = row.next, gh = g.h / m, gw = g.w / m;
      for (int64_t r = 0; r < gh; ++r)
        for (int64_t c = 0; c < gw; ++c) row.Put(image_pad_, p, p + r, p + c, true);
      row.next = p + std::max(gh, gw);  // One past the largest image position.
      in.grids.push_back(g);
      text = kImageClose;
    }
    row.Text(tokenizer_.Encode(text + kTurnClose));
  }
  int64_t len = 0;
  for (const auto& row : rows) len = std::max(len, static_cast<int64_t>(row.ids.size()));
  const int64_t b = static_cast<int64_t>(turns.size());
  in.input_ids = torch::full({b, len}, pad_, torch::kInt64);
  in.mask = torch::zeros({b, len}, torch::kBool);
  in.image_mask = torch::zeros({b, len}, torch::kBool);
  in.position_ids = torch::ones({3, b, len}, torch::kInt64);
  auto ids = in.input_ids.accessor<int64_t, 2>();
  auto mask = in.mask.accessor<bool, 2>();
  auto image = in.image_mask.accessor<bool, 2>();
  auto pos = in.position_ids.accessor<int64_t, 3>();
  for (int64_t i = 0; i < b; ++i) {
    const RowBuilder& row = rows[static_cast<size_t>(i)];
    for (size_t k = 0; k < row.ids.size(); ++k) {
      const int64_t j = static_cast<int64_t>(k);
      ids[i][j] = row.ids[k];
      mask[i][j] = true;
      image[i][j] = row.image[k];
      pos[0][i][j] = row.t[k];
      pos[1][i][j] = row.h[k];
      pos[2][i][j] = row.w[k];
    }
  }
  // Causal over real keys, as the reference's mask (a padded query row sees no key there).
  auto causal = torch::ones({len, len}, torch::kBool).tril();
  in.attention = (causal.unsqueeze(0) & in.mask.unsqueeze(1)).unsqueeze(1);
  return in;
}

Qwen3VlInputs Qwen3VlEncoder::BuildInputs(const std::vector<std::string>& prompts, int64_t grid_h,
                                          int64_t grid_w) const {
  std::vector<std::vector<Qwen3VlSegment>> turns;
  for (const auto& prompt : prompts) turns.push_back({{"", {1, grid_h, grid_w}}, {prompt, {1, 0, 0}}});
  return BuildInputs(turns);
}

Qwen3VlTrace Qwen3VlEncoder::Forward(const Qwen3VlInputs& inputs, const torch::Tensor& pixel_values, bool trace) {
  torch::NoGradGuard no_grad;
  const auto& w = model_->language_model->embed_tokens->weight;
  Qwen3VlTrace out;
  auto embeds = model_->language_model->embed_tokens(inputs.input_ids.to(w.device()));
  const auto image_mask = inputs.image_mask.to(w.device());
  if (!inputs.grids.empty()) {
    out.vision = model_->visual->forward(pixel_values, inputs.grids, trace);
    const int64_t slots = inputs.image_mask.sum().item<int64_t>();
    if (out.vision.embeds.size(0) != slots) {
      throw std::runtime_error("Qwen3-VL: the vision tower produced " + std::to_string(out.vision.embeds.size(0)) +
                               " tokens for " + std::to_string(slots) + " image placeholders");
    }
    // masked_scatter: image embeds fill the placeholder rows in row-major order.
    auto rows = image_mask.flatten().nonzero().squeeze(1);
    embeds = embeds.reshape({-1, embeds.size(-1)}).index_copy(0, rows, out.vision.embeds).view(embeds.sizes());
  }
  out.inputs_embeds = embeds;
  out.text = model_->language_model->forward(embeds, inputs.position_ids, inputs.attention, out.vision.deepstack,
                                             image_mask, trace);
  return out;
}

VisionLanguageOutput Qwen3VlEncoder::EncodeTurns(const std::vector<VisionLanguageTurn>& turns) {
  torch::NoGradGuard no_grad;
  const auto device = model_->language_model->embed_tokens->weight.device();
  std::vector<std::vector<Qwen3VlSegment>> segments(turns.size());
  std::vector<torch::Tensor> pixels;
  for (size_t i = 0; i < turns.size(); ++i) {
    for (size_t k = 0; k < turns[i].size(); ++k) {
      const auto& part = turns[i][k];
      if (!part.image.defined()) {
        segments[i].push_back({part.text, {1, 0, 0}});
        continue;
      }
      if (part.image.dim() != 3 || part.image.size(0) != 3 || !part.image.is_floating_point()) {
        throw std::invalid_argument("Qwen3-VL Encode: turn " + std::to_string(i) + " part " + std::to_string(k) +
                                    ": an image must be a floating-point [3, H, W] tensor");
      }
      auto image = PreprocessQwen3VlImage(part.image.to(device), model_->config());
      segments[i].push_back({"", image.grid});
      pixels.push_back(image.pixel_values);
    }
  }
  auto inputs = BuildInputs(segments);
  auto trace = Forward(inputs, pixels.empty() ? torch::Tensor() : torch::cat(pixels, 0));
  VisionLanguageOutput out;
  out.hidden = model_->config().hidden_state == "final_norm" ? trace.text.last_hidden_state : trace.text.prenorm;
  out.mask = inputs.mask.to(device);
  return out;
}

}  // namespace stwam
