// The whole fixture policy (VAE, DINO, CAIR, prefill, denoising) on the device named by
// $STWAM_TEST_DEVICE (default cpu), against the official actions. scripts/gpu-check.sh runs this suite
// with STWAM_TEST_DEVICE=cuda; the CPU run keeps it honest in CI.
#include <ATen/Context.h>
#include <gtest/gtest.h>
#include <torch/cuda.h>

#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <string>

#include "fixture_config.h"
#include "model/policy.h"
#include "test_util.h"

namespace stwam {
namespace {

// bfloat16 keeps 8 bits of mantissa (relative step 2^-8 = 0.0039). Measured on the CPU (LibTorch 1.13,
// Debian 12) through the 2-layer fixture model and 10 flow steps: max |bf16 - official| 0.0353 of a scale
// (max |official action|) of 3.27, relative 0.0108; the tolerance is about three times that. CUDA's bf16
// kernels round and accumulate in another order, so their error may differ (the test prints it).
constexpr double kBf16RelativeTolerance = 0.033;

torch::Device TestDevice() {
  const char* env = std::getenv("STWAM_TEST_DEVICE");
  return torch::Device(env != nullptr && *env != '\0' ? env : "cpu");
}

// Runs the fixture query on TestDevice() in `dtype`; fails the test when the device is unavailable
// (asking for CUDA on a machine without one is an error, not a skip).
PolicyOutput RunFixtureOn(torch::ScalarType dtype, std::string* device_name) {
  const torch::Device device = TestDevice();
  *device_name = device.str();
  if (device.is_cuda() && !torch::cuda::is_available()) {
    ADD_FAILURE() << "STWAM_TEST_DEVICE=" << device << " but this LibTorch sees no CUDA device";
    return {};
  }
  // TF32 would change float32 results at the 1e-3 level on Ampere and later.
  at::globalContext().setAllowTF32CuBLAS(false);
  at::globalContext().setAllowTF32CuDNN(false);
  const auto dir = testing::ActionPathModelDir("stwam_action_path.weights.safetensors");
  PolicyOptions options;
  options.device = device;
  options.dtype = dtype;
  auto policy = Policy::Load(dir, options);
  auto io = testing::LoadFixture("stwam_action_path.io.safetensors").tensors;
  auto out = policy->Act({testing::ActionPathQuery(io)});
  std::filesystem::remove_all(dir);
  return out;
}

TEST(ParityDevice, Float32MatchesOfficial) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.io.safetensors");
  std::string device;
  auto out = RunFixtureOn(torch::kFloat32, &device);
  if (!out.actions.defined()) return;
  SCOPED_TRACE("device " + device);
  auto io = testing::LoadFixture("stwam_action_path.io.safetensors").tensors;
  ASSERT_EQ(out.actions.device(), torch::Device(torch::kCPU));
  EXPECT_TRUE(testing::AllClose(out.actions[0], io.at("action"), 1e-4, 1e-4));
  EXPECT_TRUE(testing::AllClose(out.current_dino.unsqueeze(2), io.at("first_frame_dino_latents"), 1e-4, 1e-4));
}

TEST(ParityDevice, BFloat16CloseToOfficial) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.io.safetensors");
  std::string device;
  auto out = RunFixtureOn(torch::kBFloat16, &device);
  if (!out.actions.defined()) return;
  SCOPED_TRACE("device " + device);
  auto io = testing::LoadFixture("stwam_action_path.io.safetensors").tensors;
  const auto expected = io.at("action");
  ASSERT_EQ(out.actions.scalar_type(), torch::kFloat32);
  const double scale = expected.abs().max().item<double>();
  const double err = (out.actions[0] - expected).abs().max().item<double>();
  RecordProperty("bf16_max_abs_diff", std::to_string(err));
  RecordProperty("bf16_relative_to_scale", std::to_string(err / scale));
  // Printed so that a run on a new device shows the measured error next to the tolerance.
  std::printf("[ParityDevice] %s bf16: max |diff| %.6g, scale %.6g, relative %.6g (tolerance %.6g)\n", device.c_str(),
              err, scale, err / scale, kBf16RelativeTolerance);
  EXPECT_LE(err, kBf16RelativeTolerance * scale) << "max |bf16 - official| " << err << ", scale " << scale;
  // Far from float32 would mean bf16 ran a different computation, not just a coarser one.
  EXPECT_GT(err, 0.0) << "bf16 gave float32-identical actions: did the dtype reach the model?";
}

}  // namespace
}  // namespace stwam
