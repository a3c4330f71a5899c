// The simulator: IK, the action interface, task randomisation, the scripted experts and the
// episode writer. Rendering is off here (see sim_render_test.cc).
#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <random>

#include "client/sim/env.h"
#include "client/sim/episode_writer.h"
#include "client/sim/tasks.h"

namespace stwam::sim {
namespace {

double Dist(const std::array<double, 3>& a, const std::array<double, 3>& b) {
  return std::sqrt((a[0] - b[0]) * (a[0] - b[0]) + (a[1] - b[1]) * (a[1] - b[1]) + (a[2] - b[2]) * (a[2] - b[2]));
}

double RotDist(const std::array<double, 9>& a, const std::array<double, 9>& b) {
  const auto aa = RotToAxisAngle(MulRot(a, Transpose(b)));
  return std::sqrt(aa[0] * aa[0] + aa[1] * aa[1] + aa[2] * aa[2]);
}

TEST(SimIk, ReachesForwardKinematicsTargets) {
  SimEnv env({"pick_place", ActionMode::kEefDelta, 64, 64});
  std::mt19937_64 rng(7);
  int converged = 0;
  const int kTrials = 50;
  for (int i = 0; i < kTrials; ++i) {
    // A random configuration in the working region; its FK pose is reachable by construction.
    std::array<double, kArmJoints> q;
    const double lo[6] = {-1.0, 0.1, -2.4, -0.8, 0.2, -1.5}, hi[6] = {1.0, 0.9, -1.2, 0.8, 1.1, 1.5};
    for (int j = 0; j < kArmJoints; ++j) q[j] = std::uniform_real_distribution<double>(lo[j], hi[j])(rng);
    const Pose goal = env.ik().Fk(q);
    const IkResult r = env.ik().Solve(goal, env.home_q());
    if (r.converged) ++converged;
    const Pose got = env.ik().Fk(r.q);
    if (r.converged) {
      EXPECT_LT(Dist(got.pos, goal.pos), 1e-3) << "trial " << i;
      EXPECT_LT(RotDist(got.rot, goal.rot), 5e-3) << "trial " << i;
    }
    for (int j = 0; j < kArmJoints; ++j) {
      EXPECT_GE(r.q[j], kJointLower[j]);
      EXPECT_LE(r.q[j], kJointUpper[j]);
    }
  }
  EXPECT_GE(converged, kTrials * 9 / 10) << "DLS from the home seed should solve nearly all";
}

TEST(SimIk, UnreachableTargetStaysWithinLimits) {
  SimEnv env({"pick_place", ActionMode::kEefDelta, 64, 64});
  Pose far;
  far.pos = {2.0, 0.0, 0.1};  // Beyond the 0.7 m reach.
  far.rot = DownRot(0);
  const IkResult r = env.ik().Solve(far, env.home_q());
  EXPECT_FALSE(r.converged);
  EXPECT_GT(r.pos_error, 1.0);
  for (int j = 0; j < kArmJoints; ++j) {
    EXPECT_GE(r.q[j], kJointLower[j]);
    EXPECT_LE(r.q[j], kJointUpper[j]);
  }
}

TEST(SimEnv, EefDeltaActionsReachATarget) {
  SimEnv env({"pick_place", ActionMode::kEefDelta, 64, 64});
  env.Reset(3);
  const std::array<double, 3> target = {0.34, 0.08, 0.08};
  for (int t = 0; t < 60; ++t) {
    const Pose p = env.EefPose();
    std::vector<float> a(7, 0.f);
    for (int i = 0; i < 3; ++i) a[i] = static_cast<float>(std::clamp(target[i] - p.pos[i], -0.02, 0.02));
    const auto dr = RotToAxisAngle(MulRot(DownRot(0.3), Transpose(p.rot)));
    for (int i = 0; i < 3; ++i) a[3 + i] = static_cast<float>(dr[i]);
    a[6] = -1;
    env.Step(a);
  }
  EXPECT_LT(Dist(env.EefPose().pos, target), 0.005);
  EXPECT_LT(RotDist(env.EefPose().rot, DownRot(0.3)), 0.02);
  // State layout: eef pos, axis-angle, finger qpos (open: +-0.035).
  const auto s = env.State();
  EXPECT_NEAR(s[0], target[0], 0.005);
  EXPECT_NEAR(s[5], 0.3, 0.02);  // Yaw about z as axis-angle.
  EXPECT_NEAR(s[6], 0.035, 0.002);
  EXPECT_NEAR(s[7], -0.035, 0.002);
}

TEST(SimEnv, GripperCommandClosesTheFingers) {
  SimEnv env({"push", ActionMode::kEefDelta, 64, 64});
  env.Reset(0);
  EXPECT_NEAR(env.GripperOpening(), 0.07, 0.003);
  for (int t = 0; t < 10; ++t) env.Step({0, 0, 0, 0, 0, 0, 1});
  EXPECT_LT(env.GripperOpening(), 0.003);
  for (int t = 0; t < 10; ++t) env.Step({0, 0, 0, 0, 0, 0, 0});
  EXPECT_NEAR(env.GripperOpening(), 0.035, 0.003);  // Half open.
}

TEST(SimEnv, JointPositionModeTracksTargets) {
  SimEnv env({"pick_place", ActionMode::kJointPosition, 64, 64});
  env.Reset(1);
  std::vector<float> a = {0.4f, 0.5f, -1.6f, 0.2f, 0.8f, -0.3f, -1.f};
  for (int t = 0; t < 40; ++t) env.Step(a);
  const auto q = env.ArmQpos();
  for (int j = 0; j < kArmJoints; ++j) EXPECT_NEAR(q[j], a[j], 0.01) << "joint " << j;
  // Targets beyond the SDK limits are clamped.
  a[1] = 5.0f;
  for (int t = 0; t < 40; ++t) env.Step(a);
  EXPECT_LE(env.ArmQpos()[1], kJointUpper[1] + 1e-3);
}

TEST(SimEnv, RejectsMalformedActions) {
  SimEnv env({"pick_place", ActionMode::kEefDelta, 64, 64});
  EXPECT_THROW(env.Step({0, 0, 0}), std::invalid_argument);
  EXPECT_THROW(env.Step({0, 0, 0, 0, 0, 0, NAN}), std::invalid_argument);
  EXPECT_THROW(SimEnv({"fly", ActionMode::kEefDelta, 64, 64}), std::invalid_argument);
}

TEST(SimEnv, ResetIsSeededAndRandomised) {
  for (const auto& task : TaskNames()) {
    SimEnv env({task, ActionMode::kEefDelta, 64, 64});
    env.Reset(11);
    const std::vector<double> a(env.data()->qpos, env.data()->qpos + env.model()->nq);
    const std::vector<double> pa(env.model()->body_pos, env.model()->body_pos + 3 * env.model()->nbody);
    EXPECT_FALSE(env.instruction().empty());
    EXPECT_FALSE(env.Success()) << task << " must not start solved";
    env.Reset(12);
    const std::vector<double> pb(env.model()->body_pos, env.model()->body_pos + 3 * env.model()->nbody);
    const std::vector<double> b(env.data()->qpos, env.data()->qpos + env.model()->nq);
    EXPECT_TRUE(a != b || pa != pb) << task << ": seeds 11 and 12 gave the same scene";
    env.Reset(11);
    const std::vector<double> c(env.data()->qpos, env.data()->qpos + env.model()->nq);
    EXPECT_EQ(a, c) << task << ": same seed, different scene";
  }
}

// The experts must solve >= 95% of 20 seeded episodes per task.
class SimExpert : public ::testing::TestWithParam<std::string> {};

TEST_P(SimExpert, SolvesAtLeast95PercentOf20Episodes) {
  SimEnv env({GetParam(), ActionMode::kEefDelta, 64, 64});
  int successes = 0;
  for (uint64_t seed = 0; seed < 20; ++seed) {
    env.Reset(seed);
    auto expert = env.task().MakeExpert();
    bool ok = false;
    for (int t = 0; t < 300 && !ok; ++t) {
      const auto a = expert->Act(env);
      env.Step(std::vector<float>(a.begin(), a.end()));
      ok = env.Success();
    }
    successes += ok;
    EXPECT_TRUE(ok) << GetParam() << " seed " << seed;  // Informational; the bar is below.
  }
  RecordProperty("successes", successes);
  EXPECT_GE(successes, 19) << GetParam();
}

// Every milestone holds at some step of an expert episode, each first reached no earlier than the one named
// before it and before success; an arm that holds still reaches none.
TEST_P(SimExpert, PassesEveryMilestoneInOrder) {
  SimEnv env({GetParam(), ActionMode::kEefDelta, 64, 64});
  const auto names = env.task().MilestoneNames();
  ASSERT_EQ(names.size(), 2u);
  for (uint64_t seed = 0; seed < 3; ++seed) {
    env.Reset(seed);
    EXPECT_EQ(env.Milestones(), std::vector<bool>(names.size(), false)) << GetParam() << " seed " << seed;
    auto expert = env.task().MakeExpert();
    std::vector<int> first(names.size(), -1);
    int solved = -1;
    for (int t = 0; t < 300 && solved < 0; ++t) {
      const auto a = expert->Act(env);
      env.Step(std::vector<float>(a.begin(), a.end()));
      const auto now = env.Milestones();
      ASSERT_EQ(now.size(), names.size());
      for (size_t i = 0; i < now.size(); ++i) {
        if (now[i] && first[i] < 0) first[i] = t;
      }
      if (env.Success()) solved = t;
    }
    ASSERT_GE(solved, 0) << GetParam() << " seed " << seed;
    for (size_t i = 0; i < names.size(); ++i) {
      EXPECT_GE(first[i], 0) << GetParam() << " seed " << seed << ": never " << names[i];
      EXPECT_LE(first[i], solved) << names[i];
      if (i > 0) {
        EXPECT_LE(first[i - 1], first[i]) << names[i - 1] << " after " << names[i];
      }
    }
    env.Reset(seed);
    std::vector<float> still(kActionDim, 0.0f);
    for (int t = 0; t < 40; ++t) {
      env.Step(still);
      EXPECT_EQ(env.Milestones(), std::vector<bool>(names.size(), false)) << GetParam() << " step " << t;
    }
  }
}

INSTANTIATE_TEST_SUITE_P(Tasks, SimExpert, ::testing::Values("pick_place", "push", "open_drawer"));

TEST(SimEpisodeWriter, WritesTheEpisodeFormat) {
  const std::string dir = (std::filesystem::temp_directory_path() / "stwam-episodes-test").string();
  std::filesystem::remove_all(dir);
  const std::vector<CameraLayout> cams = {{"front", 4, 3}, {"wrist", 2, 2}};
  {
    EpisodeWriter w(dir, cams, "eef_delta", 8, 7, 20);
    for (int ep = 0; ep < 2; ++ep) {
      w.BeginEpisode({"push", "push the puck", static_cast<uint64_t>(10 + ep), "none"});
      for (int t = 0; t < 3 + ep; ++t) {
        std::vector<uint8_t> f(4 * 3 * 3, static_cast<uint8_t>(t)), r(2 * 2 * 3, 7);
        w.AddStep(std::vector<float>(8, 0.5f * t), std::vector<float>(7, -1.f * t), {&f, &r});
      }
      w.EndEpisode(ep == 0);
    }
    std::vector<uint8_t> bad(5);
    w.BeginEpisode({"push", "x", 0, "none"});
    EXPECT_THROW(w.AddStep(std::vector<float>(8), std::vector<float>(7), {&bad, &bad}), std::invalid_argument);
  }
  std::ifstream ds(dir + "/dataset.json");
  const auto j = nlohmann::json::parse(ds);
  EXPECT_EQ(j["format"], "stwam-episodes-v1");
  EXPECT_EQ(j["control_hz"], 20);
  EXPECT_EQ(j["episodes"], 2);
  EXPECT_EQ(j["state_dim"], 8);
  EXPECT_EQ(j["cameras"][0]["name"], "front");
  EXPECT_EQ(j["cameras"][0]["height"], 3);
  EXPECT_EQ(j["cameras"][0]["width"], 4);
  std::ifstream mf(dir + "/episode_000001/meta.json");
  const auto meta = nlohmann::json::parse(mf);
  EXPECT_EQ(meta["num_steps"], 4);
  EXPECT_EQ(meta["success"], false);
  EXPECT_EQ(meta["seed"], 11);
  EXPECT_EQ(meta["labels"], "executed");
  EXPECT_EQ(std::filesystem::file_size(dir + "/episode_000001/states.f32"), 4u * 8 * 4);
  EXPECT_EQ(std::filesystem::file_size(dir + "/episode_000001/actions.f32"), 4u * 7 * 4);
  EXPECT_EQ(std::filesystem::file_size(dir + "/episode_000001/front.rgb"), 4u * 4 * 3 * 3);
  EXPECT_EQ(std::filesystem::file_size(dir + "/episode_000001/wrist.rgb"), 4u * 2 * 2 * 3);
  std::ifstream sf(dir + "/episode_000001/states.f32", std::ios::binary);
  std::vector<float> states(32);
  sf.read(reinterpret_cast<char*>(states.data()), 32 * 4);
  EXPECT_EQ(states[8 * 3], 1.5f);  // Step 3's state, little-endian float32.
  // Appending to the dataset continues its numbering; another layout is refused.
  {
    EpisodeWriter w(dir, cams, "eef_delta", 8, 7, 20);
    EXPECT_EQ(w.episodes(), 2);
  }
  EXPECT_THROW(EpisodeWriter(dir, {{"front", 8, 8}}, "eef_delta", 8, 7, 20), std::runtime_error);
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace stwam::sim
