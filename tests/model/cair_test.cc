#include "model/cair.h"

#include <gtest/gtest.h>

#include <limits>
#include <nlohmann/json.hpp>

#include "fixture_config.h"
#include "model/io/safetensors.h"
#include "test_util.h"

namespace stwam {
namespace {

// The fixture's tiny adapter: d_q 48, resampler 64, 4 heads, 2 layers, 8 tokens, dino 64, text 40, 4 frames.
CairConfig TinyConfig() {
  CairConfig config;
  config.vlm_dim = 48;
  config.resampler_dim = 64;
  config.num_heads = 4;
  config.num_layers = 2;
  config.num_output_tokens = 8;
  config.eps = 1e-5;
  return config;
}
constexpr int kDino = 64, kText = 40, kFrames = 4;

double MaxAbsDiff(const torch::Tensor& a, const torch::Tensor& b) {
  return (a.to(torch::kDouble) - b.to(torch::kDouble)).abs().max().item<double>();
}

// Random adapter with non-trivial norms (LayerNorm 1/0 defaults would hide affine bugs).
CairAdapter RandomAdapter(uint64_t seed) {
  torch::manual_seed(seed);
  CairAdapter adapter(TinyConfig(), kDino, kText, kFrames);
  torch::NoGradGuard no_grad;
  for (auto& p : adapter->parameters()) p.add_(torch::randn_like(p) * 0.2);
  return adapter;
}

// Mask [B,L] bool with sample b real on [0, lengths[b]).
torch::Tensor RightPaddedMask(const std::vector<int64_t>& lengths, int64_t l) {
  auto positions = torch::arange(l).unsqueeze(0);
  return positions < torch::tensor(lengths).unsqueeze(1);
}

// ---------------------------------------------------------------------------------------------
// Parity with the official adapter.

// The adapter of cair.* as its metadata describes it.
CairAdapter FixtureAdapter(const SafetensorsFile& io) {
  const auto j = testing::FixtureConfig(io);
  return CairAdapter(testing::CairFromFixture(j), j.at("dino_dim").get<int>(), j.at("text_dim").get<int>(),
                     j.at("max_history_frames").get<int>());
}

TEST(ParityCair, ResampledHistoryAndIntentTokens) {
  STWAM_REQUIRE_FIXTURE("cair.io.safetensors");
  auto weights = testing::LoadFixture("cair.weights.safetensors");
  auto io = testing::LoadFixture("cair.io.safetensors");
  CairAdapter adapter = FixtureAdapter(io);
  LoadCairWeights(*adapter, weights.tensors, "cair.weights.safetensors");
  torch::NoGradGuard no_grad;
  CairIntermediates mid;
  const auto& t = io.tensors;
  // The int64 mask of the fixture, as the Qwen processor gives it.
  auto intent =
      adapter->Forward(t.at("qwen_hidden_states"), t.at("qwen_attention_mask"), t.at("history_dino_latents"), &mid);

  EXPECT_TRUE(testing::AllClose(mid.qwen_resampled_tokens, t.at("qwen_resampled_tokens"), 1e-4, 0));
  EXPECT_TRUE(testing::AllClose(mid.history_tokens, t.at("history_tokens"), 1e-4, 0));
  EXPECT_TRUE(testing::AllClose(intent, t.at("intent_tokens"), 1e-4, 0));
  std::cout << "[cair parity] max abs diff: qwen_resampled_tokens "
            << MaxAbsDiff(mid.qwen_resampled_tokens, t.at("qwen_resampled_tokens")) << ", history_tokens "
            << MaxAbsDiff(mid.history_tokens, t.at("history_tokens")) << ", intent_tokens "
            << MaxAbsDiff(intent, t.at("intent_tokens")) << "\n";
}

TEST(ParityCair, ActionPathCheckpointIntentTokens) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.io.safetensors");
  auto weights = testing::LoadFixture("stwam_action_path.weights.safetensors");
  auto io = testing::LoadFixture("stwam_action_path.io.safetensors");
  const ModelConfig model = testing::ActionPathModelConfig(testing::FixtureConfig(io));
  CairAdapter adapter(model.cair, model.dino.embed_dim, model.mot.text_dim, model.HistoryFrames());
  auto adapter_weights = SubMap(weights.tensors, "semantic_history_encoder.");
  ASSERT_FALSE(adapter_weights.empty());
  LoadCairWeights(*adapter, adapter_weights, "stwam_action_path.weights.safetensors");
  torch::NoGradGuard no_grad;
  const auto& t = io.tensors;
  auto intent = adapter->Forward(t.at("qwen_hidden_states"), t.at("qwen_attention_mask"), t.at("history_dino_latents"));
  EXPECT_TRUE(testing::AllClose(intent, t.at("intent_tokens"), 1e-4, 0));
  std::cout << "[cair action-path parity] intent_tokens max abs diff " << MaxAbsDiff(intent, t.at("intent_tokens"))
            << "\n";
}

// Half-precision weights run end to end and stay near the float32 reference (bf16 has ~3 digits).
TEST(ParityCair, BFloat16CloseToFloat32) {
  STWAM_REQUIRE_FIXTURE("cair.io.safetensors");
  auto weights = testing::LoadFixture("cair.weights.safetensors");
  auto io = testing::LoadFixture("cair.io.safetensors");
  CairAdapter adapter = FixtureAdapter(io);
  LoadCairWeights(*adapter, weights.tensors, "cair.weights.safetensors");
  adapter->to(torch::kBFloat16);
  torch::NoGradGuard no_grad;
  const auto& t = io.tensors;
  auto intent = adapter->Forward(t.at("qwen_hidden_states"), t.at("qwen_attention_mask"), t.at("history_dino_latents"));
  EXPECT_EQ(intent.scalar_type(), torch::kBFloat16);
  const auto& expected = t.at("intent_tokens");
  double scale = expected.abs().max().item<double>();
  double diff = MaxAbsDiff(intent, expected);
  std::cout << "[cair bf16] intent_tokens max abs diff " << diff << " (max |ref| " << scale << ")\n";
  EXPECT_LT(diff, 0.05 * scale);
}

// ---------------------------------------------------------------------------------------------
// Unit tests.

// Half precision on an accelerator (LibTorch's CPU kernels lack fp16 matmul); skipped without CUDA.
TEST(Cair, HalfPrecisionOnCudaTracksFloat32) {
  if (!torch::cuda::is_available()) GTEST_SKIP() << "no CUDA device";
  auto adapter = RandomAdapter(7);
  torch::NoGradGuard no_grad;
  auto hidden = torch::randn({2, 20, 48});
  auto mask = RightPaddedMask({20, 13}, 20);
  auto history = torch::randn({2, kDino, kFrames, 4, 6});
  auto reference = adapter->Forward(hidden, mask, history);
  double scale = reference.abs().max().item<double>();
  for (auto dtype : {torch::kFloat, torch::kHalf, torch::kBFloat16}) {
    adapter->to(torch::kCUDA, dtype);
    auto result = adapter->Forward(hidden.cuda(), mask.cuda(), history.cuda());
    EXPECT_EQ(result.scalar_type(), dtype);
    EXPECT_LT(MaxAbsDiff(result.cpu(), reference), (dtype == torch::kFloat ? 1e-4 : 0.05) * scale) << dtype;
  }
}

TEST(Cair, ParameterNamesAndShapesMatchOfficialAdapter) {
  CairAdapter adapter(TinyConfig(), kDino, kText, kFrames);
  auto state = StateDict(*adapter);
  EXPECT_EQ(state.size(), 42u);  // As many as the fixture's adapter_state_dict().
  EXPECT_EQ(state.at("qwen_queries").sizes(), torch::IntArrayRef({8, 64}));
  EXPECT_EQ(state.at("qwen_in.weight").sizes(), torch::IntArrayRef({64, 48}));
  EXPECT_EQ(state.at("qwen_attn.in_proj_weight").sizes(), torch::IntArrayRef({192, 64}));
  EXPECT_EQ(state.at("qwen_attn.in_proj_bias").sizes(), torch::IntArrayRef({192}));
  EXPECT_EQ(state.at("qwen_attn.out_proj.weight").sizes(), torch::IntArrayRef({64, 64}));
  EXPECT_EQ(state.at("history_time_embed.weight").sizes(), torch::IntArrayRef({4, 64}));
  EXPECT_EQ(state.at("fusion_layers.1.ffn.0.weight").sizes(), torch::IntArrayRef({64}));
  EXPECT_EQ(state.at("fusion_layers.1.ffn.1.weight").sizes(), torch::IntArrayRef({256, 64}));
  EXPECT_EQ(state.at("fusion_layers.1.ffn.3.weight").sizes(), torch::IntArrayRef({64, 256}));
  EXPECT_EQ(state.at("fusion_layers.0.q_norm.bias").sizes(), torch::IntArrayRef({64}));
  EXPECT_EQ(state.at("fusion_layers.0.h_norm.weight").sizes(), torch::IntArrayRef({64}));
  EXPECT_EQ(state.at("fusion_layers.0.attn.in_proj_weight").sizes(), torch::IntArrayRef({192, 64}));
  EXPECT_EQ(state.at("out.weight").sizes(), torch::IntArrayRef({40, 64}));
}

TEST(Cair, ParameterCountMatchesModule) {
  CairAdapter adapter(TinyConfig(), kDino, kText, kFrames);
  int64_t actual = 0;
  for (const auto& p : adapter->parameters()) actual += p.numel();
  EXPECT_EQ(CairParameterCount(TinyConfig(), kDino, kText, kFrames), actual);

  CairConfig one_layer = TinyConfig();
  one_layer.num_layers = 1;
  CairAdapter small(one_layer, 32, 24, 3);
  actual = 0;
  for (const auto& p : small->parameters()) actual += p.numel();
  EXPECT_EQ(CairParameterCount(one_layer, 32, 24, 3), actual);
}

TEST(Cair, ParameterCountPaperConfig) {
  CairConfig paper;  // Defaults: vlm 2560, resampler 1024, 8 heads, 2 layers, 8 tokens.
  EXPECT_EQ(CairParameterCount(paper, 384, 4096, 4), 36624384);  // "About 36.6M" in the reference.
}

TEST(Cair, PaddedSlotContentsDoNotMatter) {
  auto adapter = RandomAdapter(1);
  torch::NoGradGuard no_grad;
  auto hidden = torch::randn({2, 20, 48});
  auto mask = RightPaddedMask({20, 13}, 20);
  auto history = torch::randn({2, kDino, kFrames, 4, 6});
  auto reference = adapter->Forward(hidden, mask, history);

  auto garbage = hidden.clone();
  garbage.slice(0, 1, 2).slice(1, 13) = torch::randn({1, 7, 48}) * 1e4;
  EXPECT_TRUE(torch::equal(adapter->Forward(garbage, mask, history), reference));
  garbage[1][15][3] = std::numeric_limits<float>::quiet_NaN();
  garbage[1][19][0] = std::numeric_limits<float>::infinity();
  EXPECT_TRUE(torch::equal(adapter->Forward(garbage, mask, history), reference));
  // Integer masks (as the processor returns) mean the same as bool ones.
  EXPECT_TRUE(torch::equal(adapter->Forward(garbage, mask.to(torch::kInt64), history), reference));
}

TEST(Cair, BatchMatchesSingleSamplesOfDifferentLengths) {
  auto adapter = RandomAdapter(2);
  torch::NoGradGuard no_grad;
  const std::vector<int64_t> lengths{20, 13, 5};
  auto hidden = torch::randn({3, 20, 48});
  auto mask = RightPaddedMask(lengths, 20);
  auto history = torch::randn({3, kDino, kFrames, 4, 6});
  CairIntermediates batched_mid;
  auto batched = adapter->Forward(hidden, mask, history, &batched_mid);
  ASSERT_EQ(batched.sizes(), torch::IntArrayRef({3, 8, kText}));
  ASSERT_EQ(batched_mid.qwen_resampled_tokens.sizes(), torch::IntArrayRef({3, 8, 64}));
  ASSERT_EQ(batched_mid.history_tokens.sizes(), torch::IntArrayRef({3, kFrames * 24, 64}));
  for (int64_t b = 0; b < 3; ++b) {
    auto single_hidden = hidden.slice(0, b, b + 1).slice(1, 0, lengths[b]);
    auto single_mask = torch::ones({1, lengths[b]}, torch::kBool);
    auto single = adapter->Forward(single_hidden, single_mask, history.slice(0, b, b + 1));
    EXPECT_TRUE(testing::AllClose(batched.slice(0, b, b + 1), single, 1e-5, 1e-5)) << "sample " << b;
  }
  // Samples influence each other only through nothing: a different other sample leaves sample 0 as is.
  auto other = hidden.clone();
  other[2] = torch::randn({20, 48});
  EXPECT_TRUE(testing::AllClose(adapter->Forward(other, mask, history)[0], batched[0], 1e-6, 0));
}

TEST(Cair, LeftPaddingEqualsRightPadding) {
  auto adapter = RandomAdapter(3);
  torch::NoGradGuard no_grad;
  auto hidden = torch::randn({1, 9, 48});
  auto history = torch::randn({1, kDino, kFrames, 2, 3});
  auto right = adapter->Forward(torch::cat({hidden, torch::zeros({1, 4, 48})}, 1), RightPaddedMask({9}, 13), history);
  auto left_mask = torch::cat({torch::zeros({1, 4}, torch::kBool), torch::ones({1, 9}, torch::kBool)}, 1);
  auto left = adapter->Forward(torch::cat({torch::randn({1, 4, 48}), hidden}, 1), left_mask, history);
  EXPECT_TRUE(testing::AllClose(left, right, 1e-5, 1e-5));
}

TEST(Cair, FewerHistoryFramesUseLeadingTimeSlots) {
  auto adapter = RandomAdapter(4);
  torch::NoGradGuard no_grad;
  auto history = torch::randn({1, kDino, 2, 2, 2});
  CairIntermediates mid;
  adapter->Forward(torch::randn({1, 5, 48}), torch::ones({1, 5}, torch::kBool), history, &mid);
  // Token (t=1, h=0, w=1) = history_in(frame 1, pixel (0,1)) + time slot 1.
  auto expected = adapter->history_in(history.index({0, torch::indexing::Slice(), 1, 0, 1})) +
                  adapter->history_time_embed->weight[1];
  EXPECT_TRUE(testing::AllClose(mid.history_tokens[0][4 + 1], expected, 1e-6, 1e-6));
}

TEST(Cair, RejectsMalformedInputs) {
  auto adapter = RandomAdapter(5);
  torch::NoGradGuard no_grad;
  auto hidden = torch::randn({2, 6, 48});
  auto mask = torch::ones({2, 6}, torch::kBool);
  auto history = torch::randn({2, kDino, kFrames, 2, 2});
  EXPECT_THROW(adapter->Forward(torch::randn({2, 6, 47}), mask, history), std::invalid_argument);
  EXPECT_THROW(adapter->Forward(hidden, torch::ones({2, 5}, torch::kBool), history), std::invalid_argument);
  EXPECT_THROW(adapter->Forward(hidden, torch::ones({2, 6}, torch::kFloat), history), std::invalid_argument);
  EXPECT_THROW(adapter->Forward(hidden, mask, torch::randn({2, kDino, 5, 2, 2})), std::invalid_argument);
  EXPECT_THROW(adapter->Forward(hidden, mask, torch::randn({2, 63, kFrames, 2, 2})), std::invalid_argument);
  EXPECT_THROW(adapter->Forward(hidden, mask, torch::randn({1, kDino, kFrames, 2, 2})), std::invalid_argument);
  auto empty_sample = mask.clone();
  empty_sample[1] = false;
  try {
    adapter->Forward(hidden, empty_sample, history);
    ADD_FAILURE() << "expected std::invalid_argument for a sample without real tokens";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("vlm_mask"), std::string::npos) << e.what();
  }
  CairConfig bad = TinyConfig();
  bad.num_heads = 5;
  EXPECT_THROW(CairAdapter(bad, kDino, kText, kFrames), std::invalid_argument);
  EXPECT_THROW(CairParameterCount(TinyConfig(), kDino, kText, 0), std::invalid_argument);
}

