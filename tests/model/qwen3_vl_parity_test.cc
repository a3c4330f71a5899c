// Parity of the native Qwen3-VL with Hugging Face transformers (fixtures in <parity>/qwen3_vl/, made by
// the transformers code at a tiny random configuration; README.md there lists every tensor). The model,
// its sizes and the inputs all come from the fixture folder: config.json, preprocessor_config.json,
// the shard index and the io metadata (prompts, texts, processor settings).
#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "model/encoders/bpe_tokenizer.h"
#include "model/encoders/qwen3_vl/hf_config.h"
#include "model/encoders/qwen3_vl/image_processor.h"
#include "model/encoders/qwen3_vl/qwen3_vl_encoder.h"
#include "model/encoders/qwen3_vl/text_decoder.h"
#include "model/io/safetensors.h"
#include "model/policy.h"
#include "model/stwam_model.h"
#include "test_util.h"

namespace stwam {
namespace {

constexpr double kTol = 1e-4;  // float32 against float32 HF; the observed differences are ~1e-6.

std::string FixtureDir() { return testing::ParityDir() + "/qwen3_vl"; }

#define STWAM_REQUIRE_QWEN3VL()                                                                       \
  do {                                                                                                \
    STWAM_REQUIRE_PARITY();                                                                           \
    if (!std::filesystem::exists(FixtureDir() + "/io.safetensors"))                                   \
      GTEST_SKIP() << "Qwen3-VL parity fixtures not found in " << FixtureDir() << " (see README.md)"; \
  } while (0)

// Compares at kTol, printing the max difference so that a run documents its margin.
::testing::AssertionResult Near(const std::string& what, const torch::Tensor& actual, const torch::Tensor& expected) {
  if (actual.sizes() == expected.sizes() && actual.numel() > 0) {
    const double diff = (actual.to(torch::kFloat64) - expected.to(torch::kFloat64)).abs().max().item<double>();
    std::cout << "[ParityQwen3Vl] " << what << " max abs diff " << diff << "\n";
  }
  auto r = testing::AllClose(actual, expected, kTol, 0.0);
  if (!r) r << " (" << what << ")";
  return r;
}

// Rows [.., L, D] -> [real tokens, D] (the reference leaves padded slots unspecified).
torch::Tensor Real(const torch::Tensor& t, const torch::Tensor& mask) { return t.index({mask.to(torch::kBool)}); }

// [3, H, W] in [-1, 1] from a uint8 HWC image (u / 127.5 - 1 round-trips to the same uint8).
torch::Tensor FromU8(const torch::Tensor& hwc) { return hwc.permute({2, 0, 1}).to(torch::kFloat32) / 127.5 - 1.0; }

std::vector<Qwen3VlGrid> Grids(const torch::Tensor& thw) {
  std::vector<Qwen3VlGrid> out;
  for (int64_t i = 0; i < thw.size(0); ++i) {
    out.push_back({thw[i][0].item<int64_t>(), thw[i][1].item<int64_t>(), thw[i][2].item<int64_t>()});
  }
  return out;
}

// The fixture folder loaded through the project's own loader, once per process.
struct Fixture {
  SafetensorsFile io, processor;
  nlohmann::json meta_config, io_processor, token_ids;
  VlmConfig config;
  Qwen3VlModel model{nullptr};
  std::unique_ptr<Qwen3VlEncoder> encoder;

  static Fixture& Get() {
    static Fixture f;
    return f;
  }

