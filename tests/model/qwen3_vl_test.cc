#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>

#include "model/config.h"
#include "model/encoders/bpe_tokenizer.h"
#include "model/encoders/qwen3_vl/image_processor.h"
#include "model/encoders/qwen3_vl/qwen3_vl_encoder.h"
#include "model/encoders/qwen3_vl/text_decoder.h"
#include "model/encoders/qwen3_vl/vision_tower.h"
#include "model/io/safetensors.h"
#include "model/policy.h"
#include "model/stwam_model.h"
#include "test_util.h"

namespace stwam {
namespace {

VlmConfig Tiny() { return PresetConfig("tiny").vlm; }

int64_t Count(const torch::nn::Module& m) {
  int64_t n = 0;
  for (const auto& p : m.parameters()) n += p.numel();
  return n;
}

// Random weights with the same rule StwamModel uses (matrices N(0, 1/fan_in), norms 1, biases 0).
Qwen3VlModel RandomModel(const VlmConfig& c, uint64_t seed) {
  torch::manual_seed(seed);
  Qwen3VlModel m(c);
  torch::NoGradGuard no_grad;
  for (auto& item : m->named_parameters()) {
    auto& p = item.value();
    const std::string leaf = item.key().substr(item.key().rfind('.') + 1);
    if (leaf == "bias") {
      p.normal_(0.0, 0.02);
    } else if (p.dim() >= 2) {
      p.normal_(0.0, 1.0 / std::sqrt(static_cast<double>(p.numel() / p.size(0))));
    } else {
      p.uniform_(0.8, 1.2);
    }
  }
  m->eval();
  return m;
}

Qwen3VlEncoder MakeEncoder(const Qwen3VlModel& m) {
  return Qwen3VlEncoder(m, BpeTokenizer::FromJson(ByteLevelTestTokenizerJson(), "test tokenizer"));
}

TEST(Qwen3VlImageProcessor, SmartResizeSizes) {
  // LIBERO's 224x448 is exactly max_pixels (100352 = 98 merged 32x32 cells): unchanged.
  EXPECT_EQ(SmartResize(224, 448, 32, 65536, 100352), (std::pair<int64_t, int64_t>(224, 448)));
  // RoboTwin 384x320 = 122880 > max: beta = sqrt(122880/100352) = 1.10657; floor(347.0/32)*32 = 320,
  // floor(289.2/32)*32 = 288.
  EXPECT_EQ(SmartResize(384, 320, 32, 65536, 100352), (std::pair<int64_t, int64_t>(320, 288)));
  // 480x640: beta = 1.74964; floor(274.3/32) = 8 -> 256, floor(365.8/32) = 11 -> 352.
  EXPECT_EQ(SmartResize(480, 640, 32, 65536, 100352), (std::pair<int64_t, int64_t>(256, 352)));
  // 64x96 < min: beta = sqrt(65536/6144) = 3.26599; ceil(209.0/32) = 7 -> 224, ceil(313.5/32) = 10 -> 320.
  EXPECT_EQ(SmartResize(64, 96, 32, 65536, 100352), (std::pair<int64_t, int64_t>(224, 320)));
  // Rounding to the nearest multiple: 100 -> 96, 150 -> 160 (4.6875 -> 5).
  EXPECT_EQ(SmartResize(100, 150, 32, 1024, 1 << 20), (std::pair<int64_t, int64_t>(96, 160)));
  // No lower bound on a side beyond the pixel budget (9 rounds to 0, then the min-pixel branch scales
  // up: beta = sqrt(1024 / 900), ceil(9.6 / 32) = 1 -> 32, ceil(106.7 / 32) = 4 -> 128).
  EXPECT_EQ(SmartResize(9, 100, 32, 1024, 1 << 20), (std::pair<int64_t, int64_t>(32, 128)));
  // Scaling down never takes a side below the factor: 20x3000 over 8192 pixels has beta 2.706,
  // floor(0.23) = 0 -> clamped to 32, floor(34.6) = 34 -> 1088.
  EXPECT_EQ(SmartResize(20, 3000, 32, 1024, 8192), (std::pair<int64_t, int64_t>(32, 1088)));
  EXPECT_THROW(SmartResize(10, 2100, 32, 1024, 1 << 30), std::invalid_argument);
  EXPECT_THROW(SmartResize(0, 100, 32, 1024, 1 << 20), std::invalid_argument);
}

TEST(Qwen3VlImageProcessor, PatchLayoutAndNormalization) {
  VlmConfig c = Tiny();  // patch 8, merge 2, temporal 2.
  c.min_pixels = 16;
  // Integer pixel values u in [0, 255] survive the [-1,1] -> uint8 round trip exactly.
  auto u = torch::arange(3 * 32 * 48, torch::kFloat32).remainder(256).view({1, 3, 32, 48});
  auto out = PreprocessQwen3VlImages(u / 127.5 - 1.0, c);
  ASSERT_EQ(out.grid_h, 4);
  ASSERT_EQ(out.grid_w, 6);
  ASSERT_EQ(out.pixel_values.sizes(), (std::vector<int64_t>{1, 24, 3 * 2 * 8 * 8}));
  auto px = out.pixel_values[0];
  // Row 7: merge block (0, 1) [blocks are 2x2 patches, 3 blocks per row], intra (1, 1) -> patch (1, 3).
  // Row 13: block (1, 0), intra (0, 1) -> patch (2, 1).
  const std::vector<std::array<int64_t, 3>> rows = {{0, 0, 0}, {7, 1, 3}, {13, 2, 1}, {23, 3, 5}};
  for (const auto& [row, ph, pw] : rows) {
    for (int64_t ch : {0, 2})
      for (int64_t t : {0, 1})
        for (int64_t y : {0, 5})
          for (int64_t x : {0, 7}) {
            const int64_t col = ((ch * 2 + t) * 8 + y) * 8 + x;
            const double value = u[0][ch][ph * 8 + y][pw * 8 + x].item<double>();
            EXPECT_NEAR(px[row][col].item<double>(), (value / 255.0 - 0.5) / 0.5, 1e-6)
                << "row " << row << " col " << col;
          }
  }
  // A resized image has the smart size: 64x96 under min_pixels 4096 -> 64x96 (no change); min 16384
  // -> beta 1.633: ceil(104.5/16) = 7 -> 112, ceil(156.8/16) = 10 -> 160.
  c.min_pixels = 16384;
  c.max_pixels = 1 << 20;
  auto resized = PreprocessQwen3VlImages(torch::zeros({2, 3, 64, 96}), c);
  EXPECT_EQ(resized.resized_height, 112);
  EXPECT_EQ(resized.resized_width, 160);
  EXPECT_EQ(resized.pixel_values.sizes(), (std::vector<int64_t>{2, 14 * 20, 384}));
  EXPECT_NEAR(resized.pixel_values.abs().max().item<double>(), 1.0 / 255.0, 1e-6);  // 0 -> u8 128 -> 1/255.
}

TEST(Qwen3VlVisionTower, MergeOrderAndRotaryTable) {
  auto coords = MergeOrderCoordinates(4, 6, 2);
  // Token 2: block (0,0), intra (1,0); token 5: block (0,1), intra (0,1); token 12: block (1,0), intra (0,0).
  EXPECT_EQ(coords[2][0].item<int64_t>(), 1);
  EXPECT_EQ(coords[2][1].item<int64_t>(), 0);
  EXPECT_EQ(coords[5][0].item<int64_t>(), 0);
  EXPECT_EQ(coords[5][1].item<int64_t>(), 3);
  EXPECT_EQ(coords[12][0].item<int64_t>(), 2);
  EXPECT_EQ(coords[12][1].item<int64_t>(), 0);

  Qwen3VlVisionTower tower(Tiny());  // head_dim 16 -> 8 rotary angles: 4 row frequencies, 4 column.
  auto angles = tower->RotaryAngles({{1, 4, 6}});
  ASSERT_EQ(angles.sizes(), (std::vector<int64_t>{24, 8}));
  for (int64_t k = 0; k < 4; ++k) {
    const double f = std::pow(10000.0, -2.0 * static_cast<double>(k) / 8.0);
    EXPECT_NEAR(angles[5][k].item<double>(), 0.0, 1e-7);
    EXPECT_NEAR(angles[5][4 + k].item<double>(), 3.0 * f, 1e-6);
    EXPECT_NEAR(angles[12][k].item<double>(), 2.0 * f, 1e-6);
  }
}

TEST(Qwen3VlVisionTower, PositionEmbeddingInterpolation) {
  // 8x8 table onto 4x3: rows at linspace(0,7,4) = 0, 7/3, 14/3, 7; columns at 0, 3.5, 7.
  auto [idx, w] = PositionInterpolation(4, 3, 8);
  ASSERT_EQ(idx.sizes(), (std::vector<int64_t>{4, 12}));
  EXPECT_TRUE(testing::AllClose(w.sum(0), torch::ones({12}), 1e-6, 0));
  // Patch (1, 1): row 2.333 -> rows 2/3 with weights 2/3, 1/3; column 3.5 -> 3/4 with 1/2 each.
  const int64_t p = 1 * 3 + 1;
  EXPECT_EQ(idx[0][p].item<int64_t>(), 2 * 8 + 3);
  EXPECT_EQ(idx[3][p].item<int64_t>(), 3 * 8 + 4);
  EXPECT_NEAR(w[0][p].item<double>(), (2.0 / 3.0) * 0.5, 1e-5);
  EXPECT_NEAR(w[2][p].item<double>(), (1.0 / 3.0) * 0.5, 1e-5);
  // Last patch sits exactly on the last table entry (ceil clamped to 7).
  EXPECT_EQ(idx[0][11].item<int64_t>(), 63);
  EXPECT_NEAR(w[0][11].item<double>(), 1.0, 1e-6);
}

TEST(Qwen3VlTextDecoder, InterleavedMropeAngles) {
  // head_dim 16, section (4, 2, 2): frequency j uses t for j in {0, 3, 6, 7}, h for {1, 4}, w for {2, 5}.
  auto pos = torch::tensor({5, 7, 11}, torch::kInt64).view({3, 1, 1});
  auto a = InterleavedMropeAngles(pos, 16, 1000.0, {4, 2, 2});
  ASSERT_EQ(a.sizes(), (std::vector<int64_t>{1, 1, 8}));
  const std::vector<double> which = {5, 7, 11, 5, 7, 11, 5, 5};
  for (int64_t j = 0; j < 8; ++j) {
    const double expected = which[static_cast<size_t>(j)] * std::pow(1000.0, -2.0 * static_cast<double>(j) / 16.0);
    EXPECT_NEAR(a[0][0][j].item<double>(), expected, 1e-5 * std::max(1.0, expected)) << "frequency " << j;
  }
  // The real model: (24, 20, 20) over 64 frequencies -> h at 1, 4, ..., 58; w at 2, ..., 59; t elsewhere.
  auto real = InterleavedMropeAngles(torch::tensor({1, 2, 3}, torch::kInt64).view({3, 1, 1}), 128, 1.0, {24, 20, 20});
  int counts[4] = {0, 0, 0, 0};
  for (int64_t j = 0; j < 64; ++j) counts[static_cast<int>(std::lround(real[0][0][j].item<double>()))]++;
  EXPECT_EQ(counts[1], 24);
  EXPECT_EQ(counts[2], 20);
  EXPECT_EQ(counts[3], 20);
  EXPECT_NEAR(real[0][0][58].item<double>(), 2.0, 0);
  EXPECT_NEAR(real[0][0][60].item<double>(), 1.0, 0);
}

TEST(Qwen3VlEncoder, InputsMasksAndPositions) {
  auto model = RandomModel(Tiny(), 1);
  auto enc = MakeEncoder(model);
  auto in = enc.BuildInputs({"pick", "put the cup in the sink"}, 4, 6);  // 2x3 merged = 6 image tokens.
  auto tok = BpeTokenizer::FromJson(ByteLevelTestTokenizerJson(), "t");
  const int64_t prefix = static_cast<int64_t>(tok.Encode("<|im_start|>user\n<|vision_start|>").size());
  ASSERT_EQ(prefix, 6);  // <|im_start|> u s er \n <|vision_start|>
  const int64_t len0 =
      prefix + 6 + static_cast<int64_t>(tok.Encode("<|vision_end|>pick<|im_end|>\n<|im_start|>assistant\n").size());
  const int64_t len1 =
      prefix + 6 +
      static_cast<int64_t>(
          tok.Encode("<|vision_end|>put the cup in the sink<|im_end|>\n<|im_start|>assistant\n").size());
  ASSERT_EQ(in.input_ids.sizes(), (std::vector<int64_t>{2, len1}));
  EXPECT_EQ(in.mask.sum(1)[0].item<int64_t>(), len0);
  EXPECT_EQ(in.mask.sum(1)[1].item<int64_t>(), len1);
  EXPECT_EQ(in.image_mask.sum(1)[0].item<int64_t>(), 6);
  EXPECT_TRUE(in.image_mask[1].slice(0, prefix, prefix + 6).all().item<bool>());
  ASSERT_EQ(in.grids.size(), 2u);
  EXPECT_EQ(in.grids[1].w, 6);
  EXPECT_EQ(in.input_ids[0][prefix].item<int64_t>(), 261);
  EXPECT_EQ(in.input_ids[0][prefix - 1].item<int64_t>(), 259);  // <|vision_start|>
  EXPECT_EQ(in.input_ids[0][prefix + 6].item<int64_t>(), 260);  // <|vision_end|>
  // Image token 4 = merged (1, 1): t = prefix, h = w = prefix + 1; text after resumes at prefix + 3.
  EXPECT_EQ(in.position_ids[0][1][prefix + 4].item<int64_t>(), prefix);
  EXPECT_EQ(in.position_ids[1][1][prefix + 4].item<int64_t>(), prefix + 1);
  EXPECT_EQ(in.position_ids[2][1][prefix + 4].item<int64_t>(), prefix + 1);
  EXPECT_EQ(in.position_ids[2][1][prefix + 2].item<int64_t>(), prefix + 2);
  for (int a = 0; a < 3; ++a) EXPECT_EQ(in.position_ids[a][1][prefix + 6].item<int64_t>(), prefix + 3);
  EXPECT_EQ(in.position_ids[0][1][len1 - 1].item<int64_t>(), prefix + 3 + (len1 - prefix - 6 - 1));
  EXPECT_EQ(in.position_ids[0][0][len1 - 1].item<int64_t>(), 1);  // Padded slot.
  ASSERT_EQ(in.attention.sizes(), (std::vector<int64_t>{2, 1, len1, len1}));
  EXPECT_TRUE(in.attention[0][0][len0 - 1].slice(0, 0, len0).all().item<bool>());
  EXPECT_FALSE(in.attention[0][0][len0 - 1].slice(0, len0).any().item<bool>());
  EXPECT_FALSE(in.attention[0][0][3][4].item<bool>());                  // Causal.
  EXPECT_EQ(in.attention[0][0][len1 - 1].sum().item<int64_t>(), len0);  // Padded query: the real keys only.
}

TEST(Qwen3VlEncoder, BatchedEqualsOneByOneAndMaskMarksRealTokens) {
  auto model = RandomModel(Tiny(), 2);
  auto enc = MakeEncoder(model);
  torch::manual_seed(3);
  auto images = torch::rand({2, 3, 64, 96}) * 2 - 1;
  const std::vector<std::string> prompts = {"open the top drawer and put the bowl inside", "stack"};
  auto batch = enc.Encode(images, prompts);
  ASSERT_EQ(batch.hidden.dim(), 3);
  EXPECT_EQ(batch.hidden.size(2), 48);
  EXPECT_TRUE(torch::isfinite(batch.hidden).all().item<bool>());
  for (int64_t i = 0; i < 2; ++i) {
    auto one = enc.Encode(images.slice(0, i, i + 1), {prompts[static_cast<size_t>(i)]});
    const int64_t len = one.hidden.size(1);
    EXPECT_EQ(batch.mask[i].sum().item<int64_t>(), len);
    EXPECT_TRUE(testing::AllClose(batch.hidden[i].slice(0, 0, len), one.hidden[0], 1e-5, 1e-4)) << "sample " << i;
  }
  // The image matters (vision tower + DeepStack), and so does the prompt.
  auto other = enc.Encode(-images, prompts);
  EXPECT_GT((other.hidden - batch.hidden).abs().max().item<double>(), 1e-3);
}

// Several images of different sizes in one turn, text between them: batching turns of different
// lengths and image counts gives each turn's own states on its real tokens.
TEST(Qwen3VlEncoder, TurnsWithSeveralImagesOfDifferentSizes) {
  auto model = RandomModel(Tiny(), 9);
  auto enc = MakeEncoder(model);
  torch::manual_seed(10);
  auto image = [](int64_t h, int64_t w) { return torch::rand({3, h, w}) * 2 - 1; };
  const std::vector<VisionLanguageTurn> turns = {
      {{image(64, 96), ""}, {torch::Tensor(), "left view"}, {image(32, 48), ""}, {torch::Tensor(), "what moved?"}},
      {{image(48, 48), ""}, {torch::Tensor(), "describe it"}}};
  auto batch = enc.EncodeTurns(turns);
  for (size_t i = 0; i < turns.size(); ++i) {
    auto one = enc.EncodeTurns({turns[i]});
    const int64_t len = one.hidden.size(1);
    EXPECT_EQ(batch.mask[static_cast<int64_t>(i)].sum().item<int64_t>(), len);
    EXPECT_TRUE(testing::AllClose(batch.hidden[static_cast<int64_t>(i)].slice(0, 0, len), one.hidden[0], 1e-5, 1e-4))
        << "turn " << i;
  }
  // Token layout of turn 0: two image blocks whose sizes follow their grids (tiny: patch 8, merge 2,
  // min_pixels 1024, so 64x96 -> 4x6 merged = 24 tokens and 32x48 -> 2x3 = 6 tokens).
  std::vector<std::vector<Qwen3VlSegment>> segments = {
      {{"", {1, 8, 12}}, {"left view", {1, 0, 0}}, {"", {1, 4, 6}}, {"what moved?", {1, 0, 0}}}};
  auto in = enc.BuildInputs(segments);
  EXPECT_EQ(in.image_mask.sum().item<int64_t>(), 24 + 6);
  ASSERT_EQ(in.grids.size(), 2u);
  EXPECT_EQ(in.mask[0].sum().item<int64_t>(), batch.mask[0].sum().item<int64_t>());
  // The second image starts after "<|vision_end|>left view<|vision_start|>", one position past the
  // first image's largest (max(4, 6) merged cells) plus that text.
  const auto rows = in.image_mask[0].nonzero().squeeze(1);
  const int64_t first = rows[0].item<int64_t>(), second = rows[24].item<int64_t>();
  const int64_t text = second - (first + 24);
  EXPECT_EQ(in.position_ids[0][0][second].item<int64_t>(), first + 6 + text);
}

TEST(Qwen3VlEncoder, ReducedPrecisionIsCloseToFloat32) {
  auto model = RandomModel(Tiny(), 4);
  auto enc = MakeEncoder(model);
  torch::manual_seed(5);
  auto images = torch::rand({1, 3, 64, 96}) * 2 - 1;
  auto ref = enc.Encode(images, {"close the microwave"});
  model->to(torch::kBFloat16);
  auto bf16 = enc.Encode(images, {"close the microwave"});
  EXPECT_EQ(bf16.hidden.scalar_type(), torch::kBFloat16);
  auto diff = (bf16.hidden.to(torch::kFloat32) - ref.hidden).norm().item<double>() / ref.hidden.norm().item<double>();
  EXPECT_LT(diff, 0.05) << "relative L2 difference bf16 vs fp32";
}

TEST(Qwen3VlWeights, ShardIndexRoundTripAndStrictKeys) {
  auto model = RandomModel(Tiny(), 6);
  const std::string dir = testing::MakeTempDir("qwen3vl_weights");
  const std::string index = dir + "/hf/model.safetensors.index.json";
  SaveQwen3VlWeights(*model, index);
  auto file = ReadSafetensors(dir + "/hf/model-00001-of-00001.safetensors");
  EXPECT_TRUE(file.tensors.count("model.visual.patch_embed.proj.weight"));
  EXPECT_TRUE(file.tensors.count("model.visual.deepstack_merger_list.1.linear_fc2.weight"));
  EXPECT_TRUE(file.tensors.count("model.language_model.layers.1.self_attn.k_norm.weight"));
  EXPECT_TRUE(file.tensors.count("model.language_model.norm.weight"));
  Qwen3VlModel loaded(Tiny());
  LoadQwen3VlWeights(*loaded, index);
  for (const auto& [k, t] : StateDict(*model)) EXPECT_TRUE(torch::equal(t, StateDict(*loaded).at(k))) << k;
  // lm_head is ignored; a missing key is named.
  auto tensors = file.tensors;
  tensors["lm_head.weight"] = torch::zeros({272, 48});
  tensors.erase("model.language_model.norm.weight");
  WriteSafetensors(dir + "/broken.safetensors", tensors);
  try {
    LoadQwen3VlWeights(*loaded, dir + "/broken.safetensors");
    FAIL() << "expected a WeightError";
  } catch (const WeightError& e) {
    EXPECT_NE(std::string(e.what()).find("model.language_model.norm.weight"), std::string::npos) << e.what();
  }
}

TEST(Qwen3VlParameterCount, MatchesModulesAndTheRealModelSize) {
  EXPECT_EQ(Qwen3VlParameterCount(Tiny()), Count(*Qwen3VlModel(Tiny())));
  EXPECT_EQ(Qwen3VlParameterCount(PresetConfig("demo").vlm), Count(*Qwen3VlModel(PresetConfig("demo").vlm)));
  // Qwen3-VL-4B-Instruct: 4.44B parameters (tied embeddings).
  const double paper = static_cast<double>(Qwen3VlParameterCount(PresetConfig("paper-libero").vlm));
  EXPECT_NEAR(paper / 4.44e9, 1.0, 0.01) << paper;
}

TEST(Qwen3VlPolicy, FullStwamWithCairRunsTheVlm) {
  ModelConfig config = PresetConfig("tiny");
  config.cair.enabled = true;
  auto model = StwamModel::Random(config, 7);
  ASSERT_TRUE(model->vlm());
  Qwen3VlEncoder enc(model->vlm(), *model->vlm_tokenizer());
  auto policy = Policy::FromModel(std::move(model), PolicyOptions{});
  torch::manual_seed(8);
  std::vector<PolicyQuery> batch(2);
  const std::vector<std::string> tasks = {"pick up the black bowl", "open the drawer"};
  for (size_t i = 0; i < batch.size(); ++i) {
    batch[i].image = torch::rand({3, config.image_height, config.image_width}) * 2 - 1;
    batch[i].state = torch::randn({config.state_dim}) * 0.1;
    batch[i].text = policy->EncodeInstruction(tasks[i]);
    batch[i].noise_seed = i;
  }
  auto out = policy->Act(batch);
  ASSERT_EQ(out.actions.sizes(), (std::vector<int64_t>{2, config.action_horizon, config.action_dim}));
  EXPECT_TRUE(torch::isfinite(out.actions).all().item<bool>());
  EXPECT_GT(out.timings.vlm, 0.0);
  // The same hidden states handed in per query give the same actions: the policy really ran the VLM.
  auto states = enc.Encode(torch::stack({batch[0].image, batch[1].image}), tasks);
  for (int64_t i = 0; i < 2; ++i) {
    const int64_t len = states.mask[i].sum().item<int64_t>();
    batch[static_cast<size_t>(i)].vlm_hidden = states.hidden[i].slice(0, 0, len);
    batch[static_cast<size_t>(i)].vlm_mask = torch::ones({len}, torch::kBool);
  }
  auto given = policy->Act(batch);
  EXPECT_TRUE(testing::AllClose(given.actions, out.actions, 1e-4, 1e-4));
  // Save/Load keeps the VLM and its tokenizer.
  const std::string dir = testing::MakeTempDir("qwen3vl_policy");
  policy->Save(dir);
  EXPECT_TRUE(std::filesystem::exists(dir + "/vlm.safetensors"));
  EXPECT_TRUE(std::filesystem::exists(dir + "/vlm_tokenizer.json"));
  auto reloaded = Policy::Load(dir, PolicyOptions{});
  for (auto& q : batch) {
    q.vlm_hidden = torch::Tensor();
    q.vlm_mask = torch::Tensor();
  }
  auto again = reloaded->Act(batch);
  EXPECT_TRUE(testing::AllClose(again.actions, out.actions, 1e-4, 1e-4));
}

TEST(Qwen3VlConfig, JsonRoundTripAndValidation) {
  ModelConfig c = PresetConfig("tiny");
  c.cair.enabled = true;
  auto back = ConfigFromJson(ConfigToJson(c));
  EXPECT_EQ(back.vlm.mrope_section, c.vlm.mrope_section);
  EXPECT_EQ(back.vlm.deepstack_layers, c.vlm.deepstack_layers);
  EXPECT_EQ(back.vlm.max_pixels, c.vlm.max_pixels);
  EXPECT_EQ(back.vlm.tokenizer, c.vlm.tokenizer);
  auto expect_invalid = [](ModelConfig bad, const std::string& field) {
    try {
      bad.Validate();
      ADD_FAILURE() << "expected invalid config for " << field;
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find(field), std::string::npos) << e.what();
    }
  };
  ModelConfig bad = c;
  bad.vlm.mrope_section = {4, 2, 1};
  expect_invalid(bad, "vlm.mrope_section");
  bad = c;
  bad.vlm.hidden_dim = 64;
  expect_invalid(bad, "vlm.hidden_dim");
  bad = c;
  bad.vlm.num_kv_heads = 3;
  expect_invalid(bad, "vlm.num_heads");
  bad = c;
  bad.vlm.deepstack_layers = {3, 1};
  expect_invalid(bad, "vlm.deepstack_layers");
  bad = c;
  bad.vlm.hidden_state = "middle";
  expect_invalid(bad, "vlm.hidden_state");
  bad = c;
  bad.vlm.min_pixels = 0;  // Only with hf_dir, which supplies it.
  expect_invalid(bad, "vlm.min_pixels");
  EXPECT_EQ(ConfigFromJson(ConfigToJson(c)).vlm.hidden_state, "last_layer");
  c.vlm.hidden_state = "final_norm";  // What a converted checkpoint trained under transformers 5 declares.
  EXPECT_EQ(ConfigFromJson(ConfigToJson(c)).vlm.hidden_state, "final_norm");
  const auto paper = PresetConfig("paper-libero").vlm;
  EXPECT_EQ(paper.hidden_dim, 2560);
  EXPECT_EQ(paper.num_layers, 36);
  EXPECT_EQ(paper.deepstack_layers, (std::vector<int>{5, 11, 17}));
  EXPECT_EQ(paper.max_pixels, 100352);
}

}  // namespace
}  // namespace stwam
