// The stwam-piper control loop against the simulated arm on the in-process bus, with a scripted
// chunk source (no server): tracking, clamps, watchdog, faults, e-stop, dry run, confirmation, in
// the joint and the eef_delta action spaces.
#include "client/piper/piper_controller.h"

#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <future>
#include <map>
#include <mutex>
#include <opencv2/videoio.hpp>
#include <random>
#include <thread>

#include "client/piper/cameras.h"
#include "client/piper/can_bus.h"
#include "client/piper/sim_piper.h"
#include "client/piper_test_rig.h"
#include "server/server_process.h"

namespace stwam::piper {
namespace {

using namespace stwam::piper::testing;  // NOLINT: the rig's helpers.

TEST(PiperController, TracksTargetsAndDisablesAtTheEnd) {
  Rig rig;
  ScriptedSource src;
  const Joints goal{0.4, 0.9, -0.7, 0.3, -0.4, 0.6};
  src.action = [&](int64_t) {
    std::vector<float> a(goal.begin(), goal.end());
    a.push_back(0.0f);  // Half open: 0.035 m.
    return a;
  };
  ControllerOptions o = Fast();
  o.max_steps = 40;  // 2 s at 20 Hz.
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
  const RunResult r = c.Run();
  EXPECT_EQ(r.reason, StopReason::kCompleted) << r.message;
  EXPECT_EQ(r.steps, 40);
  EXPECT_GE(r.executor.queries, 10);
  const auto snap = rig.sim->snapshot();
  for (int j = 0; j < 6; ++j) {
    EXPECT_NEAR(r.last_command[j], goal[j], 1e-6) << "joint " << j + 1;
    EXPECT_NEAR(snap.q[j], goal[j], 0.02) << "joint " << j + 1;
  }
  EXPECT_NEAR(snap.gripper_m, 0.035, 0.003);
  EXPECT_GT(snap.joint_commands, 100);
  EXPECT_EQ(snap.rejected_commands, 0);
  EXPECT_EQ(snap.status.arm_status, kArmNormal);
  EXPECT_EQ(r.position_clamps, 0);
  ExpectDisabledAtEnd(rig.rec->sent(), r, *rig.sim);
  // Each joint burst is preceded by a motion-control frame: CAN control, MOVE J.
  int mc = 0;
  for (const auto& s : rig.rec->sent()) {
    if (s.frame.id != kIdMotionControl) continue;
    auto m = DecodeMotionControl(s.frame);
    ASSERT_TRUE(m.ok());
    EXPECT_EQ(m->ctrl_mode, kCtrlModeCan);
    EXPECT_EQ(m->move_mode, kMoveModeJ);
    ++mc;
  }
  EXPECT_EQ(mc, static_cast<int>(SentJointTargets(rig.rec->sent()).size()));
}

// A servo loop starved of CPU (here: stalled 150 ms, three control periods, in on_target, which
// runs on the servo thread) still takes every target in order: none is overwritten before it
// was taken, so no step is lost.
TEST(PiperController, StalledServoLoopLosesNoStep) {
  Rig rig;
  ScriptedSource src;
  src.action = [&](int64_t) { return std::vector<float>{0.1f, 0.2f, -0.1f, 0.f, 0.1f, 0.f, 0.f}; };
  ControllerOptions o = Fast();
  o.max_steps = 20;
  std::vector<int64_t> steps;  // Only touched by the servo thread until Run returns.
  o.on_target = [&](int64_t step, const Command&, double) {
    steps.push_back(step);
    if (step == 5 || step == 12) std::this_thread::sleep_for(milliseconds(150));
  };
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
  const RunResult r = c.Run();
  EXPECT_EQ(r.reason, StopReason::kCompleted) << r.message;
  EXPECT_EQ(r.steps, 20);
  ASSERT_EQ(steps.size(), 20u);
  for (int64_t i = 0; i < 20; ++i) EXPECT_EQ(steps[i], i);
}

TEST(PiperController, ClampsJointLimitsAndVelocity) {
  Rig rig;
  ScriptedSource src;
  src.action = [](int64_t step) {  // Wild targets: up to 5 rad beyond the limits, jumping every step.
    std::mt19937 rng(static_cast<uint32_t>(step));
    std::vector<float> a(7);
    for (auto& v : a) v = std::uniform_real_distribution<float>(-5.f, 5.f)(rng);
    return a;
  };
  ControllerOptions o = Fast();
  o.max_steps = 30;
  o.max_joint_velocity = 1.5;
  o.max_gripper_velocity = 0.05;
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
  const RunResult r = c.Run();
  EXPECT_EQ(r.reason, StopReason::kCompleted) << r.message;
  EXPECT_GT(r.position_clamps, 0);
  EXPECT_GT(r.velocity_clamps, 0);
  const auto sent = rig.rec->sent();
  const auto targets = SentJointTargets(sent);
  ASSERT_GT(targets.size(), 100u);
  const JointLimits lim;
  const double count = 1e-5;  // Rounding to 0.001 deg is 8.7e-6 rad at most.
  Joints prev = Rig::DefaultSim().initial;
  double max_step = 0;
  for (const auto& q : targets) {
    for (int j = 0; j < 6; ++j) {
      EXPECT_GE(q[j], lim.lower[j] + o.limit_margin - count) << "joint " << j + 1;
      EXPECT_LE(q[j], lim.upper[j] - o.limit_margin + count) << "joint " << j + 1;
      max_step = std::max(max_step, std::abs(q[j] - prev[j]));
    }
    prev = q;
  }
  EXPECT_LE(max_step, o.max_joint_velocity / o.servo_hz + 2 * count);
  EXPECT_GT(max_step, 0.9 * o.max_joint_velocity / o.servo_hz);  // The clamp was the binding limit.
  double prev_g = -1, max_g_step = 0;
  for (const auto& s : sent) {
    if (s.frame.id != kIdGripperCommand) continue;
    auto g = DecodeGripperCommand(s.frame);
    ASSERT_TRUE(g.ok());
    EXPECT_GE(g->stroke_m, 0.0);
    EXPECT_LE(g->stroke_m, 0.07);
    if (prev_g >= 0) max_g_step = std::max(max_g_step, std::abs(g->stroke_m - prev_g));
    prev_g = g->stroke_m;
  }
  EXPECT_LE(max_g_step, o.max_gripper_velocity / o.servo_hz + 1e-6);
  const auto snap = rig.sim->snapshot();
  EXPECT_EQ(snap.rejected_commands, 0);  // The arm never saw a target beyond its limits.
  EXPECT_EQ(snap.status.err_code, 0);
  ExpectDisabledAtEnd(sent, r, *rig.sim);
}

TEST(PiperController, WatchdogHoldsThenDisables) {
  Rig rig;
  ScriptedSource src;
  src.action = [](int64_t step) {
    std::vector<float> a{0.05f * static_cast<float>(step), 0.6f, -0.5f, 0.f, 0.2f, 0.f, 0.f};
    return a;
  };
  src.stall_from = 8;  // The third query never answers in time.
  src.stall = milliseconds(2500);
  ControllerOptions o = Fast();
  o.watchdog_hold = milliseconds(200);
  o.watchdog_disable = milliseconds(700);
  struct Tick {
    Joints q;
    bool holding;
  };
  std::vector<Tick> ticks;
  o.on_tick = [&](const Joints& q, double, bool holding) { ticks.push_back({q, holding}); };
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
  const RunResult r = c.Run();
  EXPECT_EQ(r.reason, StopReason::kWatchdog) << r.message;
  EXPECT_TRUE(r.watchdog_held);
  EXPECT_EQ(r.steps, 8);
  size_t first_hold = ticks.size();
  for (size_t i = 0; i < ticks.size(); ++i) {
    if (ticks[i].holding) {
      first_hold = i;
      break;
    }
  }
  ASSERT_LT(first_hold, ticks.size());
  // Held for (disable - hold) = 0.5 s: about 100 ticks at 200 Hz, all at the same position.
  EXPECT_GT(ticks.size() - first_hold, 20u);
  for (size_t i = first_hold; i < ticks.size(); ++i) {
    EXPECT_TRUE(ticks[i].holding);
    for (int j = 0; j < 6; ++j) EXPECT_EQ(ticks[i].q[j], ticks[first_hold].q[j]);
  }
  ExpectDisabledAtEnd(rig.rec->sent(), r, *rig.sim);
}

TEST(PiperController, PolicyErrorHoldsThenDisables) {
  {  // The server fails at the third query (step 8): hold at once, disable after watchdog_disable.
    Rig rig;
    ScriptedSource src;
    src.action = [](int64_t step) {
      return std::vector<float>{0.05f * static_cast<float>(step), 0.6f, -0.5f, 0.f, 0.2f, 0.f, 0.f};
    };
    src.stall_from = 8;  // Fails at once.
    ControllerOptions o = Fast();
    o.watchdog_hold = milliseconds(200);
    o.watchdog_disable = milliseconds(700);
    std::vector<std::pair<Joints, bool>> ticks;
    o.on_tick = [&](const Joints& q, double, bool holding) { ticks.emplace_back(q, holding); };
    PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
    const RunResult r = c.Run();
    EXPECT_EQ(r.reason, StopReason::kPolicyError) << r.message;
    EXPECT_NE(r.message.find("server gone"), std::string::npos) << r.message;
    EXPECT_NE(r.message.find("held"), std::string::npos) << r.message;
    EXPECT_TRUE(r.watchdog_held);
    EXPECT_EQ(r.steps, 8);
    ASSERT_FALSE(ticks.empty());
    ASSERT_TRUE(ticks.back().second);
    size_t first = ticks.size() - 1;
    while (first > 0 && ticks[first - 1].second) --first;
    EXPECT_GT(ticks.size() - first, 20u);  // About 0.7 s minus a control period at 200 Hz.
    for (size_t i = first; i < ticks.size(); ++i) EXPECT_EQ(ticks[i].first, ticks[first].first);
    ExpectDisabledAtEnd(rig.rec->sent(), r, *rig.sim);
  }
  {  // Before the first target nothing moved: stop at once, nothing held.
    Rig rig;
    ScriptedSource src;
    src.stall_from = 0;
    PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, Fast());
    const RunResult r = c.Run();
    EXPECT_EQ(r.reason, StopReason::kPolicyError) << r.message;
    EXPECT_EQ(r.steps, 0);
    EXPECT_FALSE(r.watchdog_held);
    ExpectDisabledAtEnd(rig.rec->sent(), r, *rig.sim);
  }
}

TEST(PiperController, ArmFaultStopsTheRun) {
  for (int variant = 0; variant < 2; ++variant) {
    Rig rig;
    ScriptedSource src;
    ControllerOptions o = Fast();
    std::thread inject([&] {
      std::this_thread::sleep_for(milliseconds(600));
      if (variant == 0) {
        rig.sim->InjectArmFault(kArmCollision);
      } else {
        rig.sim->InjectMotorError(3, 0x04);  // Over-current.
      }
    });
    PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
    const RunResult r = c.Run();
    inject.join();
    EXPECT_EQ(r.reason, StopReason::kArmFault) << r.message;
    EXPECT_NE(r.message.find(variant == 0 ? "collision" : "motor error bits 0x4"), std::string::npos) << r.message;
    EXPECT_GT(r.steps, 0);
    ExpectDisabledAtEnd(rig.rec->sent(), r, *rig.sim);
  }
}

TEST(PiperController, EmergencyStopSendsEstopThenDisables) {
  Rig rig;
  ScriptedSource src;
  ControllerOptions o = Fast();
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
  std::thread stopper([&] {
    std::this_thread::sleep_for(milliseconds(500));
    c.RequestEmergencyStop();
  });
  const RunResult r = c.Run();
  stopper.join();
  EXPECT_EQ(r.reason, StopReason::kEmergencyStop) << r.message;
  const auto sent = rig.rec->sent();
  size_t estop = sent.size(), disable = sent.size();
  for (size_t i = 0; i < sent.size(); ++i) {
    if (sent[i].frame.id == kIdEmergencyStop && estop == sent.size()) estop = i;
    if (sent[i].frame.id == kIdMotorEnable && sent[i].frame.data[1] == 0x01 && disable == sent.size()) disable = i;
  }
  ASSERT_LT(estop, sent.size());
  EXPECT_EQ(sent[estop].frame.data[0], 0x01);
  EXPECT_LT(estop, disable);
  EXPECT_EQ(rig.sim->snapshot().estop_frames, 1);
  EXPECT_EQ(rig.sim->snapshot().status.arm_status, kArmEmergencyStop);
  ExpectDisabledAtEnd(sent, r, *rig.sim);
}

TEST(PiperController, DryRunAndRefusalsSendNothing) {
  {  // Dry run: the whole loop, no frame.
    Rig rig;
    ScriptedSource src;
    src.action = [](int64_t) { return std::vector<float>{1.f, 1.f, -1.f, 1.f, 1.f, 1.f, 1.f}; };
    ControllerOptions o = Fast();
    o.dry_run = true;
    o.max_steps = 10;
    PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
    const RunResult r = c.Run();
    EXPECT_EQ(r.reason, StopReason::kCompleted) << r.message;
    EXPECT_EQ(r.steps, 10);
    EXPECT_GT(r.servo_ticks, 0);
    EXPECT_EQ(r.motion_frames, 0);
    EXPECT_TRUE(rig.rec->sent().empty());
    const auto snap = rig.sim->snapshot();
    for (int j = 0; j < 6; ++j) EXPECT_EQ(snap.q[j], Rig::DefaultSim().initial[j]);
    EXPECT_NE(r.last_command[0], 0.0);  // Commands were computed.
  }
  {  // The operator says no.
    Rig rig;
    ScriptedSource src;
    ControllerOptions o = Fast();
    bool asked = false;
    o.confirm = [&](const ArmState& arm) {
      asked = true;
      EXPECT_NEAR(arm.q[1], 0.5, 1e-4);  // It sees the arm's pose before deciding.
      return false;
    };
    PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
    const RunResult r = c.Run();
    EXPECT_TRUE(asked);
    EXPECT_EQ(r.reason, StopReason::kNotConfirmed);
    EXPECT_TRUE(OnlyQueries(rig.rec->sent()));
    EXPECT_FALSE(rig.rec->sent().empty());
  }
  {  // A fault before start: refused, nothing enabled.
    Rig rig;
    rig.sim->InjectArmFault(kArmEmergencyStop);
    std::this_thread::sleep_for(milliseconds(50));  // Reported before the controller reads it.
    ScriptedSource src;
    PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, Fast());
    const RunResult r = c.Run();
    EXPECT_EQ(r.reason, StopReason::kArmFault);
    EXPECT_TRUE(rig.rec->sent().empty());
  }
  {  // No arm on the bus.
    auto [a, b] = MakeInProcessBus();
    auto cam1 = *OpenCamera("synthetic"), cam2 = *OpenCamera("synthetic");
    ScriptedSource src;
    ControllerOptions o = Fast();
    o.startup_timeout = milliseconds(300);
    PiperController c(a.get(), {cam1.get(), cam2.get()}, TestInfo(), &src, o);
    const RunResult r = c.Run();
    EXPECT_EQ(r.reason, StopReason::kBusError);
    EXPECT_NE(r.message.find("no complete feedback"), std::string::npos) << r.message;
  }
}