 private:
  Fixture() {
    io = ReadSafetensors(FixtureDir() + "/io.safetensors");
    processor = ReadSafetensors(FixtureDir() + "/image_processor.safetensors");
    meta_config = nlohmann::json::parse(io.metadata.at("config"));
    io_processor = nlohmann::json::parse(io.metadata.at("io_processor"));
    token_ids = nlohmann::json::parse(io.metadata.at("token_ids"));
    // The io scenarios override the pixel bounds, as ST-WAM's processor_max_pixels does.
    VlmConfig base;
    base.min_pixels = io_processor.at("min_pixels").get<int>();
    base.max_pixels = io_processor.at("max_pixels").get<int>();
    config = ReadHfQwen3VlConfig(FixtureDir(), base);
    model = Qwen3VlModel(config);
    LoadQwen3VlWeights(*model, config.weights);
    model->eval();
    encoder = std::make_unique<Qwen3VlEncoder>(
        model, BpeTokenizer::FromJson(ByteLevelTestTokenizerJson(), "byte-level test tokenizer"));
  }
};

// One io scenario ("single" or "multi"): its turns rebuilt from the metadata texts, and one traced
// forward pass on the fixture's own pixel values.
class Scenario {
 public:
  explicit Scenario(const std::string& name) : name_(name), f_(Fixture::Get()) {
    grids_ = Grids(Io("image_grid_thw"));
    inputs_ = f_.encoder->BuildInputs(Turns());
    trace_ = f_.encoder->Forward(inputs_, Io("pixel_values"), /*trace=*/true);
  }
  const torch::Tensor& Io(const std::string& key) const { return f_.io.tensors.at(name_ + "." + key); }
  torch::Tensor Mask() const { return Io("attention_mask").to(torch::kBool); }
  const std::string& name() const { return name_; }
  const std::vector<Qwen3VlGrid>& grids() const { return grids_; }
  const Qwen3VlInputs& inputs() const { return inputs_; }
  const Qwen3VlTrace& trace() const { return trace_; }
  const Fixture& fixture() const { return f_; }

  // The chat-template texts split back into user-turn segments, the images taking the grids in order.
  std::vector<std::vector<Qwen3VlSegment>> Turns() const {
    const std::string open = "<|im_start|>user\n", close = "<|im_end|>\n<|im_start|>assistant\n";
    const std::string image = "<|vision_start|><|image_pad|><|vision_end|>";
    std::vector<std::vector<Qwen3VlSegment>> turns;
    size_t next_grid = 0;
    for (const auto& text : nlohmann::json::parse(f_.io.metadata.at(name_ + ".texts"))) {
      std::string content = text.get<std::string>();
      EXPECT_EQ(content.rfind(open, 0), 0u);
      EXPECT_EQ(content.substr(content.size() - close.size()), close);
      content = content.substr(open.size(), content.size() - open.size() - close.size());
      std::vector<Qwen3VlSegment> turn;
      for (size_t at = content.find(image); at != std::string::npos; at = content.find(image)) {
        if (at > 0) turn.push_back({content.substr(0, at), {1, 0, 0}});
        turn.push_back({"", grids_.at(next_grid++)});
        content = content.substr(at + image.size());
      }
      if (!content.empty()) turn.push_back({content, {1, 0, 0}});
      turns.push_back(turn);
    }
    EXPECT_EQ(next_grid, grids_.size());
    return turns;
  }

  // The images of the scenario as Encode takes them: one user turn per sample.
  std::vector<VisionLanguageTurn> ImageTurns() const {
    std::vector<torch::Tensor> images;
    if (f_.io.tensors.count(name_ + ".images")) {
      for (int64_t i = 0; i < Io("images").size(0); ++i) images.push_back(FromU8(Io("images")[i]));
    } else {
      for (size_t i = 0; i < grids_.size(); ++i) images.push_back(FromU8(Io("images." + std::to_string(i))));
    }
    std::vector<VisionLanguageTurn> turns;
    size_t next = 0;
    for (const auto& turn : Turns()) {
      turns.emplace_back();
      for (const auto& seg : turn) {
        turns.back().push_back(seg.grid.h > 0 ? VisionLanguagePart{images.at(next++), ""}
                                              : VisionLanguagePart{torch::Tensor(), seg.text});
      }
    }
    return turns;
  }

