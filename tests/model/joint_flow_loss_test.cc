#include "model/training/joint_flow_loss.h"

#include <gtest/gtest.h>

#include <set>

#include "fixture_config.h"
#include "model/config.h"
#include "model/io/safetensors.h"
#include "model/mot/attention_mask.h"
#include "test_util.h"

namespace stwam {
namespace {

MixtureOfTransformers TinyMoT() {
  MixtureOfTransformers mot(PresetConfig("tiny").mot);
  return mot;
}

// The fixture batch; the context masks get a visible column per appended proprio/intent token, as
// the official _append_*_to_context do.
TrainingBatch FixtureBatch(const TensorMap& io) {
  TrainingBatch b;
  b.vae_latents = io.at("vae_latents");
  b.dino_latents = io.at("dino_latents");
  b.actions = io.at("action");
  b.action_is_pad = io.at("action_is_pad");
  b.image_is_pad = io.at("image_is_pad");
  b.context_video_dino = io.at("context_video_dino");
  b.context_action = io.at("context_action");
  const auto& mask = io.at("context_mask");
  const int64_t batch = mask.size(0);
  b.context_mask = torch::cat({mask, torch::ones({batch, 1}, torch::kBool)}, 1);
  b.context_action_mask = torch::cat(
      {b.context_mask, torch::ones({batch, b.context_action.size(1) - b.context_mask.size(1)}, torch::kBool)}, 1);
  return b;
}

FlowDraws FixtureDraws(const TensorMap& io) {
  FlowDraws d;
  d.timestep_video = io.at("timestep_video");
  d.timestep_action = io.at("timestep_action");
  d.noise_vae = io.at("noise_vae");
  d.noise_dino = io.at("noise_dino");
  d.noise_action = io.at("noise_action");
  return d;
}

// The model of the training-loss fixture (its weights are the action path's) and its loss weights.
ModelConfig FixtureModel(const SafetensorsFile& weights) {
  return testing::ActionPathModelConfig(testing::FixtureConfig(weights));
}
JointLossWeights FixtureLossWeights(const SafetensorsFile& io) {
  const auto j = testing::FixtureConfig(io);
  JointLossWeights w;
  w.video = j.at("lambda_video").get<double>();
  w.dino = j.at("lambda_dino").get<double>();
  w.action = j.at("lambda_action").get<double>();
  return w;
}

TEST(ParityTrainingLoss, MatchesOfficialTrainingLoss) {
  STWAM_REQUIRE_FIXTURE("training_loss.io.safetensors");
  auto weights = testing::LoadFixture("stwam_action_path.weights.safetensors");
  auto io_file = testing::LoadFixture("training_loss.io.safetensors");
  const auto& io = io_file.tensors;
  const ModelConfig config = FixtureModel(weights);
  const JointLossWeights lambdas = FixtureLossWeights(io_file);
  MixtureOfTransformers mot(config.mot);
  LoadStrict(*mot, SubMap(weights.tensors, "mot."), "stwam_action_path.weights.safetensors");
  JointFlowLoss loss_fn(mot, FlowMatchScheduler(config.num_train_timesteps, config.sigma_shift), lambdas);
  auto loss = loss_fn.Compute(FixtureBatch(io), FixtureDraws(io));

  EXPECT_TRUE(testing::AllClose(loss.pred_vae, io.at("pred_vae"), 1e-5, 1e-5));
  EXPECT_TRUE(testing::AllClose(loss.pred_dino, io.at("pred_dino"), 1e-5, 1e-5));
  EXPECT_TRUE(testing::AllClose(loss.pred_action, io.at("pred_action"), 1e-5, 1e-5));
  EXPECT_TRUE(testing::AllClose(loss.weight_video, io.at("training_weight_video"), 1e-6, 1e-6));
  EXPECT_TRUE(testing::AllClose(loss.weight_action, io.at("training_weight_action"), 1e-6, 1e-6));
  EXPECT_TRUE(testing::AllClose(loss.video.reshape({1}), io.at("loss_video"), 1e-5, 1e-5));
  EXPECT_TRUE(testing::AllClose(loss.dino.reshape({1}), io.at("loss_dino"), 1e-5, 1e-5));
  EXPECT_TRUE(testing::AllClose(loss.action.reshape({1}), io.at("loss_action"), 1e-5, 1e-5));
  EXPECT_TRUE(testing::AllClose((lambdas.video * loss.video).reshape({1}), io.at("loss_video_scaled"), 1e-6, 1e-5));
  EXPECT_TRUE(testing::AllClose((lambdas.dino * loss.dino).reshape({1}), io.at("loss_dino_scaled"), 1e-6, 1e-5));
  EXPECT_TRUE(testing::AllClose((lambdas.action * loss.action).reshape({1}), io.at("loss_action_scaled"), 1e-6, 1e-5));
  EXPECT_TRUE(testing::AllClose(loss.total.reshape({1}), io.at("loss_total"), 1e-5, 1e-5));
}

TEST(ParityTrainingLoss, TrainingMaskMatchesOfficial) {
  STWAM_REQUIRE_FIXTURE("training_loss.io.safetensors");
  auto io = testing::LoadFixture("training_loss.io.safetensors").tensors;
  const ModelConfig config = FixtureModel(testing::LoadFixture("stwam_action_path.weights.safetensors"));
  const auto& vae = io.at("vae_latents");
  const auto& dino = io.at("dino_latents");
  MaskLayout layout;
  layout.vae_frames = vae.size(2);
  layout.vae_tokens_per_frame =
      (vae.size(3) / config.mot.video.patch_size[1]) * (vae.size(4) / config.mot.video.patch_size[2]);
  layout.dino_frames = dino.size(2);
  layout.dino_tokens_per_frame = dino.size(3) * dino.size(4);
  layout.action_tokens = io.at("action").size(1);
  EXPECT_EQ(layout.vae_tokens_per_frame, config.VaeTokens());
  EXPECT_EQ(layout.dino_tokens_per_frame, config.DinoTokens());
  EXPECT_TRUE(TriBranchAttentionMask(layout).equal(io.at("attention_mask")));
}

TEST(ParityTrainingLoss, ProprioTokenAppendedAfterText) {
  STWAM_REQUIRE_FIXTURE("training_loss.io.safetensors");
  auto weights = testing::LoadFixture("stwam_action_path.weights.safetensors");
  auto io = testing::LoadFixture("training_loss.io.safetensors").tensors;
  const ModelConfig config = FixtureModel(weights);
  torch::nn::Linear proprio(config.state_dim, config.mot.text_dim);
  LoadStrict(*proprio, SubMap(weights.tensors, "proprio_encoder."), "proprio_encoder");
  torch::NoGradGuard no_grad;
  auto expected = torch::cat({io.at("context"), proprio->forward(io.at("proprio").select(1, 0)).unsqueeze(1)}, 1);
  EXPECT_TRUE(testing::AllClose(expected, io.at("context_video_dino"), 1e-6, 1e-6));
}

TrainingBatch RandomBatch(int64_t batch, uint64_t seed) {
  torch::manual_seed(seed);
  TrainingBatch b;
  b.vae_latents = torch::randn({batch, 48, 3, 4, 6});
  b.dino_latents = torch::randn({batch, 64, 9, 4, 6});
  b.actions = torch::randn({batch, 16, 7});
  b.context_video_dino = torch::randn({batch, 17, 40});
  b.context_action = b.context_video_dino;
  return b;
}

TEST(JointFlowLoss, GradientsReachEveryExpert) {
  torch::manual_seed(3);
  auto mot = TinyMoT();
  JointFlowLoss loss_fn(mot, FlowMatchScheduler(1000, 5.0));
  auto gen = at::detail::createCPUGenerator(5);
  auto loss = loss_fn.Compute(RandomBatch(2, 1), {}, gen);
  ASSERT_TRUE(loss.total.requires_grad());
  loss.total.backward();
  for (const char* expert : {"mixtures.video.", "mixtures.dino.", "mixtures.action."}) {
    double norm = 0;
    for (const auto& p : mot->named_parameters()) {
      if (p.key().rfind(expert, 0) == 0 && p.value().grad().defined()) norm += p.value().grad().norm().item<double>();
    }
    EXPECT_GT(norm, 0.0) << expert;
  }
}

TEST(JointFlowLoss, PaddedFramesAndStepsDoNotCount) {
  torch::NoGradGuard no_grad;
  torch::manual_seed(3);
  auto mot = TinyMoT();
  JointFlowLoss loss_fn(mot, FlowMatchScheduler(1000, 5.0));
  auto batch = RandomBatch(1, 2);
  FlowDraws draws;
  draws.timestep_video = torch::tensor({500.0f});
  draws.timestep_action = torch::tensor({400.0f});
  draws.noise_vae = torch::randn_like(batch.vae_latents);
  draws.noise_dino = torch::randn_like(batch.dino_latents);
  draws.noise_action = torch::randn_like(batch.actions);
  auto unpadded = loss_fn.Compute(batch, draws);
  // Clip frames 5..8 (all of latent frame 2) and action steps 10.. are padding: the terms become
  // means over the remaining frames/steps, so they change but stay positive.
  batch.image_is_pad = torch::zeros({1, 9}, torch::kBool);
  batch.image_is_pad.slice(1, 5).fill_(true);
  batch.action_is_pad = torch::zeros({1, 16}, torch::kBool);
  batch.action_is_pad.slice(1, 10).fill_(true);
  auto padded = loss_fn.Compute(batch, draws);
  EXPECT_GT(padded.video.item<double>(), 0.0);
  EXPECT_NE(padded.video.item<double>(), unpadded.video.item<double>());
  EXPECT_NE(padded.dino.item<double>(), unpadded.dino.item<double>());
  EXPECT_NE(padded.action.item<double>(), unpadded.action.item<double>());
  // Latent frame 2 alone padded (clip frames 5..8) equals scoring latent frame 1 only.
  auto per_frame =
      (padded.pred_vae.slice(2, 1, 2) - (draws.noise_vae - batch.vae_latents).slice(2, 1, 2)).pow(2).mean();
  EXPECT_NEAR(padded.video.item<double>(), (per_frame * padded.weight_video).item<double>(), 1e-5);
  // Everything padded: nothing is scored.
  batch.image_is_pad.fill_(true);
  batch.action_is_pad.fill_(true);
  auto c = loss_fn.Compute(batch, draws);
  EXPECT_EQ(c.video.item<double>(), 0.0);
  EXPECT_EQ(c.dino.item<double>(), 0.0);
  EXPECT_EQ(c.action.item<double>(), 0.0);
}

// Training-time RTC: a sample with delay d sees its first d actions clean (flow time 0) and is scored
// only on steps d..H-1.
FlowDraws FixedDraws(const TrainingBatch& batch, std::vector<float> t_action) {
  FlowDraws draws;
  const int64_t b = batch.actions.size(0);
  draws.timestep_video = torch::full({b}, 500.0f);
  draws.timestep_action = torch::tensor(t_action);
  draws.noise_vae = torch::randn_like(batch.vae_latents);
  draws.noise_dino = torch::randn_like(batch.dino_latents);
  draws.noise_action = torch::randn_like(batch.actions);
  return draws;
}

TEST(JointFlowLossRtc, ThePrefixIsLeftOutOfTheLoss) {
  torch::NoGradGuard no_grad;
  torch::manual_seed(4);
  auto mot = TinyMoT();
  JointFlowLoss loss_fn(mot, FlowMatchScheduler(1000, 5.0), {}, 4, /*rtc_max_delay=*/6);
  auto batch = RandomBatch(2, 3);
  auto draws = FixedDraws(batch, {400.0f, 700.0f});
  draws.action_delay = torch::tensor({5, 0}, torch::kLong);
  auto loss = loss_fn.Compute(batch, draws);
  EXPECT_TRUE(torch::equal(loss.action_delay, draws.action_delay));
  // The action term is the w(t)-weighted mean over the scored steps: 5..H-1 for sample 0, all for sample 1.
  auto per_step = (loss.pred_action - (draws.noise_action - batch.actions)).pow(2).mean(2);  // [B, H]
  auto expected =
      (per_step[0].slice(0, 5).mean() * loss.weight_action[0] + per_step[1].mean() * loss.weight_action[1]) / 2;
  EXPECT_NEAR(loss.action.item<double>(), expected.item<double>(), 1e-6);
  auto unmasked = (per_step.mean(1) * loss.weight_action).mean();
  EXPECT_GT(std::abs(loss.action.item<double>() - unmasked.item<double>()), 1e-4);
  // The prefix steps' noise reaches neither the input (the prefix enters clean) nor the loss.
  auto other = draws;
  other.noise_action = draws.noise_action.clone();
  other.noise_action[0].slice(0, 0, 5).normal_();
  EXPECT_EQ(loss_fn.Compute(batch, other).action.item<double>(), loss.action.item<double>());
  // Without the prefix (delay 0), that noise matters.
  other.action_delay = torch::zeros({2}, torch::kLong);
  draws.action_delay = other.action_delay;
  EXPECT_NE(loss_fn.Compute(batch, other).action.item<double>(), loss_fn.Compute(batch, draws).action.item<double>());
}

TEST(JointFlowLossRtc, ZeroDelayIsThePlainLoss) {
  torch::NoGradGuard no_grad;
  torch::manual_seed(5);
  auto mot = TinyMoT();
  JointFlowLoss plain(mot, FlowMatchScheduler(1000, 5.0));
  JointFlowLoss rtc(mot, FlowMatchScheduler(1000, 5.0), {}, 4, /*rtc_max_delay=*/8);
  auto batch = RandomBatch(2, 3);
  auto draws = FixedDraws(batch, {300.0f, 900.0f});
  auto expected = plain.Compute(batch, draws);
  draws.action_delay = torch::zeros({2}, torch::kLong);
  auto got = rtc.Compute(batch, draws);
  EXPECT_NEAR(got.total.item<double>(), expected.total.item<double>(), 1e-6);
  EXPECT_TRUE(testing::AllClose(got.pred_action, expected.pred_action, 1e-5, 1e-6));
}

TEST(JointFlowLossRtc, DrawsDelaysUpToTheMaximum) {
  torch::NoGradGuard no_grad;
  auto mot = TinyMoT();
  JointFlowLoss loss_fn(mot, FlowMatchScheduler(1000, 5.0), {}, 4, /*rtc_max_delay=*/3);
  auto batch = RandomBatch(8, 3);
  auto gen = at::detail::createCPUGenerator(11);
  std::set<int64_t> seen;
  for (int i = 0; i < 6; ++i) {
    auto delays = loss_fn.Compute(batch, {}, gen).action_delay;
    for (int64_t j = 0; j < delays.size(0); ++j) seen.insert(delays[j].item<int64_t>());
  }
  EXPECT_EQ(seen, (std::set<int64_t>{0, 1, 2, 3}));
  FlowDraws bad;
  bad.action_delay = torch::full({8}, 16, torch::kLong);
  EXPECT_THROW(loss_fn.Compute(batch, bad), std::invalid_argument);
  EXPECT_THROW(JointFlowLoss(mot, FlowMatchScheduler(1000, 5.0), {}, 4, -1), std::invalid_argument);
}

TEST(JointFlowLoss, RejectsMismatchedClipLengths) {
  auto mot = TinyMoT();
  JointFlowLoss loss_fn(mot, FlowMatchScheduler(1000, 5.0));
  auto batch = RandomBatch(1, 4);
  batch.dino_latents = torch::randn({1, 64, 8, 4, 6});
  try {
    loss_fn.Compute(batch);
    FAIL() << "expected std::invalid_argument";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("1 + 4 * (F - 1) = 9"), std::string::npos) << e.what();
  }
}

}  // namespace
}  // namespace stwam
