#include "client/piper/safety_monitor.h"

#include "absl/strings/str_cat.h"

namespace stwam::piper {
namespace {
double Seconds(std::chrono::steady_clock::duration d) { return std::chrono::duration<double>(d).count(); }
}  // namespace

const char* StopReasonName(StopReason r) {
  switch (r) {
    case StopReason::kCompleted:
      return "completed";
    case StopReason::kOperatorStop:
      return "operator stop";
    case StopReason::kEmergencyStop:
      return "emergency stop";
    case StopReason::kWatchdog:
      return "watchdog";
    case StopReason::kArmFault:
      return "arm fault";
    case StopReason::kPolicyError:
      return "policy error";
    case StopReason::kBusError:
      return "bus error";
    case StopReason::kNotConfirmed:
      return "not confirmed";
  }
  return "?";
}

std::optional<std::string> ArmFault(const ArmState& arm) {
  if (!IsFault(arm.status) && arm.MotorErrors() == 0 && arm.GripperErrors() == 0) return std::nullopt;
  return absl::StrCat(DescribeArmStatus(arm.status), ", motor error bits 0x", absl::Hex(arm.MotorErrors()),
                      ", gripper error bits 0x", absl::Hex(arm.GripperErrors()));
}

SafetyMonitor::SafetyMonitor(const SafetyOptions& options, Clock::time_point start)
    : options_(options), last_target_(start) {}

std::optional<Stop> SafetyMonitor::CheckArm(const ArmState& arm, Clock::time_point now) const {
  if (now - arm.last_joint_feedback > options_.feedback_timeout) {
    return Stop{StopReason::kBusError,
                absl::StrCat("no joint feedback for ", Seconds(now - arm.last_joint_feedback), " s")};
  }
  if (options_.check_pose_feedback && now - arm.last_pose_feedback > options_.feedback_timeout) {
    return Stop{StopReason::kBusError,
                absl::StrCat("no end-pose feedback for ", Seconds(now - arm.last_pose_feedback), " s")};
  }
  if (auto fault = ArmFault(arm)) return Stop{StopReason::kArmFault, *fault};
  return std::nullopt;
}

bool SafetyMonitor::OnTarget(Clock::time_point now) {
  const bool was_holding = holding_;
  last_target_ = now;
  have_target_ = true;
  holding_ = false;
  return was_holding;
}

SafetyMonitor::Verdict SafetyMonitor::Hold() {
  Verdict v;
  v.start_hold = !holding_;
  holding_ = ever_held_ = true;
  return v;
}

SafetyMonitor::Verdict SafetyMonitor::CheckTargets(Clock::time_point now, bool policy_done,
                                                   const absl::Status& policy_status, bool pending, int64_t steps) {
  const auto since = now - last_target_;
  if (policy_done && !pending) {
    if (policy_status.ok()) return {Stop{StopReason::kCompleted, absl::StrCat(steps, " control steps")}, false};
    if (!have_target_ || since > options_.watchdog_disable) {
      return {Stop{StopReason::kPolicyError,
                   absl::StrCat(policy_status.ToString(),
                                have_target_ ? absl::StrCat(" (held ", Seconds(since), " s)") : std::string())},
              false};
    }
    return Hold();
  }
  if (!have_target_) {
    if (since > options_.first_chunk_timeout) {
      return {Stop{StopReason::kWatchdog,
                   absl::StrCat("no first action within ", options_.first_chunk_timeout.count(), " ms")},
              false};
    }
    return {};
  }
  if (since > options_.watchdog_disable) {
    return {Stop{StopReason::kWatchdog,
                 absl::StrCat("no new target for ", Seconds(since), " s (hold after ", options_.watchdog_hold.count(),
                              " ms, disable after ", options_.watchdog_disable.count(), " ms)")},
            false};
  }
  if (since > options_.watchdog_hold) return Hold();
  return {};
}

}  // namespace stwam::piper
