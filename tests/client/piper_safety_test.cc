// The controller's SDK-conformance safety paths against the simulated arm: the fall-safe recovery
// from an emergency stop (--clear_estop), status values the SDK does not know, gripper faults,
// and both readings of 0x471 motor 7.
#include <gtest/gtest.h>

#include <thread>

#include "client/piper/piper_controller.h"
#include "client/piper/sim_piper.h"
#include "client/piper_test_rig.h"

namespace stwam::piper {
namespace {

using namespace stwam::piper::testing;  // NOLINT: the rig's helpers.

// Sets the fault and lets the arm report it before a controller reads the first feedback.
void StartInEstop(Rig* rig) {
  rig->sim->InjectArmFault(kArmEmergencyStop);
  std::this_thread::sleep_for(milliseconds(50));
}

// The reset frames sent, with their index in `sent`.
std::vector<size_t> ResetIndices(const std::vector<RecordingBus::Sent>& sent) {
  std::vector<size_t> out;
  for (size_t i = 0; i < sent.size(); ++i) {
    if (sent[i].frame.id == kIdEmergencyStop && sent[i].frame.data[0] == 0x02) out.push_back(i);
  }
  return out;
}

TEST(PiperSafety, SimulatedArmFallsWhenResetWhileHeldUp) {
  // The fall the client must avoid: a reset while the arm is up drops it (the sequence a test of
  // the recovery has to rule out), a reset at rest does not.
  Rig rig;
  ASSERT_TRUE(rig.rec->Send(EncodeMotorEnable({kAllMotors, true})).ok());
  std::this_thread::sleep_for(milliseconds(100));
  ASSERT_TRUE(rig.rec->Send(EncodeEmergency(EmergencyAction::kReset)).ok());
  std::this_thread::sleep_for(milliseconds(100));
  auto snap = rig.sim->snapshot();
  EXPECT_EQ(snap.resets, 1);
  EXPECT_NEAR(snap.max_fall_rad, 0.5, 1e-3);  // J2 from 0.5 rad and J3 from -0.5 rad to rest.
  for (int m = 0; m < 7; ++m) EXPECT_FALSE(snap.enabled[m]) << "motor " << m + 1;
  for (int j = 0; j < 6; ++j) EXPECT_EQ(snap.q[j], 0.0);
  EXPECT_EQ(snap.status.arm_status, kArmNormal);
}

TEST(PiperSafety, EstopRecoveryWaitsForRestThenResetsOnceAfterConfirmation) {
  Rig rig;
  StartInEstop(&rig);  // Raised: the descent takes about 1 s.
  ScriptedSource src;
  ControllerOptions o = Fast();
  o.clear_estop = true;
  o.max_steps = 5;
  int asked = 0;
  size_t sent_before_confirm = 0;
  o.confirm_reset = [&](const ArmState& arm) {
    ++asked;
    sent_before_confirm = rig.rec->sent().size();
    EXPECT_EQ(arm.status.arm_status, kArmEmergencyStop);
    for (int j = 0; j < 6; ++j) EXPECT_NEAR(arm.q[j], 0.0, 0.01) << "not at rest: joint " << j + 1;
    return true;
  };
  int confirmed_after_reset = 0;
  o.confirm = [&](const ArmState& arm) {
    confirmed_after_reset += arm.status.arm_status == kArmNormal && arm.AllMotorsDisabled();
    return true;
  };
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
  const RunResult r = c.Run();
  EXPECT_EQ(r.reason, StopReason::kCompleted) << r.message;
  EXPECT_EQ(asked, 1);
  EXPECT_EQ(confirmed_after_reset, 1);  // The usual confirmation follows the reset.
  EXPECT_EQ(r.resets_sent, 1);
  const auto sent = rig.rec->sent();
  EXPECT_EQ(sent_before_confirm, 0u) << "frames sent before the reset was confirmed";
  const auto resets = ResetIndices(sent);
  ASSERT_EQ(resets.size(), 1u);
  EXPECT_EQ(resets[0], 0u);  // The reset is the first frame, then the usual startup.
  const auto snap = rig.sim->snapshot();
  EXPECT_EQ(snap.resets, 1);
  EXPECT_LT(snap.max_fall_rad, 0.01) << "the arm fell from above its rest pose";
  // Re-enabled twice (the SDK's sequence), then the run, then disabled.
  int enables = 0;
  for (size_t i = resets[0]; i < sent.size(); ++i) {
    enables += sent[i].frame.id == kIdMotorEnable && sent[i].frame.data[1] == 0x02 && sent[i].frame.data[0] == 7;
  }
  EXPECT_GE(enables, 2);
  EXPECT_EQ(r.steps, 5);
  EXPECT_TRUE(r.motors_disabled);
}

TEST(PiperSafety, EstopRecoveryDeclinedOrNotAskedSendsNoReset) {
  for (int variant = 0; variant < 3; ++variant) {
    Rig rig;
    StartInEstop(&rig);
    ScriptedSource src;
    ControllerOptions o = Fast();
    o.clear_estop = variant != 2;  // 0: declined, 1: no confirm_reset callback, 2: no --clear_estop.
    if (variant == 0) o.confirm_reset = [](const ArmState&) { return false; };
    PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
    const RunResult r = c.Run();
    EXPECT_EQ(r.reason, variant == 2 ? StopReason::kArmFault : StopReason::kNotConfirmed) << r.message;
    EXPECT_TRUE(rig.rec->sent().empty()) << "variant " << variant;
    EXPECT_EQ(rig.sim->snapshot().resets, 0);
    EXPECT_EQ(r.resets_sent, 0);
  }
}

TEST(PiperSafety, EstopRecoveryRefusesAnArmStillMoving) {
  SimPiperOptions so = Rig::DefaultSim();
  so.descent_rad_s = 0.05;  // 10 s to rest from 0.5 rad.
  Rig rig(so);
  StartInEstop(&rig);
  ScriptedSource src;
  ControllerOptions o = Fast();
  o.clear_estop = true;
  o.estop_settle_timeout = milliseconds(800);
  bool asked = false;
  o.confirm_reset = [&](const ArmState&) { return asked = true; };
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
  const RunResult r = c.Run();
  EXPECT_EQ(r.reason, StopReason::kArmFault);
  EXPECT_NE(r.message.find("did not come to rest"), std::string::npos) << r.message;
  EXPECT_FALSE(asked);
  EXPECT_EQ(rig.sim->snapshot().resets, 0);
}

TEST(PiperSafety, UnknownArmStatusStopsTheRun) {
  {  // Mid-run.
    Rig rig;
    ScriptedSource src;
    std::thread inject([&] {
      std::this_thread::sleep_for(milliseconds(600));
      rig.sim->InjectArmFault(0x20);  // Not a value the SDK knows.
    });
    PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, Fast());
    const RunResult r = c.Run();
    inject.join();
    EXPECT_EQ(r.reason, StopReason::kArmFault) << r.message;
    EXPECT_NE(r.message.find("arm_status 0x20 (unknown)"), std::string::npos) << r.message;
    EXPECT_EQ(r.final_state.status.arm_status, 0x20);  // Kept, not dropped as malformed.
    EXPECT_GT(r.steps, 0);
    ExpectDisabledAtEnd(rig.rec->sent(), r, *rig.sim);
  }
  {  // Before start: refused, nothing sent.
    Rig rig;
    rig.sim->InjectArmFault(0xFE);
    std::this_thread::sleep_for(milliseconds(50));
    ScriptedSource src;
    PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, Fast());
    const RunResult r = c.Run();
    EXPECT_EQ(r.reason, StopReason::kArmFault);
    EXPECT_NE(r.message.find("0xFE (unknown)"), std::string::npos) << r.message;
    EXPECT_TRUE(rig.rec->sent().empty());
  }
}