 private:
  std::string name_;
  const Fixture& f_;
  std::vector<Qwen3VlGrid> grids_;
  Qwen3VlInputs inputs_;
  Qwen3VlTrace trace_;
};

class ParityQwen3Vl : public ::testing::Test {
 protected:
  void SetUp() override { STWAM_REQUIRE_QWEN3VL(); }
};

TEST_F(ParityQwen3Vl, ConfigComesFromTheHuggingFaceFolder) {
  const auto& f = Fixture::Get();
  const auto& t = f.meta_config.at("text_config");
  const auto& v = f.meta_config.at("vision_config");
  EXPECT_EQ(f.config.vocab_size, t.at("vocab_size").get<int>());
  EXPECT_EQ(f.config.hidden_dim, t.at("hidden_size").get<int>());
  EXPECT_EQ(f.config.ffn_dim, t.at("intermediate_size").get<int>());
  EXPECT_EQ(f.config.num_layers, t.at("num_hidden_layers").get<int>());
  EXPECT_EQ(f.config.num_heads, t.at("num_attention_heads").get<int>());
  EXPECT_EQ(f.config.num_kv_heads, t.at("num_key_value_heads").get<int>());
  EXPECT_EQ(f.config.head_dim, t.at("head_dim").get<int>());
  EXPECT_EQ(f.config.mrope_section, t.at("rope_scaling").at("mrope_section").get<std::vector<int>>());
  EXPECT_DOUBLE_EQ(f.config.rope_theta, t.at("rope_theta").get<double>());
  EXPECT_DOUBLE_EQ(f.config.eps, t.at("rms_norm_eps").get<double>());
  EXPECT_EQ(f.config.vision_layers, v.at("depth").get<int>());
  EXPECT_EQ(f.config.vision_dim, v.at("hidden_size").get<int>());
  EXPECT_EQ(f.config.vision_ffn_dim, v.at("intermediate_size").get<int>());
  EXPECT_EQ(f.config.vision_heads, v.at("num_heads").get<int>());
  EXPECT_EQ(f.config.patch_size, v.at("patch_size").get<int>());
  EXPECT_EQ(f.config.num_position_embeddings, v.at("num_position_embeddings").get<int>());
  EXPECT_EQ(f.config.deepstack_layers, v.at("deepstack_visual_indexes").get<std::vector<int>>());
  // The io override is kept; without one the bounds come from preprocessor_config.json.
  EXPECT_EQ(f.config.min_pixels, f.io_processor.at("min_pixels").get<int>());
  const auto hub = ReadHfQwen3VlConfig(FixtureDir());
  const auto size = nlohmann::json::parse(f.processor.metadata.at("processor")).at("size");
  EXPECT_EQ(hub.min_pixels, size.at("shortest_edge").get<int>());
  EXPECT_EQ(hub.max_pixels, size.at("longest_edge").get<int>());
  EXPECT_EQ(std::filesystem::path(hub.weights).filename(), "model.safetensors.index.json");
  // The encoder's special tokens are the fixture's.
  BpeTokenizer tok = BpeTokenizer::FromJson(ByteLevelTestTokenizerJson(), "t");
  EXPECT_EQ(tok.TokenId("<|image_pad|>"), f.meta_config.at("image_token_id").get<int64_t>());
  EXPECT_EQ(tok.TokenId("<|vision_start|>"), f.meta_config.at("vision_start_token_id").get<int64_t>());
  EXPECT_EQ(tok.TokenId("<|endoftext|>"), f.token_ids.at("pad").get<int64_t>());
}

// BuildInputs: ids, padding mask, image mask and get_rope_index positions (real tokens).
void CheckInputs(const Scenario& s) {
  const auto& in = s.inputs();
  EXPECT_TRUE(torch::equal(in.input_ids, s.Io("input_ids"))) << s.name() << " input_ids";
  EXPECT_TRUE(torch::equal(in.mask, s.Mask())) << s.name() << " attention_mask";
  EXPECT_TRUE(torch::equal(in.image_mask, s.Io("mm_token_type_ids").to(torch::kBool))) << s.name() << " image mask";
  const auto mask = s.Mask().unsqueeze(0).expand({3, -1, -1});
  EXPECT_TRUE(torch::equal(in.position_ids.index({mask}), s.Io("position_ids").index({mask})))
      << s.name() << " position_ids";
  // rope_deltas = max position + 1 - length. transformers 4.57 and 5.x before the mm_token_type_ids rewrite
  // of get_rope_index subtract the padded length, later trees the real one (the public set); the positions
  // are the same in both, so either definition is accepted, for the whole batch.
  auto max_plus_one = std::get<0>(in.position_ids.masked_fill(~mask, 0).amax(0).max(1)) + 1;
  const auto expected = s.Io("rope_deltas").squeeze(1);
  EXPECT_TRUE(torch::equal(max_plus_one - s.Mask().sum(1), expected) ||
              torch::equal(max_plus_one - s.Mask().size(1), expected))
      << s.name() << " rope_deltas";
}

void CheckVision(const Scenario& s) {
  const auto& vision = s.trace().vision;
  const auto& f = s.fixture();
  EXPECT_TRUE(Near(s.name() + ".vision.patch_embeds", vision.patch_embeds, s.Io("vision.patch_embeds")));
  EXPECT_TRUE(Near(s.name() + ".vision.pos_embeds", vision.pos_embeds, s.Io("vision.pos_embeds")));
  EXPECT_TRUE(
      Near(s.name() + ".vision.rotary_angles", f.model->visual->RotaryAngles(s.grids()), s.Io("vision.rotary_angles")));
  const auto& blocks = s.Io("vision.block_outputs");
  ASSERT_EQ(static_cast<int64_t>(vision.block_outputs.size()), blocks.size(0));
  for (int64_t i = 0; i < blocks.size(0); ++i) {
    EXPECT_TRUE(Near(s.name() + ".vision.block_outputs[" + std::to_string(i) + "]",
                     vision.block_outputs[static_cast<size_t>(i)], blocks[i]));
  }
  int64_t offset = 0;
  for (size_t i = 0; i < s.grids().size(); ++i) {
    const int64_t n = s.grids()[i].Tokens(f.config.spatial_merge_size);
    EXPECT_TRUE(Near(s.name() + ".vision.image_embeds." + std::to_string(i), vision.embeds.slice(0, offset, offset + n),
                     s.Io("vision.image_embeds." + std::to_string(i))));
    offset += n;
  }
  EXPECT_EQ(offset, vision.embeds.size(0));
  const auto& deepstack = s.Io("vision.deepstack");
  ASSERT_EQ(static_cast<int64_t>(vision.deepstack.size()), deepstack.size(0));
  for (int64_t j = 0; j < deepstack.size(0); ++j) {
    EXPECT_TRUE(Near(s.name() + ".vision.deepstack[" + std::to_string(j) + "]",
                     vision.deepstack[static_cast<size_t>(j)], deepstack[j]));
  }
}

void CheckText(const Scenario& s) {
  const auto& text = s.trace().text;
  const auto& c = s.fixture().config;
  const auto mask = s.Mask();
  EXPECT_TRUE(Near(s.name() + ".text.inputs_embeds", s.trace().inputs_embeds, s.Io("text.inputs_embeds")));
  auto angles = InterleavedMropeAngles(s.inputs().position_ids, c.head_dim, c.rope_theta, c.mrope_section);
  auto emb = torch::cat({angles, angles}, -1);
  EXPECT_TRUE(Near(s.name() + ".text.rope_cos", Real(emb.cos(), mask), Real(s.Io("text.rope_cos"), mask)));
  EXPECT_TRUE(Near(s.name() + ".text.rope_sin", Real(emb.sin(), mask), Real(s.Io("text.rope_sin"), mask)));
  const auto& layers = s.Io("text.layer_outputs");
  ASSERT_EQ(static_cast<int64_t>(text.layer_outputs.size()), layers.size(0));
  for (int64_t i = 0; i < layers.size(0); ++i) {
    EXPECT_TRUE(Near(s.name() + ".text.layer_outputs[" + std::to_string(i) + "]",
                     Real(text.layer_outputs[static_cast<size_t>(i)], mask), Real(layers[i], mask)));
  }
  EXPECT_TRUE(Near(s.name() + ".text.prenorm", Real(text.prenorm, mask), Real(s.Io("text.prenorm"), mask)));
  EXPECT_TRUE(
      Near(s.name() + ".last_hidden_state", Real(text.last_hidden_state, mask), Real(s.Io("last_hidden_state"), mask)));
  // Against the float64 run: the float32 reference itself is ~5e-6 away.
  EXPECT_TRUE(Near(s.name() + ".last_hidden_state_f64", Real(text.last_hidden_state, mask),
                   Real(s.Io("last_hidden_state_f64"), mask)));
}

TEST_F(ParityQwen3Vl, SingleBuildInputs) { CheckInputs(Scenario("single")); }
TEST_F(ParityQwen3Vl, MultiBuildInputs) { CheckInputs(Scenario("multi")); }
TEST_F(ParityQwen3Vl, SingleVisionTower) { CheckVision(Scenario("single")); }
TEST_F(ParityQwen3Vl, MultiVisionTower) { CheckVision(Scenario("multi")); }
TEST_F(ParityQwen3Vl, SingleTextDecoder) { CheckText(Scenario("single")); }
TEST_F(ParityQwen3Vl, MultiTextDecoder) { CheckText(Scenario("multi")); }

// Max |a - b| and the fraction of values more than half a uint8 level apart, in [-1, 1] units.
std::pair<double, double> PixelDiff(const torch::Tensor& a, const torch::Tensor& b) {
  auto d = (a.to(torch::kFloat64) - b.to(torch::kFloat64)).abs();
  return {d.max().item<double>(), (d > 0.5 / 127.5).to(torch::kFloat64).mean().item<double>()};
}

// PIL's bicubic (the slow processor) and torch's antialiased bicubic (the fast one, which the port
// follows) differ by up to ~10 uint8 levels at about a fifth of the values (fixture README).
constexpr double kPixelMax = 12.0 / 127.5, kPixelFraction = 0.3;

TEST_F(ParityQwen3Vl, ImageProcessorSizesGridsAndPixels) {
  const auto& f = Fixture::Get();
  const auto hub = ReadHfQwen3VlConfig(FixtureDir());
  const int64_t factor = int64_t{hub.patch_size} * hub.spatial_merge_size;
  for (int i = 0;; ++i) {
    const std::string k = "." + std::to_string(i);
    if (!f.processor.tensors.count("image" + k)) {
      EXPECT_GE(i, 1);
      break;
    }
    const auto& u8 = f.processor.tensors.at("image" + k);
    const auto hw = f.processor.tensors.at("resized_hw" + k);
    EXPECT_EQ(SmartResize(u8.size(0), u8.size(1), factor, hub.min_pixels, hub.max_pixels),
              (std::pair<int64_t, int64_t>(hw[0].item<int64_t>(), hw[1].item<int64_t>())))
        << "image " << i;
    auto image = PreprocessQwen3VlImage(FromU8(u8), hub);
    const auto grid = Grids(f.processor.tensors.at("image_grid_thw" + k))[0];
    EXPECT_EQ(image.grid.t, grid.t);
    EXPECT_EQ(image.grid.h, grid.h);
    EXPECT_EQ(image.grid.w, grid.w);
    const auto& t0 = f.processor.tensors.at("pixel_values_t0" + k);
    const int64_t n = t0.size(0);
    auto expected = t0.unsqueeze(2).expand({n, 3, hub.temporal_patch_size, hub.patch_size, hub.patch_size});
    ASSERT_EQ(image.pixel_values.sizes(), expected.reshape({n, -1}).sizes());
    const auto [max, fraction] = PixelDiff(image.pixel_values, expected.reshape({n, -1}));
    std::cout << "[ParityQwen3Vl] image_processor image " << i << " max " << max * 127.5 << " levels, "
              << fraction * 100 << "% of values differ\n";
    EXPECT_LE(max, kPixelMax) << "image " << i;
    EXPECT_LE(fraction, kPixelFraction) << "image " << i;
  }
}

// Encode end to end from the uint8 images: everything exact but the resampled pixels.
void CheckEncode(const Scenario& s) {
  const auto& f = s.fixture();
  std::vector<torch::Tensor> pixels;
  size_t next = 0;
  for (const auto& turn : s.ImageTurns()) {
    for (const auto& part : turn) {
      if (!part.image.defined()) continue;
      auto image = PreprocessQwen3VlImage(part.image, f.config);
      const auto& g = s.grids().at(next++);
      EXPECT_EQ(image.grid.h, g.h) << s.name();
      EXPECT_EQ(image.grid.w, g.w) << s.name();
      pixels.push_back(image.pixel_values);
    }
  }
  const auto [max, fraction] = PixelDiff(torch::cat(pixels), s.Io("pixel_values"));
  std::cout << "[ParityQwen3Vl] " << s.name() << ".pixel_values max " << max * 127.5 << " levels, " << fraction * 100
            << "% of values differ\n";
  EXPECT_LE(max, kPixelMax) << s.name();
  EXPECT_LE(fraction, kPixelFraction) << s.name();
  auto out = f.encoder->EncodeTurns(s.ImageTurns());
  EXPECT_TRUE(torch::equal(out.mask, s.Mask())) << s.name();
  // The default hidden state is the last layer's (transformers 4.57's hidden_states[-1]).
  ASSERT_EQ(f.config.hidden_state, "last_layer");
  auto expected = Real(s.Io("text.prenorm"), s.Mask());
  const double rel = (Real(out.hidden, s.Mask()) - expected).norm().item<double>() / expected.norm().item<double>();
  std::cout << "[ParityQwen3Vl] " << s.name() << " Encode vs text.prenorm relative L2 " << rel << "\n";
  EXPECT_LT(rel, 0.05) << s.name();
  // Fed the reference's pixels, the same path is exact.
  auto exact = f.encoder->Forward(s.inputs(), s.Io("pixel_values"));
  EXPECT_TRUE(Near(s.name() + " Forward prenorm", Real(exact.text.prenorm, s.Mask()), expected));
}

TEST_F(ParityQwen3Vl, SingleEncodeFromImages) { CheckEncode(Scenario("single")); }
TEST_F(ParityQwen3Vl, MultiEncodeFromImages) { CheckEncode(Scenario("multi")); }

TEST_F(ParityQwen3Vl, HiddenStateOptionPicksPrenormOrFinalNorm) {
  const auto& f = Fixture::Get();
  Scenario s("single");
  for (const std::string which : {"last_layer", "final_norm"}) {
    VlmConfig c = f.config;
    c.hidden_state = which;
    Qwen3VlModel model(c);
    LoadQwen3VlWeights(*model, c.weights);
    Qwen3VlEncoder enc(model, BpeTokenizer::FromJson(ByteLevelTestTokenizerJson(), "t"));
    auto out = enc.EncodeTurns(s.ImageTurns());
    const auto mask = s.Mask();
    auto near = Real(s.Io(which == "last_layer" ? "text.prenorm" : "last_hidden_state"), mask);
    auto far = Real(s.Io(which == "last_layer" ? "last_hidden_state" : "text.prenorm"), mask);
    auto got = Real(out.hidden, mask);
    EXPECT_LT((got - near).norm().item<double>() * 5, (got - far).norm().item<double>()) << which;
  }
}

// A user points a model directory at a downloaded Qwen3-VL folder: the architecture, pixel bounds,
// weights and tokenizer all come from there, and Save leaves the folder alone.
TEST_F(ParityQwen3Vl, ModelDirectoryReadsAHuggingFaceFolder) {
  namespace fs = std::filesystem;
  const auto& f = Fixture::Get();
  const std::string root = testing::MakeTempDir("qwen3vl_hf_dir");
  const fs::path hf = fs::path(root) / "Qwen3-VL";
  fs::create_directories(hf);
  for (const auto& entry : fs::directory_iterator(FixtureDir())) {
    const auto name = entry.path().filename().string();
    if (name.rfind("model", 0) == 0 || name.find("config.json") != std::string::npos) {
      fs::copy_file(entry.path(), hf / name);
    }
  }
  std::ofstream(hf / "tokenizer.json") << ByteLevelTestTokenizerJson();
  ModelConfig c = PresetConfig("tiny");
  c.cair.enabled = true;
  c.cair.vlm_dim = c.vlm.hidden_dim = f.config.hidden_dim;
  const std::string dir = root + "/model";
  StwamModel::Random(c, 3)->Save(dir);
  c.vlm.hf_dir = "../Qwen3-VL";  // Relative to the model directory.
  c.vlm.min_pixels = 0;          // From preprocessor_config.json.
  c.vlm.max_pixels = 100352;     // ST-WAM's processor_max_pixels override.
  c.vlm.hidden_state = "final_norm";
  SaveConfigFile(c, dir + "/config.json");
  fs::remove(dir + "/" + PresetConfig("tiny").vlm.weights);
  fs::remove(dir + "/" + PresetConfig("tiny").vlm.tokenizer);

  auto model = StwamModel::Load(dir);
  ASSERT_TRUE(model->vlm());
  const auto& v = model->config().vlm;
  EXPECT_EQ(v.num_layers, f.config.num_layers);
  EXPECT_EQ(v.vision_dim, f.config.vision_dim);
  EXPECT_EQ(v.deepstack_layers, f.config.deepstack_layers);
  EXPECT_EQ(v.min_pixels, ReadHfQwen3VlConfig(FixtureDir()).min_pixels);
  EXPECT_EQ(v.max_pixels, c.vlm.max_pixels);  // Set explicitly, so kept.
  EXPECT_EQ(v.hidden_state, "final_norm");
  for (const auto& [k, t] : StateDict(*f.model)) EXPECT_TRUE(torch::equal(t, StateDict(*model->vlm()).at(k))) << k;
  Qwen3VlEncoder enc(model->vlm(), *model->vlm_tokenizer());
  Scenario s("single");
  auto exact = enc.Forward(s.inputs(), s.Io("pixel_values"));
  EXPECT_TRUE(Near("hf_dir model last_hidden_state", Real(exact.text.last_hidden_state, s.Mask()),
                   Real(s.Io("last_hidden_state"), s.Mask())));
  model->Save(dir);
  EXPECT_FALSE(fs::exists(dir + "/" + PresetConfig("tiny").vlm.weights));
  EXPECT_TRUE(fs::exists(hf / "model-00001-of-00002.safetensors"));
  fs::remove_all(root);
}

TEST_F(ParityQwen3Vl, HuggingFaceConfigErrorsNameTheField) {
  namespace fs = std::filesystem;
  const std::string dir = testing::MakeTempDir("qwen3vl_hf_bad");
  auto config = nlohmann::json::parse(std::ifstream(FixtureDir() + "/config.json"));
  fs::copy_file(FixtureDir() + "/preprocessor_config.json", dir + "/preprocessor_config.json");
  auto expect_error = [&](const nlohmann::json& j, const std::string& needle) {
    std::ofstream(dir + "/config.json", std::ios::trunc) << j.dump();
    try {
      ReadHfQwen3VlConfig(dir);
      ADD_FAILURE() << "expected an error naming " << needle;
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
    }
  };
  auto bad = config;
  bad["text_config"].erase("num_hidden_layers");
  expect_error(bad, "num_hidden_layers");
  bad = config;
  bad["text_config"]["rope_scaling"]["mrope_interleaved"] = false;
  expect_error(bad, "mrope_interleaved");
  bad = config;
  bad["vision_config"]["out_hidden_size"] = 65;
  expect_error(bad, "out_hidden_size");
  // transformers 5 writes rope_parameters instead of rope_theta + rope_scaling.
  auto v5 = config;
  v5["text_config"]["rope_parameters"] = v5["text_config"]["rope_scaling"];
  v5["text_config"]["rope_parameters"]["rope_theta"] = 1234.0;
  v5["text_config"].erase("rope_scaling");
  std::ofstream(dir + "/config.json", std::ios::trunc) << v5.dump();
  EXPECT_DOUBLE_EQ(ReadHfQwen3VlConfig(dir).rope_theta, 1234.0);
  fs::remove_all(dir);
}

}  // namespace
}  // namespace stwam
