// Headless rendering: frames are non-blank, upright and not mirrored, and every visual shift
// changes them (deterministically).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <memory>

#include "client/sim/env.h"
#include "client/sim/render.h"
#include "client/sim/shift.h"
#include "client/sim/tasks.h"

namespace stwam::sim {
namespace {

constexpr int kW = 96, kH = 96;

struct Rendered {
  std::vector<uint8_t> front, wrist;
};

class SimRender : public ::testing::Test {
 protected:
  void SetUp() override {
    env_ = std::make_unique<SimEnv>(EnvOptions{"pick_place", ActionMode::kEefDelta, kW, kH});
    renderer_ = std::make_unique<Renderer>(env_->model(), GlBackend::kOsmesa);
    front_ = mj_name2id(env_->model(), mjOBJ_CAMERA, "front");
    wrist_ = mj_name2id(env_->model(), mjOBJ_CAMERA, "wrist");
    restorer_ =
        std::make_unique<VisualShifter>(env_->model(), std::vector<int>{}, ShiftOptions{ShiftType::kNone, 0, 0});
  }
  Rendered Render(SimEnv& env, Renderer& r) {
    Rendered out;
    r.Render(env.model(), env.mutable_data(), front_, kW, kH, &out.front);
    r.Render(env.model(), env.mutable_data(), wrist_, kW, kH, &out.wrist);
    return out;
  }
  // Frame with `type` applied to episode `seed`, at strength 0.8.
  Rendered Shifted(ShiftType type, uint64_t seed, uint64_t shift_seed = 5) {
    env_->Reset(seed);
    VisualShifter shifter(env_->model(), env_->task().ObjectGeoms(env_->model()), {type, 0.8, shift_seed});
    shifter.Apply(seed, env_->mutable_model(), env_->mutable_data());
    Rendered r = Render(*env_, *renderer_);
    shifter.ApplyImageNoise(0, 0, &r.front);
    shifter.ApplyImageNoise(0, 1, &r.wrist);
    restorer_->Apply(seed, env_->mutable_model(), env_->mutable_data());  // Unshifted for the next call.
    return r;
  }
  std::unique_ptr<SimEnv> env_;
  std::unique_ptr<Renderer> renderer_;
  std::unique_ptr<VisualShifter> restorer_;
  int front_ = -1, wrist_ = -1;
};

const uint8_t* Px(const std::vector<uint8_t>& img, int r, int c) { return &img[(static_cast<size_t>(r) * kW + c) * 3]; }

double StdDev(const std::vector<uint8_t>& img) {
  double s = 0, s2 = 0;
  for (uint8_t v : img) {
    s += v;
    s2 += double(v) * v;
  }
  const double n = static_cast<double>(img.size()), m = s / n;
  return std::sqrt(std::max(0.0, s2 / n - m * m));
}

double MeanAbsDiff(const std::vector<uint8_t>& a, const std::vector<uint8_t>& b) {
  double s = 0;
  for (size_t i = 0; i < a.size(); ++i) s += std::abs(int(a[i]) - int(b[i]));
  return s / static_cast<double>(a.size());
}

TEST_F(SimRender, FramesAreNonBlank) {
  env_->Reset(0);
  const Rendered r = Render(*env_, *renderer_);
  ASSERT_EQ(r.front.size(), size_t(kW) * kH * 3);
  EXPECT_GT(StdDev(r.front), 15.0);
  EXPECT_GT(StdDev(r.wrist), 10.0);
}

TEST_F(SimRender, FrontCameraIsUprightAndNotMirrored) {
  env_->Reset(0);
  const Rendered r = Render(*env_, *renderer_);
  // The magenta marker lies on the table near the camera, to the robot's left (+y), which the
  // front camera (looking back at the robot) shows on the right: bottom-right quadrant.
  double sr = 0, sc = 0;
  int n = 0;
  for (int row = 0; row < kH; ++row)
    for (int c = 0; c < kW; ++c) {
      const uint8_t* p = Px(r.front, row, c);
      if (p[0] > 180 && p[2] > 180 && p[1] < 80) {
        sr += row;
        sc += c;
        ++n;
      }
    }
  ASSERT_GT(n, 4) << "magenta marker not visible";
  EXPECT_GT(sr / n, kH / 2.0) << "marker should be in the bottom half (table below)";
  EXPECT_GT(sc / n, kW / 2.0) << "marker should be in the right half";
  // Bottom row: the table (brown, red > blue); top row: the grey wall (no strong red cast).
  double bottom_rb = 0, top_rb = 0;
  for (int c = 0; c < kW; ++c) {
    bottom_rb += Px(r.front, kH - 1, c)[0] - Px(r.front, kH - 1, c)[2];
    top_rb += Px(r.front, 0, c)[0] - Px(r.front, 0, c)[2];
  }
  EXPECT_GT(bottom_rb / kW, 40.0);
  EXPECT_LT(top_rb / kW, 20.0);
}

TEST_F(SimRender, RedCubeIsSeenByTheWristCameraAboveIt) {
  // Put the gripper over the cube: the cube (red) must appear in the middle of the wrist image.
  env_->Reset(2);
  const int cube = mj_name2id(env_->model(), mjOBJ_BODY, "cube");
  for (int t = 0; t < 40; ++t) {
    const auto p = env_->EefPose().pos;
    const double* c = env_->data()->xpos + 3 * cube;
    std::vector<float> a = {static_cast<float>(std::clamp(c[0] - p[0], -0.02, 0.02)),
                            static_cast<float>(std::clamp(c[1] - p[1], -0.02, 0.02)),
                            static_cast<float>(std::clamp(c[2] + 0.12 - p[2], -0.02, 0.02)),
                            0,
                            0,
                            0,
                            -1};
    env_->Step(a);
  }
  const Rendered r = Render(*env_, *renderer_);
  double sr = 0, sc = 0;
  int red = 0;
  for (int row = 0; row < kH; ++row)
    for (int c = 0; c < kW; ++c) {
      const uint8_t* p = Px(r.wrist, row, c);
      if (p[0] > 120 && p[1] < 70 && p[2] < 70) {
        ++red;
        sr += row;
        sc += c;
      }
    }
  ASSERT_GT(red, 60) << "the 4 cm cube 12 cm below the camera covers ~15x15 pixels";
  EXPECT_NEAR(sr / red, kH / 2.0, 15.0);
  EXPECT_NEAR(sc / red, kW / 2.0, 15.0);
}

TEST_F(SimRender, EveryShiftChangesTheFrames) {
  const Rendered base = Shifted(ShiftType::kNone, 4);
  const Rendered again = Shifted(ShiftType::kNone, 4);
  EXPECT_EQ(base.front, again.front) << "rendering must be deterministic";
  for (ShiftType t : {ShiftType::kBackground, ShiftType::kLighting, ShiftType::kObjectColor, ShiftType::kCamera,
                      ShiftType::kNoise, ShiftType::kCompound}) {
    const Rendered s = Shifted(t, 4);
    const double d = MeanAbsDiff(base.front, s.front) + MeanAbsDiff(base.wrist, s.wrist);
    EXPECT_GT(d, 1.0) << ShiftName(t) << " did not change the images";
    const Rendered s2 = Shifted(t, 4);
    EXPECT_EQ(s.front, s2.front) << ShiftName(t) << " is not reproducible";
    const Rendered other = Shifted(t, 4, /*shift_seed=*/6);
    EXPECT_NE(s.front, other.front) << ShiftName(t) << " ignores shift_seed";
  }
  // Restoring: none after a shift renders the baseline again.
  EXPECT_EQ(Shifted(ShiftType::kNone, 4).front, base.front);
}

TEST(SimShift, ParsesNamesAndValidatesStrength) {
  for (const auto& n : ShiftNames()) EXPECT_EQ(ShiftName(ParseShift(n)), n);
  EXPECT_THROW(ParseShift("fog"), std::invalid_argument);
  SimEnv env({"push", ActionMode::kEefDelta, 64, 64});
  EXPECT_THROW(VisualShifter(env.model(), {}, {ShiftType::kLighting, 1.5, 0}), std::invalid_argument);
}

TEST(SimRenderEgl, SurfacelessEglRendersLikeOsmesa) {
  SimEnv env({"push", ActionMode::kEefDelta, 64, 64});
  env.Reset(0);
  std::unique_ptr<Renderer> egl;
  try {
    egl = std::make_unique<Renderer>(env.model(), GlBackend::kEgl);
  } catch (const std::exception& e) {
    GTEST_SKIP() << "EGL unavailable: " << e.what();
  }
  std::vector<uint8_t> a;
  egl->Render(env.model(), env.mutable_data(), 0, 64, 64, &a);
  EXPECT_GT(StdDev(a), 15.0);
}

}  // namespace
}  // namespace stwam::sim
