// The parts of the Piper controller on their own: the clamps (pure functions), the target
// mailbox, the safety monitor, Validate, and the arm link against the simulated arm.
#include <gtest/gtest.h>

#include <thread>

#include "client/piper/arm_link.h"
#include "client/piper/clamps.h"
#include "client/piper/piper_controller.h"
#include "client/piper/safety_monitor.h"
#include "client/piper/sim_piper.h"
#include "client/piper/target_mailbox.h"
#include "client/piper_test_rig.h"

namespace stwam::piper {
namespace {

using namespace stwam::piper::testing;  // NOLINT: the rig's helpers.
using Clock = std::chrono::steady_clock;

TEST(PiperClamps, JointsClampToTheShrunkLimitsAndTheStep) {
  const JointLimits hard;
  Joints lo, hi;
  for (int j = 0; j < 6; ++j) {
    lo[j] = hard.lower[j] + 0.05;
    hi[j] = hard.upper[j] - 0.05;
  }
  Command cmd{0, 0.5, -0.5, 0, 0, 0};
  // J1 far beyond its upper limit, J2 a small step, J3 below its limit, the rest where they are.
  Clamped c = ClampJoints({3.0, 0.505, -3.5, 0, 0, 0}, lo, hi, hard, 0.01, &cmd);
  EXPECT_TRUE(c.position);
  EXPECT_TRUE(c.velocity);
  EXPECT_DOUBLE_EQ(cmd[0], 0.01);
  EXPECT_DOUBLE_EQ(cmd[1], 0.505);
  EXPECT_DOUBLE_EQ(cmd[2], -0.51);
  // Converged: at the shrunk limit exactly.
  for (int i = 0; i < 1000; ++i) ClampJoints({3.0, 0.505, -3.5, 0, 0, 0}, lo, hi, hard, 0.01, &cmd);
  EXPECT_DOUBLE_EQ(cmd[0], hi[0]);
  EXPECT_DOUBLE_EQ(cmd[2], lo[2]);
  // A start outside the margin (J2 resting on 0) converges from there, never beyond the hard limit.
  Command rest{0, 0, 0, 0, 0, 0};
  c = ClampJoints({0, 0, 0, 0, 0, 0}, lo, hi, hard, 0.01, &rest);
  EXPECT_TRUE(c.position);
  EXPECT_DOUBLE_EQ(rest[1], 0.01);  // Towards lo[1] = 0.05, one step.
  EXPECT_DOUBLE_EQ(rest[2], -0.01);
  c = ClampJoints(rest, lo, hi, hard, 0.01, &rest);
  EXPECT_GE(rest[1], hard.lower[1]);
}

TEST(PiperClamps, EefKeepsTheDirectionAndTheWorkspace) {
  EefLimits e;
  Command cmd{0.2, 0.0, 0.3, 0.0, 0.0, 0.0};
  // 3-4-0 direction, 5 cm asked, 1 cm allowed: scaled along the line.
  Clamped c = ClampEef({0.23, 0.04, 0.3, 0.1, -0.2, 0.0}, e, 0.01, 0.05, &cmd);
  EXPECT_FALSE(c.position);
  EXPECT_TRUE(c.velocity);
  EXPECT_NEAR(cmd[0], 0.206, 1e-12);
  EXPECT_NEAR(cmd[1], 0.008, 1e-12);
  EXPECT_NEAR(cmd[3], 0.05, 1e-12);
  EXPECT_NEAR(cmd[4], -0.05, 1e-12);
  // Below the workspace floor: clamped to it.
  Command low{0.2, 0.0, 0.06, 0, 0, 0};
  c = ClampEef({0.2, 0.0, -1.0, 0, 0, 0}, e, 1.0, 1.0, &low);
  EXPECT_TRUE(c.position);
  EXPECT_DOUBLE_EQ(low[2], e.workspace_lower[2]);
}

TEST(PiperClamps, GripperStaysInItsStroke) {
  double g = 0.01;
  Clamped c = ClampGripper(0.2, 0.07, 0.005, &g);
  EXPECT_TRUE(c.position);
  EXPECT_TRUE(c.velocity);
  EXPECT_DOUBLE_EQ(g, 0.015);
  c = ClampGripper(-1.0, 0.07, 1.0, &g);
  EXPECT_DOUBLE_EQ(g, 0.0);
  c = ClampGripper(0.03, 0.07, 1.0, &g);
  EXPECT_FALSE(c.position);
  EXPECT_FALSE(c.velocity);
  EXPECT_DOUBLE_EQ(g, 0.03);
}

TEST(PiperClamps, NarrowedLimitsUseTheArmsOwnWhenTheyHaveRange) {
  const JointLimits sdk;
  std::array<std::optional<MotorLimits>, 6> reported;
  reported[0] = MotorLimits{1, 1.0, -1.5, 3.0};    // Narrower: used.
  reported[1] = MotorLimits{2, 4.0, -1.0, 3.0};    // Wider: the SDK's bound stays.
  reported[2] = MotorLimits{3, -2.0, -2.01, 3.0};  // 0.01 rad of range: bogus, ignored.
  int ignored = -1;
  const JointLimits n = NarrowedLimits(sdk, reported, 0.02, &ignored);
  EXPECT_EQ(ignored, 1);
  EXPECT_DOUBLE_EQ(n.upper[0], 1.0);
  EXPECT_DOUBLE_EQ(n.lower[0], -1.5);
  EXPECT_DOUBLE_EQ(n.upper[1], sdk.upper[1]);
  EXPECT_DOUBLE_EQ(n.lower[1], sdk.lower[1]);
  EXPECT_DOUBLE_EQ(n.lower[2], sdk.lower[2]);
  EXPECT_DOUBLE_EQ(n.upper[5], sdk.upper[5]);
}

TEST(PiperMailbox, HandsOverEachTargetOnce) {
  TargetMailbox box;
  EXPECT_FALSE(box.Take().has_value());
  Target t;
  t.step = 3;
  t.gripper_m = 0.02;
  EXPECT_TRUE(box.Publish(t, milliseconds(0)));
  EXPECT_TRUE(box.Pending());
  auto got = box.Take();
  ASSERT_TRUE(got.has_value());
  EXPECT_EQ(got->step, 3);
  EXPECT_DOUBLE_EQ(got->gripper_m, 0.02);
  EXPECT_FALSE(box.Take().has_value());
  EXPECT_EQ(box.taken(), 1);
  // An untaken target: Publish waits for the consumer, and overwrites only after the wait.
  t.step = 4;
  EXPECT_TRUE(box.Publish(t, milliseconds(0)));
  std::thread consumer([&] {
    std::this_thread::sleep_for(milliseconds(50));
    EXPECT_EQ(box.Take()->step, 4);
  });
  t.step = 5;
  EXPECT_TRUE(box.Publish(t, milliseconds(2000)));  // Waited for the take: nothing lost.
  consumer.join();
  t.step = 6;
  EXPECT_FALSE(box.Publish(t, milliseconds(10)));  // Nobody took 5.
  EXPECT_EQ(box.Take()->step, 6);
  box.Publish(t, milliseconds(0));
  box.Cancel();
  const auto t0 = Clock::now();
  EXPECT_FALSE(box.Publish(t, milliseconds(5000)));  // Cancelled: no wait.
  EXPECT_LT(Clock::now() - t0, milliseconds(1000));
}

TEST(PiperSafetyMonitor, WatchdogHoldsThenStops) {
  SafetyOptions so;
  so.watchdog_hold = milliseconds(100);
  so.watchdog_disable = milliseconds(300);
  so.first_chunk_timeout = milliseconds(1000);
  const auto t0 = Clock::now();
  SafetyMonitor m(so, t0);
  const absl::Status ok;
  EXPECT_FALSE(m.CheckTargets(t0 + milliseconds(900), false, ok, false, 0).stop);  // Warm-up.
  auto v = m.CheckTargets(t0 + milliseconds(1001), false, ok, false, 0);
  ASSERT_TRUE(v.stop);
  EXPECT_EQ(v.stop->reason, StopReason::kWatchdog);
  EXPECT_FALSE(m.OnTarget(t0));
  v = m.CheckTargets(t0 + milliseconds(50), false, ok, false, 1);
  EXPECT_FALSE(v.stop || v.start_hold);
  v = m.CheckTargets(t0 + milliseconds(150), false, ok, false, 1);
  EXPECT_TRUE(v.start_hold);
  EXPECT_TRUE(m.holding());
  v = m.CheckTargets(t0 + milliseconds(160), false, ok, false, 1);
  EXPECT_FALSE(v.start_hold);                       // Only the first tick of a hold.
  EXPECT_TRUE(m.OnTarget(t0 + milliseconds(200)));  // Ended a hold.
  EXPECT_FALSE(m.holding());
  v = m.CheckTargets(t0 + milliseconds(501), false, ok, false, 2);
  ASSERT_TRUE(v.stop);
  EXPECT_EQ(v.stop->reason, StopReason::kWatchdog);
  EXPECT_TRUE(m.ever_held());
}

TEST(PiperSafetyMonitor, FailedPolicyHoldsUntilTheWatchdogWouldStop) {
  SafetyOptions so;
  so.watchdog_hold = milliseconds(100);
  so.watchdog_disable = milliseconds(300);
  const auto t0 = Clock::now();
  SafetyMonitor m(so, t0);
  m.OnTarget(t0);
  const absl::Status failed = absl::InternalError("boom");
  auto v = m.CheckTargets(t0 + milliseconds(10), true, failed, false, 1);
  EXPECT_TRUE(v.start_hold);
  EXPECT_FALSE(v.stop);
  v = m.CheckTargets(t0 + milliseconds(301), true, failed, false, 1);
  ASSERT_TRUE(v.stop);
  EXPECT_EQ(v.stop->reason, StopReason::kPolicyError);
  EXPECT_NE(v.stop->message.find("boom"), std::string::npos);
  // A pending target is served first; an ok end completes.
  EXPECT_FALSE(m.CheckTargets(t0 + milliseconds(10), true, absl::OkStatus(), true, 1).stop);
  v = m.CheckTargets(t0 + milliseconds(10), true, absl::OkStatus(), false, 7);
  ASSERT_TRUE(v.stop);
  EXPECT_EQ(v.stop->reason, StopReason::kCompleted);
  EXPECT_EQ(v.stop->message, "7 control steps");
}

TEST(PiperSafetyMonitor, ArmChecks) {
  SafetyOptions so;
  so.feedback_timeout = milliseconds(100);
  so.check_pose_feedback = true;
  const auto now = Clock::now();
  SafetyMonitor m(so, now);
  ArmState arm;
  arm.last_joint_feedback = arm.last_pose_feedback = now;
  arm.motor_status_mask = 0x3F;
  EXPECT_FALSE(m.CheckArm(arm, now).has_value());
  arm.last_pose_feedback = now - milliseconds(200);
  auto s = m.CheckArm(arm, now);
  ASSERT_TRUE(s);
  EXPECT_EQ(s->reason, StopReason::kBusError);
  EXPECT_NE(s->message.find("end-pose"), std::string::npos);
  arm.last_pose_feedback = now;
  arm.status.arm_status = 0x33;  // Unknown.
  s = m.CheckArm(arm, now);
  ASSERT_TRUE(s);
  EXPECT_EQ(s->reason, StopReason::kArmFault);
  arm.status.arm_status = kArmNormal;
  arm.have_gripper = true;
  arm.gripper_status = kGripperEnabledBit | 0x80;  // Enabled and homed: healthy.
  EXPECT_FALSE(m.CheckArm(arm, now).has_value());
  arm.gripper_status |= 0x10;  // Sensor error.
  s = m.CheckArm(arm, now);
  ASSERT_TRUE(s);
  EXPECT_NE(s->message.find("gripper error bits 0x10"), std::string::npos) << s->message;
  arm.gripper_status = 0;
  arm.motor_status[2] = 0x80;  // Stall.
  s = m.CheckArm(arm, now);
  ASSERT_TRUE(s);
  EXPECT_NE(s->message.find("motor error bits 0x80"), std::string::npos) << s->message;
}

TEST(PiperValidate, OptionsAndModel) {
  ControllerOptions o;
  v1::PolicyInfo info = TestInfo();
  EXPECT_TRUE(Validate(o, info, 2).ok());
  EXPECT_FALSE(Validate(o, info, 1).ok());
  o.servo_hz = 0;
  EXPECT_NE(Validate(o, info, 2).message().find("servo_hz"), std::string::npos);
  o = ControllerOptions();
  o.limit_margin = -0.1;
  EXPECT_NE(Validate(o, info, 2).message().find("limit_margin"), std::string::npos);
  o = ControllerOptions();
  o.watchdog_disable = milliseconds(10);
  EXPECT_NE(Validate(o, info, 2).message().find("watchdog_disable"), std::string::npos);
  o = ControllerOptions();
  o.action_space = ActionSpace::kEefDelta;
  o.eef.workspace_lower[0] = NAN;
  EXPECT_NE(Validate(o, info, 2).message().find("workspace x"), std::string::npos);
  info.set_state_dim(6);
  EXPECT_NE(Validate(ControllerOptions(), info, 2).message().find("state_dim"), std::string::npos);
  info = TestInfo();
  info.set_control_hz(0);
  EXPECT_NE(Validate(ControllerOptions(), info, 2).message().find("control_hz"), std::string::npos);
}

TEST(PiperArmLink, HandshakesQueriesAndClearErrorsAgainstTheSimulatedArm) {
  Rig rig;
  ArmLink link(rig.rec.get(), false);
  ASSERT_TRUE(link.WaitFor(milliseconds(2000), [](const ArmState& a) { return a.motor_status_mask == 0x3F; }));
  EXPECT_TRUE(link.state().AllMotorsDisabled());
  ASSERT_TRUE(link.Enable(milliseconds(2000)));
  EXPECT_TRUE(link.state().AllMotorsEnabled());
  int enables7 = 0, enablesFF = 0;
  for (const auto& s : rig.rec->sent()) {
    enables7 += s.frame.id == kIdMotorEnable && s.frame.data[0] == 7 && s.frame.data[1] == 0x02;
    enablesFF += s.frame.id == kIdMotorEnable && s.frame.data[0] == 0xFF && s.frame.data[1] == 0x02;
  }
  EXPECT_GE(enables7, 2);
  EXPECT_GE(enablesFF, 2);
  ASSERT_TRUE(link.QuerySettings(milliseconds(2000)));
  EXPECT_EQ(link.state().Firmware().value_or(""), "S-V1.6-3");
  ASSERT_TRUE(link.state().crash_protection.has_value());
  EXPECT_EQ((*link.state().crash_protection)[0], 1);
  ASSERT_TRUE(link.state().motor_limits[1].has_value());
  EXPECT_NEAR(link.state().motor_limits[1]->max_angle_rad, 179.9 * M_PI / 180, 1e-9);
  rig.sim->InjectMotorError(2, 0x04);
  ASSERT_TRUE(link.WaitFor(milliseconds(1000), [](const ArmState& a) { return a.MotorErrors() != 0; }));
  ASSERT_TRUE(link.ClearJointErrors(7, milliseconds(1000)));
  EXPECT_EQ(link.state().last_ack->index, 0x75);
  EXPECT_TRUE(link.WaitFor(milliseconds(1000), [](const ArmState& a) { return a.MotorErrors() == 0; }));
  EXPECT_EQ(rig.sim->snapshot().clear_errors, 1);
  ASSERT_TRUE(link.Disable(milliseconds(2000)));
  EXPECT_TRUE(link.state().AllMotorsDisabled());
  EXPECT_TRUE(link.WaitUntilAtRest(milliseconds(2000), milliseconds(200), 0.002));
  EXPECT_TRUE(link.bus_error().empty());
  EXPECT_EQ(link.state().malformed_frames, 0);
}

TEST(PiperArmLink, DryRunSendsNothing) {
  Rig rig;
  ArmLink link(rig.rec.get(), true);
  link.Send(EncodeMotorEnable({kAllMotors, true}));
  EXPECT_FALSE(link.Enable(milliseconds(200)));
  EXPECT_TRUE(rig.rec->sent().empty());
}

TEST(PiperArmLink, DropsWhatTheSdkFilterDrops) {
  ArmState arm;
  const auto now = Clock::now();
  ApplyFeedback(EncodeJointFeedback({0.1, 0.2, -0.3, 0.4, -0.5, 0.6})[0], now, &arm);
  EXPECT_NEAR(arm.q[0], 0.1, 1e-5);                                   // 0.001 deg counts.
  CanFrame wild = EncodeJointPair(kIdJointFeedback12, 0, 60.0, 0.0);  // 3438 deg: beyond 3000 deg.
  ApplyFeedback(wild, now, &arm);
  EXPECT_NEAR(arm.q[0], 0.1, 1e-5);  // 0.001 deg counts.
  EXPECT_EQ(arm.abnormal_frames, 1);
  GripperFeedback g;
  g.stroke_m = 0.2;  // 200 mm.
  ApplyFeedback(EncodeGripperFeedback(g), now, &arm);
  EXPECT_FALSE(arm.have_gripper);
  EXPECT_EQ(arm.abnormal_frames, 2);
}

}  // namespace
}  // namespace stwam::piper