TEST(PiperController, RejectsUnsupportedConfigurations) {
  Rig rig;
  ScriptedSource src;
  ControllerOptions o = Fast();
  o.action_space = ActionSpace::kEefDelta;
  EXPECT_NO_THROW(PiperController(rig.rec.get(), rig.cameras(), TestInfo(), &src, o));
  o.eef.max_delta_m = 0;
  EXPECT_THROW(PiperController(rig.rec.get(), rig.cameras(), TestInfo(), &src, o), std::invalid_argument);
  o.eef = EefLimits();
  o.eef.workspace_lower[2] = o.eef.workspace_upper[2];
  EXPECT_THROW(PiperController(rig.rec.get(), rig.cameras(), TestInfo(), &src, o), std::invalid_argument);
  v1::PolicyInfo info = TestInfo();
  info.set_action_dim(6);
  EXPECT_THROW(PiperController(rig.rec.get(), rig.cameras(), info, &src, Fast()), std::invalid_argument);
  EXPECT_THROW(PiperController(rig.rec.get(), {rig.cams[0].get()}, TestInfo(), &src, Fast()), std::invalid_argument);
  o = Fast();
  o.limit_margin = 2.0;
  EXPECT_THROW(PiperController(rig.rec.get(), rig.cameras(), TestInfo(), &src, o), std::invalid_argument);
  EXPECT_FALSE(ParseActionSpace("cartesian").ok());
  EXPECT_TRUE(ParseActionSpace("eef_delta").ok());
}

