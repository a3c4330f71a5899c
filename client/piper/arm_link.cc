#include "client/piper/arm_link.h"

#include <algorithm>
#include <cmath>

namespace stwam::piper {
namespace {

using Clock = std::chrono::steady_clock;
constexpr auto kResend = std::chrono::milliseconds(20);

bool InRange(uint32_t id, uint32_t base, uint32_t count) { return id >= base && id < base + count; }

// Feedback frames the client reads; returns false for a frame that did not decode.
bool ApplyMotionFeedback(const CanFrame& f, Clock::time_point now, ArmState* arm) {
  if (InRange(f.id, kIdJointFeedback12, 3)) {
    auto p = DecodeJointPair(kIdJointFeedback12, f);
    if (!p.ok()) return false;
    arm->q[2 * p->pair] = p->first;
    arm->q[2 * p->pair + 1] = p->second;
    arm->joint_frames_mask |= 1 << p->pair;
    if (arm->joint_frames_mask == 7) arm->last_joint_feedback = now;
    return true;
  }
  if (InRange(f.id, kIdEndPoseFeedbackXY, 3)) {
    if (!DecodeEndPoseFrame(kIdEndPoseFeedbackXY, f, &arm->pose).ok()) return false;
    arm->pose_frames_mask |= 1 << (f.id - kIdEndPoseFeedbackXY);
    if (arm->pose_frames_mask == 7) arm->last_pose_feedback = now;
    return true;
  }
  auto g = DecodeGripperFeedback(f);
  if (!g.ok()) return false;
  arm->gripper_m = g->stroke_m;
  arm->gripper_status = g->status;
  arm->have_gripper = true;
  return true;
}

bool ApplyDriverFeedback(const CanFrame& f, ArmState* arm) {
  if (InRange(f.id, kIdMotorLowSpeed1, 6)) {
    auto m = DecodeMotorLowSpeed(f);
    if (!m.ok()) return false;
    arm->motor_status[m->motor - 1] = m->status;
    arm->motor_status_mask |= 1 << (m->motor - 1);
    return true;
  }
  auto h = DecodeMotorHighSpeed(f);
  if (!h.ok()) return false;
  arm->effort_nm[h->motor - 1] = h->effort_nm;
  return true;
}

bool ApplySettingsFeedback(const CanFrame& f, ArmState* arm) {
  switch (f.id) {
    case kIdFirmware:
      arm->firmware_bytes.append(reinterpret_cast<const char*>(f.data.data()), std::min<size_t>(f.len, 8));
      return true;
    case kIdCrashProtectionFeedback: {
      auto c = DecodeCrashProtection(kIdCrashProtectionFeedback, f);
      if (!c.ok()) return false;
      arm->crash_protection = *c;
      return true;
    }
    case kIdMotorLimitFeedback: {
      auto m = DecodeMotorLimits(f);
      if (!m.ok()) return false;
      arm->motor_limits[m->motor - 1] = *m;
      return true;
    }
    default: {
      auto r = DecodeInstructionResponse(f);
      if (!r.ok()) return false;
      arm->last_ack = *r;
      arm->acks++;
      return true;
    }
  }
}

}  // namespace

bool ArmState::AllMotorsEnabled() const {
  if (motor_status_mask != 0x3F) return false;
  return std::all_of(std::begin(motor_status), std::end(motor_status),
                     [](uint8_t s) { return (s & kMotorEnabledBit) != 0; });
}

bool ArmState::AllMotorsDisabled() const {
  if (motor_status_mask != 0x3F) return false;
  return std::none_of(std::begin(motor_status), std::end(motor_status),
                      [](uint8_t s) { return (s & kMotorEnabledBit) != 0; });
}

uint8_t ArmState::MotorErrors() const {
  uint8_t e = 0;
  for (uint8_t s : motor_status) e |= s & kMotorErrorBits;
  return e;
}

uint8_t ArmState::GripperErrors() const { return have_gripper ? gripper_status & kGripperFaultBits : 0; }

void ApplyFeedback(const CanFrame& f, Clock::time_point now, ArmState* arm) {
  bool ok = true;
  if (f.id == kIdArmStatus) {
    auto s = DecodeArmStatus(f);
    ok = s.ok();
    if (ok) {
      arm->status = *s;
      arm->have_status = true;
    }
  } else if (InRange(f.id, kIdEndPoseFeedbackXY, 7)) {  // 0x2A2..0x2A8: pose, joints, gripper.
    if (IsAbnormalFeedback(f)) {
      arm->abnormal_frames++;
      return;
    }
    ok = ApplyMotionFeedback(f, now, arm);
  } else if (InRange(f.id, kIdMotorLowSpeed1, 6) || InRange(f.id, kIdMotorHighSpeed1, 6)) {
    ok = ApplyDriverFeedback(f, arm);
  } else if (f.id == kIdFirmware || f.id == kIdCrashProtectionFeedback || f.id == kIdMotorLimitFeedback ||
             f.id == kIdInstructionResponse) {
    ok = ApplySettingsFeedback(f, arm);
  }
  if (!ok) arm->malformed_frames++;
}

ArmLink::ArmLink(CanBus* bus, bool dry_run) : bus_(bus), dry_run_(dry_run) {}

void ArmLink::Send(const CanFrame& f) {
  if (dry_run_) return;
  if (absl::Status st = bus_->Send(f); !st.ok() && bus_error_.empty()) bus_error_ = std::string(st.message());
}

void ArmLink::Drain(std::chrono::microseconds first_wait) {
  // Bounded, so a flooded bus cannot starve the caller's loop.
  for (int n = 0; n < 1000; ++n) {
    auto f = bus_->Receive(n == 0 ? first_wait : std::chrono::microseconds(0));
    if (!f.ok()) {
      if (bus_error_.empty()) bus_error_ = std::string(f.status().message());
      return;
    }
    if (!f->has_value()) return;
    ApplyFeedback(**f, Clock::now(), &arm_);
  }
}

bool ArmLink::WaitFor(std::chrono::milliseconds timeout, const std::function<bool(const ArmState&)>& done) {
  const auto deadline = Clock::now() + timeout;
  while (!done(arm_) && Clock::now() < deadline && bus_error_.empty()) Drain(std::chrono::milliseconds(5));
  return done(arm_);
}

bool ArmLink::Handshake(bool enable, std::chrono::milliseconds timeout) {
  const auto deadline = Clock::now() + timeout;
  auto reached = [&] { return enable ? arm_.AllMotorsEnabled() : arm_.AllMotorsDisabled(); };
  auto next_send = Clock::now();
  int rounds = 0;
  while (Clock::now() < deadline && bus_error_.empty() && (rounds < 2 || !reached())) {
    if (Clock::now() >= next_send) {
      Send(EncodeMotorEnable({kAllMotors, enable}));
      Send(EncodeMotorEnable({kAllMotorsAlt, enable}));
      ++rounds;
      next_send = Clock::now() + kResend;
    }
    Drain(std::chrono::milliseconds(5));
  }
  return reached();
}

bool ArmLink::Enable(std::chrono::milliseconds timeout) { return Handshake(true, timeout); }
bool ArmLink::Disable(std::chrono::milliseconds timeout) { return Handshake(false, timeout); }

bool ArmLink::WaitUntilAtRest(std::chrono::milliseconds timeout, std::chrono::milliseconds window, double tolerance) {
  const auto deadline = Clock::now() + timeout;
  Joints ref = arm_.q;
  auto since = Clock::now();
  while (Clock::now() < deadline && bus_error_.empty()) {
    Drain(std::chrono::milliseconds(5));
    const auto now = Clock::now();
    double moved = 0;
    for (int j = 0; j < kNumJoints; ++j) moved = std::max(moved, std::abs(arm_.q[j] - ref[j]));
    if (moved > tolerance) {
      ref = arm_.q;
      since = now;
    } else if (now - since >= window && now - arm_.last_joint_feedback < window) {
      return true;
    }
  }
  return false;
}

bool ArmLink::ClearJointErrors(uint8_t motor, std::chrono::milliseconds timeout) {
  const int64_t acks = arm_.acks;
  Send(EncodeJointConfig(piper::ClearJointErrors(motor)));
  return WaitFor(timeout, [&](const ArmState& a) { return a.acks > acks && a.last_ack->index == 0x75; });
}

bool ArmLink::QuerySettings(std::chrono::milliseconds timeout) {
  Send(EncodeFirmwareQuery());
  ParamEnquiry crash;
  crash.enquiry = 0x02;
  Send(EncodeParamEnquiry(crash));
  for (uint8_t m = 1; m <= kNumJoints; ++m) Send(EncodeMotorLimitQuery({m, 0x01}));
  return WaitFor(timeout, [](const ArmState& a) {
    bool all = a.Firmware().has_value() && a.crash_protection.has_value();
    for (const auto& l : a.motor_limits) all = all && l.has_value();
    return all;
  });
}

}  // namespace stwam::piper
