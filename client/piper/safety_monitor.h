// The servo loop's stop and hold decisions: the arm's health (stale feedback, faults) and the
// target watchdog (hold, then stop, when targets stop coming).
#pragma once

#include <chrono>
#include <optional>
#include <string>

#include "absl/status/status.h"
#include "client/piper/arm_link.h"

namespace stwam::piper {

enum class StopReason {
  kCompleted,      // max_steps reached.
  kOperatorStop,   // RequestStop().
  kEmergencyStop,  // RequestEmergencyStop().
  kWatchdog,
  kArmFault,
  kPolicyError,  // The server or an observation failed (after holding, see SafetyMonitor).
  kBusError,     // No/stale feedback, a send failed, or a handshake timed out.
  kNotConfirmed,
};
const char* StopReasonName(StopReason r);

struct Stop {
  StopReason reason = StopReason::kCompleted;
  std::string message;
};

struct SafetyOptions {
  std::chrono::milliseconds feedback_timeout{500};
  bool check_pose_feedback = false;  // eef_delta: the end pose must be fresh too.
  std::chrono::milliseconds watchdog_hold{250};
  std::chrono::milliseconds watchdog_disable{1000};
  std::chrono::milliseconds first_chunk_timeout{60000};
};

// Why the arm cannot run now: a fault in the status frame (IsFault: unknown status values
// included), a driver error bit of any motor, or a gripper fault bit; nullopt when healthy.
std::optional<std::string> ArmFault(const ArmState& arm);

// Not thread-safe: the servo loop owns it.
class SafetyMonitor {
 public:
  using Clock = std::chrono::steady_clock;
  SafetyMonitor(const SafetyOptions& options, Clock::time_point start);

  // A reason to stop from the arm's side: joint (and, if checked, pose) feedback older than
  // feedback_timeout (kBusError) or ArmFault (kArmFault).
  std::optional<Stop> CheckArm(const ArmState& arm, Clock::time_point now) const;

  // A new target arrived at `now`: the hold ends. Returns true when it ended a hold.
  bool OnTarget(Clock::time_point now);

  struct Verdict {
    std::optional<Stop> stop;
    bool start_hold = false;  // Freeze the command where it is, from this tick on.
  };
  // The watchdog: no target for watchdog_hold -> hold, for watchdog_disable -> stop (before the
  // first target: first_chunk_timeout). `policy_done` with a failed `policy_status` (and no target
  // pending) holds at once and stops once watchdog_disable has passed since the last target, so
  // the arm is never dropped sooner than the watchdog would drop it; an ok one completes the run.
  Verdict CheckTargets(Clock::time_point now, bool policy_done, const absl::Status& policy_status, bool pending,
                       int64_t steps);

  bool holding() const { return holding_; }
  bool ever_held() const { return ever_held_; }
  Clock::time_point last_target() const { return last_target_; }

 private:
  Verdict Hold();

  SafetyOptions options_;
  Clock::time_point last_target_;
  bool have_target_ = false;
  bool holding_ = false;
  bool ever_held_ = false;
};

}  // namespace stwam::piper
