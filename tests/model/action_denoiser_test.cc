#include "model/action_denoiser.h"

#include <gtest/gtest.h>

#include "fixture_config.h"
#include "model/config.h"
#include "model/io/safetensors.h"
#include "test_util.h"

namespace stwam {
namespace {

// A MoT of the `tiny` preset (the public fixture's sizes) for the unit tests.
MixtureOfTransformers FixtureMoT() {
  ModelConfig config = PresetConfig("tiny");
  MixtureOfTransformers mot(config.mot);
  mot->eval();
  return mot;
}

// The model of stwam_action_path.*, from its metadata.
ModelConfig ActionPathConfig(const SafetensorsFile& file) {
  return testing::ActionPathModelConfig(testing::FixtureConfig(file));
}

ActionConditioning FixtureConditioning(const TensorMap& io) {
  ActionConditioning c;
  c.vae_latents = io.at("first_frame_vae_latents");
  c.dino_latents = io.at("first_frame_dino_latents");
  c.context_video_dino = io.at("context_video_dino");
  c.context_action = io.at("context_action");
  return c;
}

TEST(ParityActionPath, DenoisingMatchesOfficialCachedAndUncached) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.io.safetensors");
  torch::NoGradGuard no_grad;
  auto weights = testing::LoadFixture("stwam_action_path.weights.safetensors");
  auto io_file = testing::LoadFixture("stwam_action_path.io.safetensors");
  const auto& io = io_file.tensors;
  const ModelConfig config = ActionPathConfig(io_file);
  MixtureOfTransformers mot(config.mot);
  mot->eval();
  LoadStrict(*mot, SubMap(weights.tensors, "mot."), "stwam_action_path.weights.safetensors");

  ActionDenoiser denoiser(mot, config.action_horizon);
  const size_t steps = static_cast<size_t>(config.num_inference_steps);
  ASSERT_EQ(io.at("timesteps").size(0), config.num_inference_steps);
  auto conditioning = FixtureConditioning(io);
  for (bool cached : {true, false}) {
    SCOPED_TRACE(cached ? "static cache" : "uncached");
    auto prepared = denoiser.Prepare(conditioning, cached);
    DenoiseTrace trace;
    auto action = denoiser.Denoise(prepared, io.at("initial_noise"), io.at("timesteps"), io.at("deltas"), &trace);
    ASSERT_EQ(trace.velocity.size(), steps);
    const auto& step_velocity = io.at(cached ? "step_velocity" : "step_velocity_uncached");
    for (size_t i = 0; i < steps; ++i) {
      EXPECT_TRUE(testing::AllClose(trace.velocity[i], step_velocity[static_cast<int64_t>(i)], 1e-5, 1e-5))
          << "step " << i;
      EXPECT_TRUE(
          testing::AllClose(trace.latents_in[i], io.at("step_latents_input")[static_cast<int64_t>(i)], 1e-5, 1e-5))
          << "step " << i;
    }
    EXPECT_TRUE(testing::AllClose(action[0], io.at(cached ? "action" : "action_uncached"), 1e-5, 1e-5));
    EXPECT_TRUE(testing::AllClose(action[0], io.at("action_f64"), 1e-5, 1e-5));
    if (cached) {
      ASSERT_EQ(prepared.cache.layers(), static_cast<size_t>(config.mot.num_layers));
      EXPECT_EQ(prepared.cache.length(), io.at("static_seq_len").item<int64_t>());
      EXPECT_EQ(prepared.cache.length(), config.VaeTokens() + config.DinoTokens());
      for (size_t l = 0; l < prepared.cache.layers(); ++l) {
        EXPECT_TRUE(testing::AllClose(prepared.cache.k(l), io.at("static_k")[l], 1e-5, 1e-5)) << "layer " << l;
        EXPECT_TRUE(testing::AllClose(prepared.cache.v(l), io.at("static_v")[l], 1e-5, 1e-5)) << "layer " << l;
      }
    }
  }
}

TEST(ParityActionPath, StrictLoadNamesBadKeys) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.io.safetensors");
  auto weights = testing::LoadFixture("stwam_action_path.weights.safetensors");
  const ModelConfig config = ActionPathConfig(weights);
  MixtureOfTransformers mot(config.mot);
  auto tensors = SubMap(weights.tensors, "mot.");
  tensors.erase("mixtures.action.head.bias");
  tensors["mixtures.video.blocks.0.ffn.0.weight"] = torch::zeros({3, 3});
  tensors["mixtures.video.extra"] = torch::zeros({1});
  try {
    LoadStrict(*mot, tensors, "ckpt");
    FAIL() << "expected WeightError";
  } catch (const WeightError& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find("mixtures.action.head.bias"), std::string::npos) << msg;
    const std::string shape =
        "[" + std::to_string(config.mot.video.ffn_dim) + "," + std::to_string(config.mot.video.hidden_dim) + "]";
    EXPECT_NE(msg.find("mixtures.video.blocks.0.ffn.0.weight: file [3,3], model " + shape), std::string::npos) << msg;
    EXPECT_NE(msg.find("mixtures.video.extra"), std::string::npos) << msg;
  }
}

