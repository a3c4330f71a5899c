// The stwam-piper control loop against the simulated arm on the in-process bus, with a scripted
// chunk source (no server): tracking, clamps, watchdog, faults, e-stop, dry run, confirmation.
#include "client/piper/piper_controller.h"

#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <future>
#include <opencv2/videoio.hpp>
#include <random>
#include <thread>

#include "client/piper/cameras.h"
#include "client/piper/can_bus.h"
#include "client/piper/sim_piper.h"
#include "server/server_process.h"

namespace stwam::piper {
namespace {

using std::chrono::milliseconds;

v1::PolicyInfo TestInfo() {
  v1::PolicyInfo info;
  info.set_action_dim(7);
  info.set_state_dim(8);
  info.set_action_horizon(16);
  info.set_replan_steps(4);
  info.set_control_hz(20);
  auto* a = info.add_cameras();
  a->set_name("front");
  a->set_width(32);
  a->set_height(32);
  auto* b = info.add_cameras();
  b->set_name("wrist");
  b->set_width(24);
  b->set_height(16);
  info.add_encodings(v1::RAW_RGB8);
  return info;
}

// Chunks from a function of the step; optionally every query from `stall_from` on takes
// `stall` and then fails (a server that stopped answering).
class ScriptedSource : public client::ChunkSource {
 public:
  std::function<std::vector<float>(int64_t)> action = [](int64_t) { return std::vector<float>(7, 0.f); };
  int64_t stall_from = -1;
  milliseconds stall{0};
  absl::Status PushFrames(const std::vector<v1::Observation>&) override { return absl::OkStatus(); }
  std::future<absl::StatusOr<v1::ActionChunk>> ActAsync(const v1::Observation& obs) override {
    const int64_t step = obs.step();
    EXPECT_EQ(obs.state_size(), 8);
    return std::async(std::launch::async, [this, step]() -> absl::StatusOr<v1::ActionChunk> {
      if (stall_from >= 0 && step >= stall_from) {
        std::this_thread::sleep_for(stall);
        return absl::UnavailableError("server gone");
      }
      v1::ActionChunk c;
      c.set_step(step);
      c.set_horizon(16);
      c.set_action_dim(7);
      for (int k = 0; k < 16; ++k)
        for (float v : action(step + k)) c.add_actions(v);
      return c;
    });
  }
};

struct Rig {
  Rig(const SimPiperOptions& so = DefaultSim()) {
    auto pair = MakeInProcessBus();
    client_end = std::move(pair.first);
    arm_end = std::move(pair.second);
    rec = std::make_unique<RecordingBus>(client_end.get());
    sim = std::make_unique<SimPiper>(arm_end.get(), so);
    for (int i = 0; i < 2; ++i) cams.push_back(*OpenCamera(i == 0 ? "synthetic:40x30" : "synthetic"));
  }
  static SimPiperOptions DefaultSim() {
    SimPiperOptions so;
    so.initial = {0.0, 0.5, -0.5, 0.0, 0.2, 0.0};
    so.tau_s = 0.03;
    return so;
  }
  std::vector<Camera*> cameras() { return {cams[0].get(), cams[1].get()}; }
  std::unique_ptr<CanBus> client_end, arm_end;
  std::unique_ptr<RecordingBus> rec;
  std::unique_ptr<SimPiper> sim;
  std::vector<std::unique_ptr<Camera>> cams;
};

ControllerOptions Fast() {
  ControllerOptions o;
  o.watchdog_hold = milliseconds(1500);
  o.watchdog_disable = milliseconds(4000);
  o.max_joint_velocity = 2.0;
  o.limit_margin = 0.05;
  return o;
}

// Every sent joint-target triple, decoded.
std::vector<Joints> SentJointTargets(const std::vector<RecordingBus::Sent>& sent) {
  std::vector<Joints> out;
  Joints q{};
  for (const auto& s : sent) {
    if (s.frame.id < kIdJointTarget12 || s.frame.id > kIdJointTarget12 + 2) continue;
    auto p = DecodeJointPair(kIdJointTarget12, s.frame);
    EXPECT_TRUE(p.ok());
    q[2 * p->pair] = p->first;
    q[2 * p->pair + 1] = p->second;
    if (p->pair == 2) out.push_back(q);
  }
  return out;
}

bool IsMotionFrame(const CanFrame& f) {
  return f.id == kIdMotionControl || (f.id >= kIdJointTarget12 && f.id <= kIdJointTarget12 + 2) ||
         f.id == kIdGripperCommand || (f.id == kIdMotorEnable && f.data[1] == 0x02);
}

// The run ended with disable frames, and no motion frame after the first one.
void ExpectDisabledAtEnd(const std::vector<RecordingBus::Sent>& sent, const RunResult& r, const SimPiper& sim) {
  EXPECT_TRUE(r.motors_disabled);
  size_t first_disable = sent.size();
  for (size_t i = 0; i < sent.size(); ++i) {
    if (sent[i].frame.id == kIdMotorEnable && sent[i].frame.data[1] == 0x01) {
      first_disable = i;
      break;
    }
  }
  ASSERT_LT(first_disable, sent.size()) << "no disable frame sent";
  for (size_t i = first_disable; i < sent.size(); ++i) {
    EXPECT_FALSE(IsMotionFrame(sent[i].frame)) << "motion after disable: " << FrameToString(sent[i].frame);
  }
  const auto snap = sim.snapshot();
  for (int m = 0; m < 6; ++m) EXPECT_FALSE(snap.enabled[m]) << "motor " << m + 1;
}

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
    EXPECT_TRUE(rig.rec->sent().empty());
  }
  {  // A fault before start: refused, nothing enabled.
    Rig rig;
    rig.sim->InjectArmFault(kArmEmergencyStop);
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
