// The stwam-piper control loop: a policy thread that pushes one observation per control step
// (cameras + arm state) and queries the server every replan step through client::ChunkExecutor,
// and a 200 Hz servo loop that interpolates the chunk's targets, applies the safety clamps and the
// watchdog, and talks to the arm over a CanBus.
//
// Action spaces (the gripper is in [-1 open, +1 closed] (GripperUnits::kSigned, as stwam-sim)
// mapped linearly to the stroke 0.07..0 m, or a stroke in m (kMeters)):
//   - kJoint: the model's 7 outputs are 6 absolute joint targets (rad) and the gripper; its state
//     is 6 measured joints (rad), the gripper, and zeros up to state_dim (8 for tiny/demo). Sent
//     as 0x151 (MOVE J) + 0x155..0x157 + 0x159 every servo tick.
//   - kEefDelta: the 7 outputs are end-effector deltas dx, dy, dz (m), droll, dpitch, dyaw (rad)
//     and the gripper; the state is the measured end pose x, y, z (m), rx, ry, rz (rad, the arm's
//     0x2A2..0x2A4 feedback), the gripper, and zeros. Each control step's target is the pose
//     measured for that step's observation plus the delta (limited per step, see EefLimits),
//     added per Euler component (not composed as rotations). Sent as 0x151 (MOVE P) + 0x152..0x154
//     + 0x159 every servo tick; the arm's own IK turns poses into joint motion.
//
// The parts: ArmLink (the CAN exchanges), TargetMailbox (policy thread -> servo loop),
// SafetyMonitor (stop and hold decisions) and the clamps (clamps.h).
//
// Safety, in the order the servo loop checks it every tick:
//   - feedback older than feedback_timeout (joints; also the end pose in kEefDelta), a fault in
//     the status frame (IsFault: e.g. 0x02 no IK solution, and any status value the SDK does not
//     know), a driver error bit of any motor or a gripper fault bit stops the run;
//   - operator stop / emergency stop requests stop it (the latter sends 0x150 emergency stop and
//     waits for the arm's slow descent to end before it disables);
//   - watchdog: no new target for watchdog_hold -> the command freezes where it is (hold);
//     for watchdog_disable -> the run stops. A failed policy (server error, after the client's
//     retries) holds at once and stops when watchdog_disable has passed since the last target;
//   - kJoint: every command is clamped to the joint limits (the SDK's, narrowed to the arm's own
//     0x473 limits when it reported valid ones) shrunk by limit_margin and moves at
//     most max_joint_velocity / servo_hz per tick; kEefDelta: the commanded position is clamped
//     to the workspace box and moves at most max_linear_velocity / servo_hz per tick (vector
//     norm), each angle at most max_angular_velocity / servo_hz; the gripper stays in
//     [0, gripper_max] and moves at most max_gripper_velocity / servo_hz.
// Whatever stops the run, the motors are disabled before Run returns (0x471, all motors), and
// no motion frame follows the disable. Nothing moves before the arm reported healthy feedback
// and `confirm` returned true. With dry_run no frame at all is sent. 0x150 0x02 (reset: the arm
// falls) is only ever sent for clear_estop, see there.
#pragma once

#include <array>
#include <atomic>
#include <chrono>
#include <functional>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "client/chunk_executor.h"
#include "client/image_encoding.h"
#include "client/piper/arm_link.h"
#include "client/piper/cameras.h"
#include "client/piper/can_bus.h"
#include "client/piper/clamps.h"
#include "client/piper/piper_protocol.h"
#include "client/piper/safety_monitor.h"
#include "stwam/v1/policy.pb.h"