// Random conditioning for `batch` queries of the tiny model.
ActionConditioning RandomConditioning(int64_t batch, uint64_t seed) {
  torch::manual_seed(seed);
  ActionConditioning c;
  c.vae_latents = torch::randn({batch, 48, 1, 4, 6});
  c.dino_latents = torch::randn({batch, 64, 1, 4, 6});
  c.context_video_dino = torch::randn({batch, 17, 40});
  c.context_action = torch::randn({batch, 25, 40});
  return c;
}

TEST(ActionDenoiser, BatchEqualsQueriesOneByOne) {
  torch::NoGradGuard no_grad;
  torch::manual_seed(7);
  auto mot = FixtureMoT();
  ActionDenoiser denoiser(mot, 16);
  auto c = RandomConditioning(3, 11);
  auto noise = torch::randn({3, 16, 7});
  auto timesteps = torch::tensor({1000.0f, 800.0f, 400.0f});
  auto deltas = torch::tensor({-0.2f, -0.4f, -0.4f});
  auto batched = denoiser.Denoise(denoiser.Prepare(c, true), noise, timesteps, deltas);
  for (int64_t i = 0; i < 3; ++i) {
    ActionConditioning one;
    one.vae_latents = c.vae_latents.slice(0, i, i + 1);
    one.dino_latents = c.dino_latents.slice(0, i, i + 1);
    one.context_video_dino = c.context_video_dino.slice(0, i, i + 1);
    one.context_action = c.context_action.slice(0, i, i + 1);
    auto single = denoiser.Denoise(denoiser.Prepare(one, true), noise.slice(0, i, i + 1), timesteps, deltas);
    EXPECT_TRUE(testing::AllClose(batched[i], single[0], 1e-5, 1e-5)) << "query " << i;
  }
  // Queries really differ (the comparison above is not vacuous).
  EXPECT_GT((batched[0] - batched[1]).abs().max().item<float>(), 1e-3);
}

TEST(ActionDenoiser, StaticCacheIsExact) {
  torch::NoGradGuard no_grad;
  torch::manual_seed(3);
  auto mot = FixtureMoT();
  ActionDenoiser denoiser(mot, 16);
  auto c = RandomConditioning(2, 5);
  auto noise = torch::randn({2, 16, 7});
  auto t = torch::full({2}, 500.0f);
  auto cached = denoiser.Velocity(denoiser.Prepare(c, true), noise, t);
  auto uncached = denoiser.Velocity(denoiser.Prepare(c, false), noise, t);
  EXPECT_TRUE(testing::AllClose(cached, uncached, 1e-5, 1e-5));
}

TEST(ActionDenoiser, HalfPrecisionStaysCloseToFloat) {
  torch::NoGradGuard no_grad;
  torch::manual_seed(9);
  auto mot = FixtureMoT();
  ActionDenoiser denoiser(mot, 16);
  auto c = RandomConditioning(1, 2);
  auto noise = torch::randn({1, 16, 7});
  auto t = torch::full({1}, 700.0f);
  auto ref = denoiser.Velocity(denoiser.Prepare(c, true), noise, t);
  mot->to(torch::kBFloat16);
  ActionConditioning h;
  h.vae_latents = c.vae_latents.to(torch::kBFloat16);
  h.dino_latents = c.dino_latents.to(torch::kBFloat16);
  h.context_video_dino = c.context_video_dino.to(torch::kBFloat16);
  h.context_action = c.context_action.to(torch::kBFloat16);
  auto half = denoiser.Velocity(denoiser.Prepare(h, true), noise.to(torch::kBFloat16), t.to(torch::kBFloat16));
  EXPECT_EQ(half.scalar_type(), torch::kBFloat16);
  EXPECT_TRUE(testing::AllClose(half, ref, 0.15, 0.05));
}

}  // namespace
}  // namespace stwam
