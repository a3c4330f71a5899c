#include "model/policy.h"

#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>

#include "fixture_config.h"
#include "model/io/safetensors.h"
#include "model/normalizer.h"
#include "test_util.h"

namespace stwam {
namespace {

namespace fs = std::filesystem;

// The parity fixtures' model as its metadata describes it, CAIR on, and contexts supplied
// precomputed (no text encoder in the directory).
ModelConfig FixtureModelConfig() {
  return testing::ActionPathModelConfig(
      testing::FixtureConfig(testing::LoadFixture("stwam_action_path.weights.safetensors")));
}

TEST(ParityPolicy, OfficialCheckpointGivesOfficialActions) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.io.safetensors");
  auto io = testing::LoadFixture("stwam_action_path.io.safetensors").tensors;
  const ModelConfig config = FixtureModelConfig();
  ASSERT_LT(io.at("proprio").abs().max().item<float>(), 5.0f);  // The identity normaliser clamps at 5.
  for (const char* file : {"stwam_action_path.ckpt.pt", "stwam_action_path.weights.safetensors"}) {
    SCOPED_TRACE(file);
    auto dir = testing::ActionPathModelDir(file);
    for (bool cache : {true, false}) {
      PolicyOptions options;
      options.static_cache = cache;
      auto policy = Policy::Load(dir, options);
      auto out = policy->Act({testing::ActionPathQuery(io)});
      ASSERT_EQ(out.actions.sizes(), (std::vector<int64_t>{1, config.action_horizon, config.action_dim}));
      EXPECT_TRUE(testing::AllClose(out.actions[0], io.at(cache ? "action" : "action_uncached"), 1e-4, 1e-4));
      EXPECT_TRUE(testing::AllClose(out.current_dino.unsqueeze(2), io.at("first_frame_dino_latents"), 1e-4, 1e-4));
    }
    fs::remove_all(dir);
  }
}

TEST(Policy, ParseDtypeTakesBothSpellingsAndNamesTheChoices) {
  EXPECT_EQ(ParseDtype("float32"), torch::kFloat32);
  EXPECT_EQ(ParseDtype("fp32"), torch::kFloat32);
  EXPECT_EQ(ParseDtype("bfloat16"), torch::kBFloat16);
  EXPECT_EQ(ParseDtype("bf16"), torch::kBFloat16);
  EXPECT_EQ(ParseDtype("float16"), torch::kFloat16);
  EXPECT_EQ(ParseDtype("fp16"), torch::kFloat16);
  try {
    ParseDtype("fp8");
    FAIL() << "fp8 accepted";
  } catch (const std::invalid_argument& e) {
    EXPECT_STREQ(e.what(), "dtype must be float32, bfloat16 or float16 (or fp32, bf16, fp16), not 'fp8'");
  }
}

TEST(Policy, BatchedEqualsOneByOneAndSeedsAreDeterministic) {
  auto policy = Policy::Random(PresetConfig("tiny"), 42);
  auto a = policy->EncodeInstruction("open the drawer");
  auto b = policy->EncodeInstruction("push the cube to the green target");
  std::vector<PolicyQuery> batch = {testing::RandomQuery(*policy, a, 1), testing::RandomQuery(*policy, b, 2),
                                    testing::RandomQuery(*policy, a, 3)};
  auto batched = policy->Act(batch);
  ASSERT_EQ(batched.actions.sizes(), (std::vector<int64_t>{3, 32, 7}));
  for (size_t i = 0; i < batch.size(); ++i) {
    auto single = policy->Act({batch[i]});
    EXPECT_TRUE(testing::AllClose(batched.actions[i], single.actions[0], 1e-5, 1e-5)) << "query " << i;
  }
  EXPECT_GT((batched.actions[0] - batched.actions[2]).abs().max().item<float>(), 1e-4);
  auto again = policy->Act({batch[0]});
  EXPECT_TRUE(torch::equal(again.actions[0], policy->Act({batch[0]}).actions[0]));
  auto other_seed = batch[0];
  other_seed.noise_seed = 99;
  EXPECT_GT((policy->Act({other_seed}).actions[0] - again.actions[0]).abs().max().item<float>(), 1e-4);
}

// Act runs in inference mode, but what it returns is ordinary tensors: a caller may change them in
// place (the server writes RTC prefixes and history slots), and autograd may see them later.
TEST(Policy, ResultsAreOrdinaryTensorsCallersMayChange) {
  auto policy = Policy::Random(PresetConfig("tiny"), 42);
  auto text = policy->EncodeInstruction("open the drawer");
  auto out = policy->Act({testing::RandomQuery(*policy, text, 1)});
  EXPECT_FALSE(out.actions.is_inference());
  EXPECT_FALSE(out.current_dino.is_inference());
  const auto before = out.actions.clone();
  out.actions.add_(1.0);
  out.current_dino.zero_();
  EXPECT_TRUE(testing::AllClose(out.actions, before + 1.0, 1e-6, 1e-6));
  // A second call is not affected by the first one's results being changed.
  EXPECT_TRUE(torch::equal(policy->Act({testing::RandomQuery(*policy, text, 1)}).actions, before));
}

// action_noise_scale scales the flow's starting noise: at 0 the chunk no longer depends on the
// noise seed; in between it differs from both ends.
TEST(Policy, ActionNoiseScaleScalesTheStartingNoise) {
  auto chunk = [](double scale, uint64_t seed) {
    ModelConfig c = PresetConfig("tiny");
    c.action_noise_scale = scale;
    auto policy = Policy::Random(c, 42);
    auto q = testing::RandomQuery(*policy, policy->EncodeInstruction("open the drawer"), 1);
    q.noise_seed = seed;
    return policy->Act({q}).actions[0];
  };
  const auto zero_a = chunk(0.0, 5), zero_b = chunk(0.0, 6);
  EXPECT_TRUE(torch::equal(zero_a, zero_b));
  const auto half = chunk(0.5, 5), full = chunk(1.0, 5);
  EXPECT_GT((half - zero_a).abs().max().item<float>(), 1e-4);
  EXPECT_GT((half - full).abs().max().item<float>(), 1e-4);
  EXPECT_GT((chunk(1.0, 6) - full).abs().max().item<float>(), 1e-4);
}

TEST(Policy, SavedDirectoryLoadsBackToTheSameModel) {
  for (const char* checkpoint : {"model.safetensors", "model.pt"}) {
    SCOPED_TRACE(checkpoint);
    ModelConfig config = PresetConfig("tiny");
    config.checkpoint = checkpoint;
    auto policy = Policy::Random(config, 7);
    auto dir = testing::MakeTempDir("saved-model");
    policy->Save(dir);
    auto loaded = Policy::Load(dir);
    auto text = policy->EncodeInstruction("stack the blocks");
    auto text2 = loaded->EncodeInstruction("stack the blocks");
    EXPECT_TRUE(torch::equal(text->context, text2->context));
    auto q = testing::RandomQuery(*policy, text, 5);
    auto q2 = q;
    q2.text = text2;
    EXPECT_TRUE(testing::AllClose(loaded->Act({q2}).actions, policy->Act({q}).actions, 1e-6, 1e-6));
    fs::remove_all(dir);
  }
}

TEST(Policy, BadCheckpointsAreNamedErrors) {
  auto policy = Policy::Random(PresetConfig("tiny"), 1);
  auto dir = testing::MakeTempDir("bad-model");
  policy->Save(dir);
  const std::string ckpt = dir + "/model.safetensors";
  auto tensors = ReadSafetensors(ckpt).tensors;

  auto missing = tensors;
  missing.erase("mot.mixtures.action.head.weight");
  WriteSafetensors(ckpt, missing);
  try {
    Policy::Load(dir);
    FAIL() << "expected WeightError";
  } catch (const WeightError& e) {
    EXPECT_NE(std::string(e.what()).find("mixtures.action.head.weight"), std::string::npos) << e.what();
  }

  auto wrong = tensors;
  wrong["proprio_encoder.weight"] = torch::zeros({40, 9});
  WriteSafetensors(ckpt, wrong);
  try {
    Policy::Load(dir);
    FAIL() << "expected WeightError";
  } catch (const WeightError& e) {
    EXPECT_NE(std::string(e.what()).find("proprio_encoder.weight: file [40,9], model [40,8]"), std::string::npos)
        << e.what();
  }

  WriteSafetensors(ckpt, tensors);
  std::string bytes;
  {
    std::ifstream in(ckpt, std::ios::binary);
    bytes.assign(std::istreambuf_iterator<char>(in), {});
  }
  std::ofstream(ckpt, std::ios::binary | std::ios::trunc).write(bytes.data(), bytes.size() / 2);
  EXPECT_THROW(Policy::Load(dir), WeightError);
  fs::remove_all(dir);
}

TEST(Policy, MalformedQueriesNameTheQueryAndField) {
  auto policy = Policy::Random(PresetConfig("tiny"), 1);
  auto text = policy->EncodeInstruction("lift the cube");
  auto good = testing::RandomQuery(*policy, text, 1);
  auto bad_image = good;
  bad_image.image = torch::zeros({3, 32, 32});
  try {
    policy->Act({good, bad_image});
    FAIL() << "expected invalid_argument";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("query 1: image"), std::string::npos) << e.what();
  }
  auto nan_state = good;
  nan_state.state = good.state.clone();
  nan_state.state[2] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_THROW(policy->Act({nan_state}), std::invalid_argument);
  auto short_state = good;
  short_state.state = torch::zeros({3});
  EXPECT_THROW(policy->Act({short_state}), std::invalid_argument);
  EXPECT_THROW(policy->Act({}), std::invalid_argument);
  auto no_text = good;
  no_text.text = nullptr;
  EXPECT_THROW(policy->Act({no_text}), std::invalid_argument);
}

TEST(Policy, HistoryFramesMatchTheCurrentFrameEncoding) {
  auto policy = Policy::Random(PresetConfig("tiny"), 3);
  auto text = policy->EncodeInstruction("pick");
  auto q = testing::RandomQuery(*policy, text, 4);
  auto out = policy->Act({q});
  auto history = policy->EncodeHistoryFrames(q.image.unsqueeze(0));
  EXPECT_TRUE(testing::AllClose(history, out.current_dino, 1e-5, 1e-5));
  EXPECT_THROW(policy->EncodeHistoryFrames(torch::zeros({1, 3, 8, 8})), std::invalid_argument);
}

}  // namespace
}  // namespace stwam
