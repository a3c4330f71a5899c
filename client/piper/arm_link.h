// The client's side of the CAN link to a Piper: what the arm reports (ArmState, updated from every
// feedback frame) and the exchanges that wait for the arm's answer (enable, disable, settling,
// clearing joint errors, reading the arm's own settings). Not thread-safe: one thread owns it.
#pragma once

#include <array>
#include <chrono>
#include <cstdint>
#include <functional>
#include <optional>
#include <string>

#include "client/piper/can_bus.h"
#include "client/piper/piper_protocol.h"

namespace stwam::piper {

// What the client knows about the arm, from its feedback frames.
struct ArmState {
  Joints q{};
  EndPose pose;  // 0x2A2..0x2A4.
  double gripper_m = 0;
  uint8_t gripper_status = 0;  // 0x2A8 b6.
  ArmStatus status;
  uint8_t motor_status[6] = {};
  std::array<double, 6> effort_nm{};  // From 0x251..0x256 (MotorEffortNm).
  bool have_status = false;
  bool have_gripper = false;
  int joint_frames_mask = 0;  // Bit i: joint feedback frame 0x2A5 + i seen.
  int motor_status_mask = 0;  // Bit i: low-speed feedback of motor i + 1 seen.
  int pose_frames_mask = 0;   // Bit i: end-pose feedback frame 0x2A2 + i seen.
  std::chrono::steady_clock::time_point last_joint_feedback{};
  std::chrono::steady_clock::time_point last_pose_feedback{};
  // The arm's own settings, when it answered the queries of ArmLink::QuerySettings.
  std::string firmware_bytes;  // Every 0x4AF byte received, in order.
  std::optional<CrashProtection> crash_protection;
  std::array<std::optional<MotorLimits>, 6> motor_limits;
  std::optional<InstructionResponse> last_ack;  // The newest 0x476.
  int64_t acks = 0;
  int64_t malformed_frames = 0;  // Feedback frames that did not decode.
  int64_t abnormal_frames = 0;   // Feedback frames dropped by the SDK's abnormal-data filter.

  bool AllMotorsEnabled() const;
  bool AllMotorsDisabled() const;
  uint8_t MotorErrors() const;    // OR of every motor's driver error bits.
  uint8_t GripperErrors() const;  // The 0x2A8 fault bits (kGripperFaultBits).
  std::optional<std::string> Firmware() const { return FirmwareVersion(firmware_bytes); }
};

// Updates `arm` from one received frame at `now`. Frames the SDK's abnormal-data filter drops
// (IsAbnormalFeedback) and malformed frames are counted and otherwise ignored; ids the client does
// not read are ignored.
void ApplyFeedback(const CanFrame& f, std::chrono::steady_clock::time_point now, ArmState* arm);

class ArmLink {
 public:
  // `bus` is not owned and must outlive the link. With `dry_run` nothing is ever sent.
  ArmLink(CanBus* bus, bool dry_run);

  // Sends one frame (nothing in a dry run); the first failure is kept in bus_error().
  void Send(const CanFrame& f);
  // Applies every frame already received, waiting at most `first_wait` for the first one.
  void Drain(std::chrono::microseconds first_wait);
  // Drains until `done(state())` or `timeout`; returns the last value of `done`.
  bool WaitFor(std::chrono::milliseconds timeout, const std::function<bool(const ArmState&)>& done);

  // Sends enable every 20 ms, to motor 7 (the SDK's EnablePiper) and 0xFF (its message docs' "all"),
  // at least twice each (the SDK re-enables twice after a reset), until the six joint motors report
  // enabled. False on timeout or a bus error. Never call it in a dry run (it sends nothing then).
  bool Enable(std::chrono::milliseconds timeout);
  // Sends disable the same way until the six joint motors report disabled; false on timeout.
  bool Disable(std::chrono::milliseconds timeout);
  // Waits until the joints move less than `tolerance` rad over `window` on fresh feedback (the
  // slow descent of an emergency stop is over); false when that does not happen within `timeout`.
  bool WaitUntilAtRest(std::chrono::milliseconds timeout, std::chrono::milliseconds window, double tolerance);
  // Sends 0x475 clear-error for `motor` (7: all joints) and waits for its 0x476 acknowledgement.
  bool ClearJointErrors(uint8_t motor, std::chrono::milliseconds timeout);
  // Asks for the firmware version, the collision-protection levels and each motor's limits (the
  // queries of the SDK's PiperInit, none of which changes a setting) and waits at most `timeout`
  // for the answers; they land in state(). Returns true when all arrived.
  bool QuerySettings(std::chrono::milliseconds timeout);

  const ArmState& state() const { return arm_; }
  // Empty while no send or receive failed.
  const std::string& bus_error() const { return bus_error_; }

 private:
  bool Handshake(bool enable, std::chrono::milliseconds timeout);

  CanBus* bus_;
  bool dry_run_;
  ArmState arm_;
  std::string bus_error_;
};

}  // namespace stwam::piper
