#include "client/piper/sim_piper.h"

#include <algorithm>
#include <cmath>
#include <vector>

namespace stwam::piper {
namespace {

constexpr double kPi = 3.14159265358979323846;
double Wrap(double a) { return std::remainder(a, 2 * kPi); }

}  // namespace

SimPiper::SimPiper(CanBus* bus, const SimPiperOptions& options) : bus_(bus), options_(options) {
  s_.q = s_.target = options.initial;
  s_.gripper_m = s_.gripper_target_m = options.initial_gripper_m;
  s_.pose = s_.pose_target = options.initial_pose;
  s_.status.ctrl_mode = 0x00;  // Standby until a motion-control frame arrives.
  thread_ = std::thread([this] { Loop(); });
}

SimPiper::~SimPiper() {
  stop_ = true;
  thread_.join();
}

SimPiper::Snapshot SimPiper::snapshot() const {
  std::lock_guard<std::mutex> lock(mu_);
  return s_;
}

void SimPiper::InjectArmFault(uint8_t arm_status) {
  std::lock_guard<std::mutex> lock(mu_);
  s_.status.arm_status = arm_status;
}

void SimPiper::InjectMotorError(int motor, uint8_t bits) {
  std::lock_guard<std::mutex> lock(mu_);
  if (motor >= 1 && motor <= 6) motor_error_[motor - 1] = bits & kMotorErrorBits;
}

void SimPiper::InjectGripperError(uint8_t bits) {
  std::lock_guard<std::mutex> lock(mu_);
  s_.gripper_error = bits & kGripperFaultBits;
}

void SimPiper::HandleEnable(const MotorEnable& m) {
  (m.enable ? s_.enable_frames : s_.disable_frames)++;
  const bool all = m.motor == 0xFF || (m.motor == kAllMotors && options_.motor7_is_all);
  for (int i = 0; i < 7; ++i) {
    if (all || m.motor == i + 1) s_.enabled[i] = m.enable;
  }
  (void)bus_->Send(EncodeInstructionResponse({0x71, 0x00}));
}

void SimPiper::HandleJointTargets(const JointPair& p) {
  const JointLimits limits;
  pending_[2 * p.pair] = p.first;
  pending_[2 * p.pair + 1] = p.second;
  pending_mask_ |= 1 << p.pair;
  if (pending_mask_ != 7) return;
  pending_mask_ = 0;
  bool ok = have_mode_ && mode_.ctrl_mode == kCtrlModeCan && mode_.move_mode == kMoveModeJ &&
            s_.status.arm_status != kArmEmergencyStop;
  for (int j = 0; j < 6 && ok; ++j) ok = s_.enabled[j];
  bool beyond = false;
  for (int j = 0; j < 6; ++j) {
    // Half a count of slack: the limits themselves must be reachable after rounding.
    if (pending_[j] < limits.lower[j] - 1e-5 || pending_[j] > limits.upper[j] + 1e-5) {
      beyond = true;
      s_.status.err_code |= static_cast<uint16_t>(1u << (j + 8));  // Byte 6: angle-limit flags.
    }
  }
  if (beyond && s_.status.arm_status == kArmNormal) s_.status.arm_status = kArmJointLimit;
  if (!ok || beyond) {
    s_.rejected_commands++;
    return;
  }
  s_.target = pending_;
  s_.joint_commands++;
}

void SimPiper::HandleEmergency(EmergencyAction e) {
  if (e == EmergencyAction::kStop) {
    s_.estop_frames++;
    s_.status.arm_status = kArmEmergencyStop;
    s_.target = s_.q;  // No more targets; the descent runs in Step.
    s_.pose_target = s_.pose;
  } else if (e == EmergencyAction::kReset) {
    // Power is cut: the joints fall from wherever they are.
    s_.resets++;
    double fall = 0;
    for (int j = 0; j < 6; ++j) fall = std::max(fall, std::abs(s_.q[j] - options_.rest[j]));
    s_.max_fall_rad = std::max(s_.max_fall_rad, fall);
    s_.q = s_.target = options_.rest;
    std::fill(std::begin(s_.enabled), std::end(s_.enabled), false);
    s_.status = ArmStatus();
    std::fill(std::begin(motor_error_), std::end(motor_error_), uint8_t{0});
    s_.gripper_error = 0;
    have_mode_ = false;
    pending_mask_ = pending_pose_mask_ = 0;
  }
}

// The 0x47x settings and 0x4AF; false for other ids.
bool SimPiper::HandleSetting(const CanFrame& f) {
  switch (f.id) {
    case kIdJointConfig: {
      auto c = DecodeJointConfig(f);
      if (!c.ok()) break;
      if (c->clear_error) {
        s_.clear_errors++;
        for (int j = 1; j <= 6; ++j) {
          if (c->motor != 7 && c->motor != j) continue;
          s_.status.err_code &= static_cast<uint16_t>(~((1u << (j + 7)) | (1u << (j - 1))));
          motor_error_[j - 1] = 0;
        }
      }
      (void)bus_->Send(EncodeInstructionResponse({0x75, 0x00}));
      return true;
    }
    case kIdMotorLimitQuery: {
      auto q = DecodeMotorLimitQuery(f);
      if (!q.ok()) break;
      if (q->content == 0x01 && q->motor <= 6) {
        const JointLimits limits;
        MotorLimits m;
        m.motor = q->motor;
        // The arm reports 0.1 deg counts, inside the SDK limits.
        m.max_angle_rad = std::floor(limits.upper[q->motor - 1] * 1800 / kPi) * kPi / 1800;
        m.min_angle_rad = std::ceil(limits.lower[q->motor - 1] * 1800 / kPi) * kPi / 1800;
        m.max_speed_rad_s = 3.0;
        (void)bus_->Send(EncodeMotorLimits(m));
      }
      return true;
    }
    case kIdParamEnquiry: {
      auto p = DecodeParamEnquiry(f);
      if (!p.ok()) break;
      if (p->enquiry == 0x02)
        (void)bus_->Send(EncodeCrashProtection(kIdCrashProtectionFeedback, options_.crash_protection));
      return true;
    }
    case kIdFirmware: {
      std::string text = std::string("\x00\x01", 2) +
                         options_.firmware;  // Other bytes first: readers must search for "S-V" as the SDK does.
      text.resize((text.size() + 7) / 8 * 8, '\0');
      for (size_t at = 0; at < text.size(); at += 8) {
        CanFrame r;
        r.id = kIdFirmware;
        std::copy(text.begin() + at, text.begin() + at + 8, r.data.begin());
        (void)bus_->Send(r);
      }
      return true;
    }
    default:
      return false;
  }
  s_.malformed_frames++;
  return true;
}

void SimPiper::Handle(const CanFrame& f) {
  const JointLimits limits;
  if (HandleSetting(f)) return;
  switch (f.id) {
    case kIdMotorEnable: {
      auto m = DecodeMotorEnable(f);
      if (!m.ok()) break;
      HandleEnable(*m);
      return;
    }
    case kIdMotionControl: {
      auto m = DecodeMotionControl(f);
      if (!m.ok()) break;
      mode_ = *m;
      have_mode_ = true;
      s_.status.ctrl_mode = m->ctrl_mode;
      s_.status.mode_feedback = m->move_mode;
      return;
    }
    case kIdJointTarget12:
    case kIdJointTarget12 + 1:
    case kIdJointTarget12 + 2: {
      auto p = DecodeJointPair(kIdJointTarget12, f);
      if (!p.ok()) break;
      HandleJointTargets(*p);
      return;
    }
    case kIdEndPoseXY:
    case kIdEndPoseXY + 1:
    case kIdEndPoseXY + 2: {
      if (!DecodeEndPoseFrame(kIdEndPoseXY, f, &pending_pose_).ok()) break;
      pending_pose_mask_ |= 1 << (f.id - kIdEndPoseXY);
      if (pending_pose_mask_ != 7) return;
      pending_pose_mask_ = 0;
      bool ok = have_mode_ && mode_.ctrl_mode == kCtrlModeCan && mode_.move_mode == kMoveModeP &&
                s_.status.arm_status != kArmEmergencyStop;
      for (int j = 0; j < 6 && ok; ++j) ok = s_.enabled[j];
      const EndPose& p = pending_pose_;
      const bool unreachable = std::sqrt(p.x * p.x + p.y * p.y + p.z * p.z) > options_.reach_m;
      if (unreachable && s_.status.arm_status == kArmNormal) s_.status.arm_status = 0x02;  // No IK solution.
      if (!ok || unreachable) {
        s_.rejected_commands++;
        return;
      }
      s_.pose_target = p;
      s_.pose_commands++;
      return;
    }
    case kIdGripperCommand: {
      auto g = DecodeGripperCommand(f);
      if (!g.ok()) break;
      s_.enabled[6] = (g->code & 0x01) != 0;
      if (s_.enabled[6] && s_.status.arm_status != kArmEmergencyStop) {
        s_.gripper_target_m = std::min(std::max(g->stroke_m, 0.0), limits.gripper_max_m);
      }
      return;
    }
    case kIdEmergencyStop: {
      auto e = DecodeEmergency(f);
      if (!e.ok()) break;
      HandleEmergency(*e);
      return;
    }
    default:
      return;  // Not a frame the arm listens to (feedback of another node, etc.).
  }
  s_.malformed_frames++;
}

void SimPiper::Publish() {
  std::vector<CanFrame> out;
  out.push_back(EncodeArmStatus(s_.status));
  for (const auto& f : EncodeEndPose(kIdEndPoseFeedbackXY, s_.pose)) out.push_back(f);
  for (const auto& f : EncodeJointFeedback(s_.q)) out.push_back(f);
  GripperFeedback g;
  g.stroke_m = s_.gripper_m;
  g.status = static_cast<uint8_t>((s_.enabled[6] ? kGripperEnabledBit : 0) | s_.gripper_error);
  out.push_back(EncodeGripperFeedback(g));
  for (int m = 1; m <= 6; ++m) {
    MotorHighSpeed h;
    h.motor = m;
    h.speed_rad_s = (s_.target[m - 1] - s_.q[m - 1]) / options_.tau_s;
    h.speed_rad_s = std::max(-30.0, std::min(30.0, h.speed_rad_s));
    h.position_raw = static_cast<int32_t>(std::lround(s_.q[m - 1] * 1000));
    out.push_back(EncodeMotorHighSpeed(h));
    MotorLowSpeed l;
    l.motor = m;
    l.voltage_dv = 240;
    l.driver_temp_c = 35;
    l.motor_temp_c = 30;
    l.status = static_cast<uint8_t>((s_.enabled[m - 1] ? kMotorEnabledBit : 0) | motor_error_[m - 1]);
    out.push_back(EncodeMotorLowSpeed(l));
  }
  for (const auto& f : out) (void)bus_->Send(f);
}

void SimPiper::Step(double dt) {
  const double a = 1.0 - std::exp(-dt / options_.tau_s);
  if (s_.status.arm_status == kArmEmergencyStop) {
    // The e-stop's damped descent, powered or not.
    const double step = options_.descent_rad_s * dt;
    for (int j = 0; j < 6; ++j) {
      const double d = options_.rest[j] - s_.q[j];
      s_.q[j] += std::clamp(d, -step, step);
    }
    s_.target = s_.q;
  }
  for (int j = 0; j < 6; ++j) {
    if (s_.enabled[j]) s_.q[j] += (s_.target[j] - s_.q[j]) * a;
  }
  if (s_.enabled[6]) s_.gripper_m += (s_.gripper_target_m - s_.gripper_m) * a;
  bool all_enabled = true;
  for (int j = 0; j < 6; ++j) all_enabled &= s_.enabled[j];
  EndPose& p = s_.pose;
  const EndPose& t = s_.pose_target;
  if (all_enabled) {
    p.x += (t.x - p.x) * a;
    p.y += (t.y - p.y) * a;
    p.z += (t.z - p.z) * a;
    p.rx = Wrap(p.rx + Wrap(t.rx - p.rx) * a);  // The short way round.
    p.ry = Wrap(p.ry + Wrap(t.ry - p.ry) * a);
    p.rz = Wrap(p.rz + Wrap(t.rz - p.rz) * a);
  }
  double moving = 0;
  for (int j = 0; j < 6; ++j) moving = std::max(moving, std::abs(s_.target[j] - s_.q[j]));
  moving = std::max({moving, std::abs(t.x - p.x), std::abs(t.y - p.y), std::abs(t.z - p.z)});
  s_.status.motion_status = moving > 1e-4 ? 0x01 : 0x00;
}

void SimPiper::Loop() {
  using Clock = std::chrono::steady_clock;
  const auto period =
      std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(1.0 / options_.rate_hz));
  auto next = Clock::now();
  auto last = next;
  while (!stop_) {
    // Handle every frame that arrives before the next tick.
    for (;;) {
      const auto now = Clock::now();
      if (now >= next) break;
      auto f = bus_->Receive(std::chrono::duration_cast<std::chrono::microseconds>(next - now));
      if (!f.ok() || !f->has_value()) continue;
      std::lock_guard<std::mutex> lock(mu_);
      Handle(**f);
    }
    const auto now = Clock::now();
    const double dt = std::chrono::duration<double>(now - last).count();
    last = now;
    next += period;
    if (next < now) next = now + period;  // Starved by a loaded machine: do not burst.
    std::lock_guard<std::mutex> lock(mu_);
    Step(dt);
    Publish();
  }
}

}  // namespace stwam::piper