TEST(Cair, StrictLoaderNamesMissingAndUnexpectedKeys) {
  auto source = RandomAdapter(6);
  TensorMap tensors;
  for (const auto& [name, tensor] : StateDict(*source)) tensors[name] = tensor.detach().clone();

  CairAdapter target(TinyConfig(), kDino, kText, kFrames);
  LoadCairWeights(*target, tensors, "ok.safetensors");
  for (const auto& [name, tensor] : StateDict(*target)) EXPECT_TRUE(torch::equal(tensor, tensors.at(name))) << name;

  auto missing = tensors;
  missing.erase("fusion_layers.1.ffn.3.bias");
  missing["vlm_model.lm_head.weight"] = torch::zeros({1});
  try {
    LoadCairWeights(*target, missing, "bad.safetensors");
    ADD_FAILURE() << "expected WeightError";
  } catch (const WeightError& e) {
    std::string message = e.what();
    EXPECT_NE(message.find("bad.safetensors"), std::string::npos) << message;
    EXPECT_NE(message.find("fusion_layers.1.ffn.3.bias"), std::string::npos) << message;
    EXPECT_NE(message.find("vlm_model.lm_head.weight"), std::string::npos) << message;
  }
  auto misshaped = tensors;
  misshaped["history_time_embed.weight"] = torch::zeros({5, 64});
  EXPECT_THROW(LoadCairWeights(*target, misshaped, "shape.safetensors"), WeightError);
}