TEST(PiperSafety, GripperFaultStopsTheRun) {
  Rig rig;
  ScriptedSource src;
  std::thread inject([&] {
    std::this_thread::sleep_for(milliseconds(600));
    rig.sim->InjectGripperError(0x04);  // Over-current.
  });
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, Fast());
  const RunResult r = c.Run();
  inject.join();
  EXPECT_EQ(r.reason, StopReason::kArmFault) << r.message;
  EXPECT_NE(r.message.find("gripper error bits 0x4"), std::string::npos) << r.message;
  EXPECT_GT(r.steps, 0);
  ExpectDisabledAtEnd(rig.rec->sent(), r, *rig.sim);
}

TEST(PiperSafety, EnablesAndDisablesUnderBothReadingsOfMotor7) {
  for (bool motor7_is_all : {true, false}) {
    SimPiperOptions so = Rig::DefaultSim();
    so.motor7_is_all = motor7_is_all;
    Rig rig(so);
    ScriptedSource src;
    ControllerOptions o = Fast();
    o.max_steps = 5;
    PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, o);
    const RunResult r = c.Run();
    EXPECT_EQ(r.reason, StopReason::kCompleted) << r.message << " motor7_is_all=" << motor7_is_all;
    EXPECT_EQ(r.steps, 5);
    ExpectDisabledAtEnd(rig.rec->sent(), r, *rig.sim);
  }
}

TEST(PiperSafety, EmergencyStopWaitsForTheDescentBeforeDisabling) {
  Rig rig;
  ScriptedSource src;
  src.action = [](int64_t) { return std::vector<float>{0.f, 0.5f, -0.5f, 0.f, 0.2f, 0.f, 0.f}; };  // Held up.
  PiperController c(rig.rec.get(), rig.cameras(), TestInfo(), &src, Fast());
  std::thread stopper([&] {
    std::this_thread::sleep_for(milliseconds(500));
    c.RequestEmergencyStop();
  });
  const RunResult r = c.Run();
  stopper.join();
  EXPECT_EQ(r.reason, StopReason::kEmergencyStop);
  const auto sent = rig.rec->sent();
  size_t estop = sent.size(), disable = sent.size();
  for (size_t i = 0; i < sent.size(); ++i) {
    if (sent[i].frame.id == kIdEmergencyStop && estop == sent.size()) estop = i;
    if (sent[i].frame.id == kIdMotorEnable && sent[i].frame.data[1] == 0x01 && disable == sent.size()) disable = i;
  }
  ASSERT_LT(estop, sent.size());
  ASSERT_LT(disable, sent.size());
  // From 0.5 rad at 0.5 rad/s: about a second of descent, then at rest, then the disable.
  EXPECT_GT(sent[disable].time - sent[estop].time, milliseconds(700));
  for (int j = 0; j < 6; ++j) EXPECT_NEAR(rig.sim->snapshot().q[j], 0.0, 0.01);
  ExpectDisabledAtEnd(sent, r, *rig.sim);
}

}  // namespace
}  // namespace stwam::piper
