#include "model/flow_scheduler.h"

#include <gtest/gtest.h>

#include <cmath>

#include "fixture_config.h"
#include "test_util.h"

namespace stwam {
namespace {

double MaxAbsDiff(const torch::Tensor& a, const torch::Tensor& b) {
  return (a.to(torch::kFloat64) - b.to(torch::kFloat64)).abs().max().item<double>();
}

// Every tensor should be bit-identical to the official CPU float32 computation; the diff is
// printed so regressions in the last bits are visible even when within tolerance.
void ExpectExact(const torch::Tensor& actual, const torch::Tensor& expected, const char* name) {
  ASSERT_EQ(actual.sizes(), expected.sizes()) << name;
  EXPECT_EQ(actual.scalar_type(), expected.scalar_type()) << name;
  const double diff = MaxAbsDiff(actual, expected);
  std::printf("  %-22s max abs diff %.3g\n", name, diff);
  EXPECT_TRUE(torch::equal(actual, expected)) << name << ": max abs diff " << diff;
}

TEST(ParityScheduler, InferenceSchedule) {
  STWAM_REQUIRE_FIXTURE("scheduler.io.safetensors");
  auto file = testing::LoadFixture("scheduler.io.safetensors");
  const auto& fx = file.tensors;
  const auto config = testing::FixtureConfig(file);
  FlowMatchScheduler sched(1000, config.at("shift").get<double>());
  auto s = sched.Inference(config.at("steps").get<int>());
  ExpectExact(s.timesteps, fx.at("inference_timesteps"), "inference_timesteps");
  ExpectExact(s.deltas, fx.at("inference_deltas"), "inference_deltas");
  ExpectExact(s.sigmas, fx.at("inference_sigmas"), "inference_sigmas");
  auto f64 = sched.InferenceSigmas(config.at("steps").get<int>(), std::nullopt, torch::kFloat64);
  EXPECT_TRUE(testing::AllClose(f64, fx.at("inference_sigmas_f64"), 1e-15, 0));
  std::printf("  %-22s max abs diff %.3g\n", "inference_sigmas_f64", MaxAbsDiff(f64, fx.at("inference_sigmas_f64")));
  EXPECT_NEAR(s.deltas.sum().item<double>(), -1.0, 1e-6);
}

TEST(ParityScheduler, TrainingWeight) {
  STWAM_REQUIRE_FIXTURE("scheduler.io.safetensors");
  auto file = testing::LoadFixture("scheduler.io.safetensors");
  const auto& fx = file.tensors;
  FlowMatchScheduler sched(1000, testing::FixtureConfig(file).at("shift").get<double>());
  const double y_min = fx.at("weight_y_min").item<double>();
  const double norm = fx.at("weight_norm_const").item<double>();
  std::printf("  y_min diff %.3g, norm_const diff %.3g\n", sched.weight_y_min() - y_min,
              sched.weight_norm_const() - norm);
  EXPECT_EQ(sched.weight_y_min(), y_min);
  EXPECT_NEAR(sched.weight_norm_const(), norm, 1e-15);
  EXPECT_DOUBLE_EQ(sched.weight_y_min(), std::exp(-0.5));
  ExpectExact(sched.TrainingWeight(fx.at("weight_t_grid")), fx.at("training_weight"), "training_weight");
}

TEST(ParityScheduler, TrainingTimeMap) {
  STWAM_REQUIRE_FIXTURE("scheduler.io.safetensors");
  auto file = testing::LoadFixture("scheduler.io.safetensors");
  const auto& fx = file.tensors;
  FlowMatchScheduler sched(1000, testing::FixtureConfig(file).at("shift").get<double>());
  ExpectExact(sched.TimestepFromUniform(fx.at("train_u_grid")), fx.at("train_t_from_u"), "train_t_from_u");
}

TEST(ParityScheduler, TrainingLossWeights) {
  STWAM_REQUIRE_FIXTURE("training_loss.io.safetensors");
  auto fx = testing::LoadFixture("training_loss.io.safetensors").tensors;
  const auto model = testing::FixtureConfig(testing::LoadFixture("stwam_action_path.weights.safetensors"));
  FlowMatchScheduler sched(1000, model.at("shift").get<double>());
  ExpectExact(sched.TrainingWeight(fx.at("timestep_video")), fx.at("training_weight_video"), "training_weight_video");
  ExpectExact(sched.TrainingWeight(fx.at("timestep_action")), fx.at("training_weight_action"),
              "training_weight_action");
}

TEST(FlowScheduler, BFloat16ModelQuantisesTimestepsAndDeltas) {
  FlowMatchScheduler sched;
  auto f32 = sched.Inference(10);
  auto bf16 = sched.Inference(10, torch::kBFloat16);
  EXPECT_EQ(bf16.timesteps.scalar_type(), torch::kBFloat16);
  EXPECT_EQ(bf16.deltas.scalar_type(), torch::kBFloat16);
  EXPECT_EQ(bf16.sigmas.scalar_type(), torch::kFloat32);
  EXPECT_TRUE(torch::equal(bf16.timesteps, f32.timesteps.to(torch::kBFloat16)));
  // bf16 has 8 significant bits: 978.26 becomes 980, so the quantisation is real.
  EXPECT_EQ(bf16.timesteps[1].item<float>(), 980.0f);
  EXPECT_FALSE(torch::equal(bf16.deltas.to(torch::kFloat32), f32.deltas));
}

TEST(FlowScheduler, ShiftOverrideAndEndpoints) {
  FlowMatchScheduler sched;
  auto s = sched.Inference(4, torch::kFloat32, 1.0);  // shift 1: plain linear grid.
  EXPECT_TRUE(testing::AllClose(s.sigmas, torch::tensor({1.0f, 0.75f, 0.5f, 0.25f, 0.0f}), 1e-7, 0));
  EXPECT_TRUE(testing::AllClose(s.timesteps, torch::tensor({1000.0f, 750.0f, 500.0f, 250.0f}), 1e-4, 0));
  auto one = sched.Inference(1);
  EXPECT_EQ(one.timesteps.item<float>(), 1000.0f);
  EXPECT_EQ(one.deltas.item<float>(), -1.0f);
}

TEST(FlowScheduler, InvalidArguments) {
  EXPECT_THROW(FlowMatchScheduler(0, 5.0), std::invalid_argument);
  EXPECT_THROW(FlowMatchScheduler(1000, 0.0), std::invalid_argument);
  FlowMatchScheduler sched;
  EXPECT_THROW(sched.Inference(0), std::invalid_argument);
  EXPECT_THROW(sched.Inference(10, torch::kFloat32, -1.0), std::invalid_argument);
  EXPECT_THROW(sched.SampleTrainingT(0, torch::kFloat32), std::invalid_argument);
}

TEST(FlowScheduler, WeightShapeAndSymmetry) {
  FlowMatchScheduler sched;
  auto w = sched.TrainingWeight(torch::tensor({0.0f, 500.0f, 1000.0f}));
  EXPECT_EQ(w.sizes(), torch::IntArrayRef({3}));
  EXPECT_NEAR(w[0].item<float>(), 0.0f, 1e-6);
  EXPECT_NEAR(w[1].item<float>(), 2.0764f, 1e-4);
  EXPECT_NEAR(w[2].item<float>(), 0.0f, 1e-6);
  auto scalar = sched.TrainingWeight(torch::tensor(250.0));
  EXPECT_EQ(scalar.dim(), 0);
  EXPECT_EQ(scalar.scalar_type(), torch::kFloat32);
}

TEST(FlowScheduler, SampleTrainingTMatchesMapOfSameUniforms) {
  FlowMatchScheduler sched;
  auto g1 = at::detail::createCPUGenerator(42);
  auto g2 = at::detail::createCPUGenerator(42);
  auto t = sched.SampleTrainingT(64, torch::kFloat32, g1);
  auto u = torch::rand({64}, g2, torch::kFloat32);
  EXPECT_TRUE(torch::equal(t, sched.TimestepFromUniform(u)));
  EXPECT_GE(t.min().item<float>(), 0.0f);
  EXPECT_LE(t.max().item<float>(), 1000.0f);
  auto bf = sched.SampleTrainingT(3, torch::kBFloat16);
  EXPECT_EQ(bf.scalar_type(), torch::kBFloat16);
}

TEST(FlowScheduler, NoiseTargetAndStep) {
  auto x0 = torch::randn({2, 3, 4});
  auto noise = torch::randn({2, 3, 4});
  FlowMatchScheduler sched;
  auto sigma = sched.SigmaFromTimestep(torch::tensor({250.0f, 1000.0f}));
  auto noisy = FlowMatchScheduler::AddNoise(x0, noise, sigma);
  EXPECT_TRUE(testing::AllClose(noisy[0], 0.75 * x0[0] + 0.25 * noise[0], 1e-6, 0));
  EXPECT_TRUE(torch::equal(noisy[1], noise[1]));
  auto shared = FlowMatchScheduler::AddNoise(x0, noise, torch::tensor(0.0));
  EXPECT_TRUE(torch::equal(shared, x0));
  auto v = FlowMatchScheduler::VelocityTarget(x0, noise);
  EXPECT_TRUE(torch::equal(v, noise - x0));
  // One Euler step of the exact velocity from pure noise (delta = -1) recovers x0.
  auto x = FlowMatchScheduler::EulerStep(v, torch::tensor(-1.0), noise);
  EXPECT_TRUE(testing::AllClose(x, x0, 1e-6, 0));
  auto per_batch = FlowMatchScheduler::EulerStep(v, torch::tensor({0.0, -1.0}), noise);
  EXPECT_TRUE(torch::equal(per_batch[0], noise[0]));
}

}  // namespace
}  // namespace stwam