TEST(PiperController, StateAndActionMapping) {
  ArmState arm;
  arm.q = {0.1, 0.2, -0.3, 0.4, -0.5, 0.6};
  arm.gripper_m = 0.0175;  // A quarter open.
  const auto s = StateFromArm(arm, GripperUnits::kSigned, 0.07, 8);
  ASSERT_EQ(s.size(), 8u);
  EXPECT_FLOAT_EQ(s[2], -0.3f);
  EXPECT_FLOAT_EQ(s[6], 0.5f);  // 1 - 2 * 0.25
  EXPECT_EQ(s[7], 0.f);
  EXPECT_FLOAT_EQ(StateFromArm(arm, GripperUnits::kMeters, 0.07, 8)[6], 0.0175f);
  Joints q;
  double g;
  TargetsFromAction({0.1f, 0.2f, 0.3f, 0.4f, 0.5f, 0.6f, -1.f}, GripperUnits::kSigned, 0.07, &q, &g);
  EXPECT_NEAR(q[5], 0.6, 1e-6);
  EXPECT_NEAR(g, 0.07, 1e-9);  // -1 = open.
  TargetsFromAction({0, 0, 0, 0, 0, 0, 1.f}, GripperUnits::kSigned, 0.07, &q, &g);
  EXPECT_NEAR(g, 0.0, 1e-9);

  // eef_delta: the state is the end pose; deltas are limited, added per component and wrapped.
  arm.pose = {0.2, -0.1, 0.3, 0.5, 1.4, 3.12};
  const auto se = StateFromArm(arm, GripperUnits::kSigned, 0.07, 8, ActionSpace::kEefDelta);
  EXPECT_FLOAT_EQ(se[0], 0.2f);
  EXPECT_FLOAT_EQ(se[2], 0.3f);
  EXPECT_FLOAT_EQ(se[5], 3.12f);
  EXPECT_FLOAT_EQ(se[6], 0.5f);
  EXPECT_EQ(se[7], 0.f);
  EefLimits lim;
  lim.max_delta_m = 0.01;
  lim.max_delta_rad = 0.05;
  EndPose t;
  // Within the limits: plain sums; rz 3.12 + 0.04 wraps to 3.16 - 2 pi.
  EXPECT_FALSE(EefTargetFromAction({0.001f, 0.002f, -0.003f, 0.01f, -0.02f, 0.04f, -1.f}, arm.pose, lim,
                                   GripperUnits::kSigned, 0.07, &t, &g));
  EXPECT_NEAR(t.x, 0.201, 1e-7);
  EXPECT_NEAR(t.y, -0.098, 1e-7);
  EXPECT_NEAR(t.z, 0.297, 1e-7);
  EXPECT_NEAR(t.rx, 0.51, 1e-7);
  EXPECT_NEAR(t.ry, 1.38, 1e-7);
  EXPECT_NEAR(t.rz, 3.16 - 2 * 3.14159265358979, 1e-6);
  EXPECT_NEAR(g, 0.07, 1e-9);
  // (0.03, 0.04, 0) is 5 cm long: scaled to 1 cm, same direction; rotations (0.1, -0.05, 0.02)
  // scaled by 0.5 so that the largest is 0.05.
  EXPECT_TRUE(EefTargetFromAction({0.03f, 0.04f, 0.f, 0.1f, -0.05f, 0.02f, 1.f}, arm.pose, lim, GripperUnits::kSigned,
                                  0.07, &t, &g));
  EXPECT_NEAR(t.x, 0.206, 1e-7);
  EXPECT_NEAR(t.y, -0.092, 1e-7);
  EXPECT_NEAR(t.z, 0.3, 1e-7);
  EXPECT_NEAR(t.rx, 0.55, 1e-7);
  EXPECT_NEAR(t.ry, 1.375, 1e-7);
  EXPECT_NEAR(t.rz, 3.13, 1e-7);
  EXPECT_NEAR(g, 0.0, 1e-9);
  EXPECT_NEAR(WrapAngle(3 * 3.14159265358979 / 2), -3.14159265358979 / 2, 1e-9);
}