TEST(Cair, HistoryIndicesClamp) {
  const std::vector<int> offsets{-24, -16, -8, -1};
  EXPECT_EQ(HistoryIndices(30, offsets, 0), (std::vector<int64_t>{6, 14, 22, 29}));
  EXPECT_EQ(HistoryIndices(24, offsets, 0), (std::vector<int64_t>{0, 8, 16, 23}));
  EXPECT_EQ(HistoryIndices(10, offsets, 0), (std::vector<int64_t>{0, 0, 2, 9}));
  // First frame of an episode: every slot is a copy of it.
  EXPECT_EQ(HistoryIndices(0, offsets, 0), (std::vector<int64_t>{0, 0, 0, 0}));
  // Episode starting at a global index (training-style lower bound).
  EXPECT_EQ(HistoryIndices(110, offsets, 100), (std::vector<int64_t>{100, 100, 102, 109}));
  // Offsets 0 and positive ones never go past the latest frame.
  EXPECT_EQ(HistoryIndices(5, {-8, -4, 0, 3}, 0), (std::vector<int64_t>{0, 1, 5, 5}));
  EXPECT_TRUE(HistoryIndices(5, {}, 0).empty());
  EXPECT_THROW(HistoryIndices(3, offsets, 4), std::invalid_argument);
}

}  // namespace
}  // namespace stwam