namespace stwam::piper {

enum class ActionSpace { kJoint, kEefDelta };
enum class GripperUnits { kSigned, kMeters };
// "joint" / "eef_delta"; "signed" / "meters". INVALID_ARGUMENT otherwise.
absl::StatusOr<ActionSpace> ParseActionSpace(const std::string& name);
absl::StatusOr<GripperUnits> ParseGripperUnits(const std::string& name);

Command PoseToCommand(const EndPose& p);
EndPose CommandToPose(const Command& c);

// The model's state vector from the arm (see the header comment). `state_dim` >= 7.
std::vector<float> StateFromArm(const ArmState& arm, GripperUnits units, double gripper_max_m, int state_dim,
                                ActionSpace space = ActionSpace::kJoint);
// 7 model outputs -> joint targets (rad) and gripper stroke (m), not yet clamped.
void TargetsFromAction(const std::vector<float>& action, GripperUnits units, double gripper_max_m, Joints* q,
                       double* gripper_m);

// 7 model outputs (deltas + gripper) and the measured pose -> the target pose (angles wrapped to
// [-pi, pi]) and gripper stroke (m), deltas limited per EefLimits but not yet clamped to the
// workspace. Returns true when a delta was limited.
bool EefTargetFromAction(const std::vector<float>& action, const EndPose& measured, const EefLimits& limits,
                         GripperUnits units, double gripper_max_m, EndPose* target, double* gripper_m);

struct ControllerOptions {
  ActionSpace action_space = ActionSpace::kJoint;
  GripperUnits gripper_units = GripperUnits::kSigned;
  double servo_hz = 200.0;
  double max_joint_velocity = 1.0;    // rad/s, every joint.
  double max_gripper_velocity = 0.1;  // m/s.
  double limit_margin = 0.02;         // rad inside each SDK joint limit.
  JointLimits limits;
  EefLimits eef;                   // kEefDelta only.
  uint8_t speed_percent = 50;      // 0x151 speed.
  uint16_t gripper_effort = 1000;  // 0x159 effort, 0.001 N*m.
  std::chrono::milliseconds watchdog_hold{250};
  std::chrono::milliseconds watchdog_disable{1000};
  std::chrono::milliseconds first_chunk_timeout{60000};  // Before the first target (model warm-up).
  std::chrono::milliseconds feedback_timeout{500};
  std::chrono::milliseconds startup_timeout{3000};  // Feedback, reset, settings and enable handshakes.
  // How long an arm in emergency stop may take to come to rest (its slow descent) before a reset
  // (--clear_estop) or, after an emergency stop of the run, before the disable.
  std::chrono::milliseconds estop_settle_timeout{10000};
  bool dry_run = false;
  // An arm that starts in emergency stop is reset (0x150 0x02, the SDK's ResetPiper: the motors
  // lose power and the arm FALLS) once it has come to rest and confirm_reset returned true; then
  // the run goes on as usual (confirm, enable). Without it such an arm is refused.
  bool clear_estop = false;
  int64_t max_steps = 0;  // Control steps, 0 = until stopped.
  client::EncodeOptions encode;
  client::ExecutorOptions executor;
  std::optional<uint64_t> act_seed;  // noise seed = act_seed + step.
  // Asked once the arm reported healthy feedback, before anything is enabled; false aborts.
  // Empty: confirmed.
  std::function<bool(const ArmState&)> confirm;
  // Asked before the reset of clear_estop, with the arm at rest; only true sends it. Empty: no reset.
  std::function<bool(const ArmState&)> confirm_reset;
  // Called on the servo thread when it takes a new control step's target (joints, or the pose in
  // kEefDelta, before the servo clamps) and after each tick's commands (tests, logging); may be
  // empty. Commands are as sent (angles of a pose wrapped to [-pi, pi]).
  std::function<void(int64_t step, const Command& target, double gripper_m)> on_target;
  std::function<void(const Command& command, double gripper_m, bool holding)> on_tick;
};

struct RunResult {
  StopReason reason = StopReason::kCompleted;
  std::string message;
  int64_t steps = 0;             // Control steps whose action reached the servo loop.
  int64_t servo_ticks = 0;       // Ticks with motion enabled.
  int64_t motion_frames = 0;     // 0x151/0x152..0x157/0x159 frames sent.
  int64_t position_clamps = 0;   // Ticks where a joint/gripper target was limited by the limits (or the workspace).
  int64_t velocity_clamps = 0;   // Ticks where the velocity clamp shortened a step.
  int64_t delta_clamps = 0;      // kEefDelta: control steps whose delta was limited.
  bool watchdog_held = false;    // The command was frozen for lack of targets (watchdog, failed policy).
  bool motors_disabled = false;  // The arm reported all six motors disabled at the end.
  int64_t resets_sent = 0;       // 0x150 0x02 frames (clear_estop only).
  Command last_command{};
  ArmState final_state;
  client::ExecutorStats executor;
};

// INVALID_ARGUMENT for a model whose action_dim is not 7 or state_dim below 7, a camera count
// (`num_cameras`) unlike info.cameras_size(), or options out of range.
absl::Status Validate(const ControllerOptions& options, const v1::PolicyInfo& info, int num_cameras);

class PiperController {
 public:
  // `bus`, `cameras` (one per info.cameras(), in that order) and `source` are not owned and must
  // outlive the controller. Throws std::invalid_argument when Validate fails.
  PiperController(CanBus* bus, std::vector<Camera*> cameras, const v1::PolicyInfo& info, client::ChunkSource* source,
                  const ControllerOptions& options);

  // Runs one episode to its end (see StopReason); the motors are disabled when it returns.
  // Call once.
  RunResult Run();
  PiperController(const PiperController&) = delete;
  PiperController& operator=(const PiperController&) = delete;

  // Thread-safe and async-signal-safe (an atomic store): stop at the next servo tick.
  void RequestStop() { stop_requested_.store(true); }
  void RequestEmergencyStop() { estop_requested_.store(true); }

 private:
  struct Impl;
  CanBus* bus_;
  std::vector<Camera*> cameras_;
  v1::PolicyInfo info_;
  client::ChunkSource* source_;
  ControllerOptions options_;
  std::atomic<bool> stop_requested_{false};
  std::atomic<bool> estop_requested_{false};
};

}  // namespace stwam::piper