// eef_delta: deltas added to the measured pose, sent through MOVE P and 0x152..0x154.
SimPiperOptions EefSim() {
  SimPiperOptions so = Rig::DefaultSim();
  so.initial_pose = {0.25, 0.0, 0.30, 0.0, 1.4835, 3.1};  // rz near +pi: the run crosses it.
  return so;
}

TEST(PiperControllerEef, AddsDeltasToTheMeasuredPoseAndSendsMoveP) {
  Rig rig(EefSim());
  ScriptedSource src;
  const std::array<float, 6> d{0.004f, -0.002f, 0.003f, 0.01f, 0.f, 0.02f};
  src.action = [&](int64_t) {
    std::vector<float> a(d.begin(), d.end());
    a.push_back(1.0f);  // Closed.
    return a;
  };
  ControllerOptions o = Fast();
  o.action_space = ActionSpace::kEefDelta;
  o.max_steps = 30;
  std::map<int64_t, Command> targets;
  o.on_target = [&](int64_t step, const Command& target, double) { targets[step] = target; };
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
  const RunResult r = c.Run();
  EXPECT_EQ(r.reason, StopReason::kCompleted) << r.message;
  EXPECT_EQ(r.steps, 30);
  EXPECT_EQ(r.delta_clamps, 0);
  // Each step's target is the pose its observation reported plus the delta.
  const auto states = src.states();
  ASSERT_EQ(states.size(), 30u);
  ASSERT_EQ(targets.size(), 30u);
  for (const auto& [step, target] : targets) {
    const auto& st = states.at(step);
    ASSERT_EQ(st.size(), 8u);
    EXPECT_FLOAT_EQ(st[6], 1.0f) << "step " << step;  // Starts closed (stroke 0) and stays closed.
    EXPECT_EQ(st[7], 0.f);
    for (int k = 0; k < 6; ++k) {
      EXPECT_NEAR(WrapAngle(target[k] - (static_cast<double>(st[k]) + d[k])), 0.0, 2e-6)
          << "step " << step << " component " << k;
    }
  }
  const auto snap = rig.sim->snapshot();
  const EndPose p0 = EefSim().initial_pose;
  // The arm moved along the delta: at most 30 deltas (each target is measured + delta), and a good
  // part of that (the arm's lag is shorter than a control period).
  const double dist = std::hypot(snap.pose.x - p0.x, snap.pose.y - p0.y, snap.pose.z - p0.z);
  const double dlen = std::hypot(d[0], d[1], d[2]);
  EXPECT_LE(dist, 30 * dlen + 1e-4);
  EXPECT_GT(dist, 0.25 * 30 * dlen);
  const double cosine =
      ((snap.pose.x - p0.x) * d[0] + (snap.pose.y - p0.y) * d[1] + (snap.pose.z - p0.z) * d[2]) / (dist * dlen);
  EXPECT_GT(cosine, 0.99);
  // Yaw crossed +pi the short way: now negative, and moved forward.
  EXPECT_LT(snap.pose.rz, 0.0);
  EXPECT_GT(WrapAngle(snap.pose.rz - p0.rz), 0.25 * 30 * d[5]);
  EXPECT_LE(WrapAngle(snap.pose.rz - p0.rz), 30 * d[5] + 1e-4);
  // MOVE P only: no joint targets; the sim's joints did not move.
  EXPECT_GT(snap.pose_commands, 100);
  EXPECT_EQ(snap.joint_commands, 0);
  EXPECT_EQ(snap.rejected_commands, 0);
  for (int j = 0; j < 6; ++j) EXPECT_EQ(snap.q[j], Rig::DefaultSim().initial[j]);
  const auto sent = rig.rec->sent();
  EXPECT_TRUE(SentJointTargets(sent).empty());
  int mc = 0;
  for (const auto& s : sent) {
    if (s.frame.id != kIdMotionControl) continue;
    auto m = DecodeMotionControl(s.frame);
    ASSERT_TRUE(m.ok());
    EXPECT_EQ(m->move_mode, kMoveModeP);
    ++mc;
  }
  EXPECT_EQ(mc, static_cast<int>(SentPoseTargets(sent).size()));
  EXPECT_NEAR(snap.gripper_m, 0.0, 1e-4);
  ExpectDisabledAtEnd(sent, r, *rig.sim);
}

