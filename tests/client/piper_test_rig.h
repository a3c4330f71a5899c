// The simulated-arm rig of the Piper controller tests: the arm on an in-process bus, a recording
// client end, synthetic cameras and a scripted chunk source (no server).
#pragma once

#include <gtest/gtest.h>

#include <chrono>
#include <functional>
#include <future>
#include <map>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include "client/piper/cameras.h"
#include "client/piper/can_bus.h"
#include "client/piper/piper_controller.h"
#include "client/piper/sim_piper.h"

namespace stwam::piper::testing {

using std::chrono::milliseconds;

inline v1::PolicyInfo TestInfo() {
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
  absl::Status PushFrames(const std::vector<v1::Observation>& frames) override {
    for (const auto& f : frames) Record(f);
    return absl::OkStatus();
  }
  // The state of every observation (queries and history), by step.
  std::map<int64_t, std::vector<float>> states() const {
    std::lock_guard<std::mutex> lock(mu_);
    return states_;
  }
  std::future<absl::StatusOr<v1::ActionChunk>> ActAsync(const v1::Observation& obs,
                                                        const v1::RealTimeChunking*) override {
    const int64_t step = obs.step();
    EXPECT_EQ(obs.state_size(), 8);
    Record(obs);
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

 private:
  void Record(const v1::Observation& obs) {
    std::lock_guard<std::mutex> lock(mu_);
    states_[obs.step()] = std::vector<float>(obs.state().begin(), obs.state().end());
  }
  mutable std::mutex mu_;
  std::map<int64_t, std::vector<float>> states_;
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

inline ControllerOptions Fast() {
  ControllerOptions o;
  o.watchdog_hold = milliseconds(1500);
  o.watchdog_disable = milliseconds(4000);
  o.max_joint_velocity = 2.0;
  o.limit_margin = 0.05;
  return o;
}

// Every sent joint-target triple, decoded.
inline std::vector<Joints> SentJointTargets(const std::vector<RecordingBus::Sent>& sent) {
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

// Every sent end-pose target triple (0x152..0x154), decoded.
inline std::vector<EndPose> SentPoseTargets(const std::vector<RecordingBus::Sent>& sent) {
  std::vector<EndPose> out;
  EndPose p;
  for (const auto& s : sent) {
    if (s.frame.id < kIdEndPoseXY || s.frame.id > kIdEndPoseXY + 2) continue;
    EXPECT_TRUE(DecodeEndPoseFrame(kIdEndPoseXY, s.frame, &p).ok());
    if (s.frame.id == kIdEndPoseXY + 2) out.push_back(p);
  }
  return out;
}

inline bool IsMotionFrame(const CanFrame& f) {
  return f.id == kIdMotionControl || (f.id >= kIdEndPoseXY && f.id <= kIdJointTarget12 + 2) ||
         f.id == kIdGripperCommand || (f.id == kIdMotorEnable && f.data[1] == 0x02);
}

// No frame but the settings queries (firmware, collision protection, motor limits).
inline bool OnlyQueries(const std::vector<RecordingBus::Sent>& sent) {
  for (const auto& s : sent) {
    if (s.frame.id != kIdFirmware && s.frame.id != kIdParamEnquiry && s.frame.id != kIdMotorLimitQuery) return false;
  }
  return true;
}

inline int CountResets(const std::vector<RecordingBus::Sent>& sent) {
  int n = 0;
  for (const auto& s : sent) n += s.frame.id == kIdEmergencyStop && s.frame.data[0] == 0x02;
  return n;
}

// The run ended with disable frames, and no motion frame after the first one; no reset was sent.
inline void ExpectDisabledAtEnd(const std::vector<RecordingBus::Sent>& sent, const RunResult& r, const SimPiper& sim) {
  EXPECT_TRUE(r.motors_disabled);
  EXPECT_EQ(CountResets(sent), 0) << "0x150 0x02 (reset: the arm falls) in a normal run";
  EXPECT_EQ(sim.snapshot().resets, 0);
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

}  // namespace stwam::piper::testing