TEST(PiperControllerEef, ClampsDeltasWorkspaceAndVelocity) {
  Rig rig(EefSim());
  ScriptedSource src;
  src.action = [](int64_t step) {  // Wild deltas: up to 1 m and 1 rad per step.
    std::mt19937 rng(static_cast<uint32_t>(step) + 100);
    std::vector<float> a(7);
    for (auto& v : a) v = std::uniform_real_distribution<float>(-1.f, 1.f)(rng);
    return a;
  };
  ControllerOptions o = Fast();
  o.action_space = ActionSpace::kEefDelta;
  o.max_steps = 30;
  o.eef.max_delta_m = 0.02;
  o.eef.max_delta_rad = 0.1;
  o.eef.max_linear_velocity = 0.2;
  o.eef.max_angular_velocity = 1.0;
  o.eef.workspace_lower = {0.22, -0.03, 0.28};
  o.eef.workspace_upper = {0.28, 0.03, 0.33};
  std::map<int64_t, Command> targets;
  o.on_target = [&](int64_t step, const Command& target, double) { targets[step] = target; };
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
  const RunResult r = c.Run();
  EXPECT_EQ(r.reason, StopReason::kCompleted) << r.message;
  EXPECT_EQ(r.delta_clamps, 30);
  EXPECT_GT(r.position_clamps, 0);
  EXPECT_GT(r.velocity_clamps, 0);
  const auto states = src.states();
  for (const auto& [step, target] : targets) {
    const auto& st = states.at(step);
    EXPECT_LE(std::hypot(target[0] - st[0], target[1] - st[1], target[2] - st[2]), o.eef.max_delta_m + 1e-6);
    for (int k = 3; k < 6; ++k) EXPECT_LE(std::abs(WrapAngle(target[k] - st[k])), o.eef.max_delta_rad + 1e-6);
  }
  const auto poses = SentPoseTargets(rig.rec->sent());
  ASSERT_GT(poses.size(), 100u);
  const double um = 1e-6, mdeg = 1e-5;  // One count of each unit, with rounding to spare.
  EndPose prev = EefSim().initial_pose;
  double max_lin = 0, max_ang = 0;
  for (const auto& p : poses) {
    const Command v = PoseToCommand(p);
    for (int k = 0; k < 3; ++k) {
      EXPECT_GE(v[k], o.eef.workspace_lower[k] - um) << "axis " << k;
      EXPECT_LE(v[k], o.eef.workspace_upper[k] + um) << "axis " << k;
    }
    max_lin = std::max(max_lin, std::hypot(p.x - prev.x, p.y - prev.y, p.z - prev.z));
    const Command pv = PoseToCommand(prev);
    for (int k = 3; k < 6; ++k) max_ang = std::max(max_ang, std::abs(WrapAngle(v[k] - pv[k])));
    prev = p;
  }
  EXPECT_LE(max_lin, o.eef.max_linear_velocity / o.servo_hz + 2 * um);
  EXPECT_GT(max_lin, 0.9 * o.eef.max_linear_velocity / o.servo_hz);
  EXPECT_LE(max_ang, o.eef.max_angular_velocity / o.servo_hz + 2 * mdeg);
  EXPECT_GT(max_ang, 0.9 * o.eef.max_angular_velocity / o.servo_hz);
  EXPECT_EQ(rig.sim->snapshot().rejected_commands, 0);
  ExpectDisabledAtEnd(rig.rec->sent(), r, *rig.sim);
}

TEST(PiperControllerEef, UnreachablePoseFaultStopsTheRun) {
  SimPiperOptions so = EefSim();
  so.initial_pose.x = 0.55;  // 0.63 m from the base; the sim refuses beyond 0.65 m.
  Rig rig(so);
  ScriptedSource src;
  src.action = [](int64_t) { return std::vector<float>{0.01f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f}; };
  ControllerOptions o = Fast();
  o.action_space = ActionSpace::kEefDelta;
  o.eef.max_linear_velocity = 0.5;
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
  const RunResult r = c.Run();
  EXPECT_EQ(r.reason, StopReason::kArmFault) << r.message;
  EXPECT_NE(r.message.find("no IK solution"), std::string::npos) << r.message;
  EXPECT_GT(r.steps, 0);
  const auto snap = rig.sim->snapshot();
  EXPECT_GT(snap.rejected_commands, 0);
  EXPECT_LE(std::hypot(snap.pose.x, snap.pose.y, snap.pose.z), so.reach_m + 1e-6);
  ExpectDisabledAtEnd(rig.rec->sent(), r, *rig.sim);
}

TEST(PiperCameras, SpecsVideoFileAndSynthetic) {
  auto specs = ParseCameraSpecs("front=/dev/video0,wrist=synthetic:64x48");
  ASSERT_TRUE(specs.ok());
  ASSERT_EQ(specs->size(), 2u);
  EXPECT_EQ((*specs)[1].first, "wrist");
  EXPECT_EQ((*specs)[1].second, "synthetic:64x48");
  EXPECT_FALSE(ParseCameraSpecs("front").ok());
  EXPECT_FALSE(ParseCameraSpecs("front=a,front=b").ok());
  EXPECT_FALSE(ParseCameraSpecs("=x").ok());
  EXPECT_FALSE(OpenCamera("synthetic:0x3").ok());
  EXPECT_EQ(OpenCamera("/nonexistent/video.avi").status().code(), absl::StatusCode::kNotFound);

  auto syn = OpenCamera("synthetic:64x48");
  ASSERT_TRUE(syn.ok());
  auto img = (*syn)->Read();
  ASSERT_TRUE(img.ok());
  EXPECT_EQ(img->width, 64);
  EXPECT_EQ(img->data.size(), 64u * 48 * 3);

  server::testing::TempDir dir;
  const std::string path = dir.File("cam.avi");
  {
    cv::VideoWriter w(path, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 10, cv::Size(40, 30));
    ASSERT_TRUE(w.isOpened());
    for (int i = 0; i < 3; ++i) w.write(cv::Mat(30, 40, CV_8UC3, cv::Scalar(0, 0, 80 * i + 40)));  // BGR: red grows.
  }
  auto cam = OpenCamera(path);
  ASSERT_TRUE(cam.ok()) << cam.status();
  std::vector<int> reds;
  for (int i = 0; i < 5; ++i) {  // Loops after 3 frames.
    auto f = (*cam)->Read();
    ASSERT_TRUE(f.ok()) << f.status();
    EXPECT_EQ(f->width, 40);
    EXPECT_EQ(f->height, 30);
    reds.push_back(f->data[(15 * 40 + 20) * 3]);  // R of the centre pixel (RGB).
  }
  EXPECT_NEAR(reds[0], 40, 8);
  EXPECT_NEAR(reds[2], 200, 8);
  EXPECT_NEAR(reds[3], reds[0], 2);
}

}  // namespace
}  // namespace stwam::piper
