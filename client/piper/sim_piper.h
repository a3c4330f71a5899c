// A simulated Piper arm on a CanBus endpoint, for tests and for trying stwam-piper without an arm
// (--can=sim). It answers enable/disable per motor, follows joint targets (CAN control, MOVE J,
// enabled motors only), end-pose targets (CAN control, MOVE P, all six motors enabled) and
// gripper commands with a first-order lag, and reports status, end-pose, joint, gripper and
// per-motor feedback at `rate_hz`. Joint targets outside the SDK limits are refused the way the arm
// does (status 0x04, the joint's angle-limit bit in byte 6); pose targets farther than `reach_m`
// from the base are refused with status 0x02 (no IK solution). Faults can be injected.
//
// Emergency stop (0x150 0x01) stops following targets and lets the joints descend slowly to
// `rest`, as the SDK describes its e-stop. Reset (0x150 0x02, the SDK's ResetPiper) cuts power:
// every motor is disabled, errors are cleared and the joints FALL to `rest` at once; the distance
// fallen is recorded (Snapshot::max_fall_rad), so a reset sent with the arm held up shows.
// It answers the settings queries (0x472 -> 0x473, 0x477 0x02 -> 0x47B, 0x4AF -> the firmware
// text) and acknowledges 0x471 and 0x475 with 0x476; 0x475 clear-error clears the joints' error
// bits. 0x471 motor 7 means all motors, or (motor7_is_all = false, the SDK message docs' reading)
// only the gripper, with 0xFF all.
//
// There is no kinematics: the end pose is simulated directly (no IK), so joints and pose are two
// independent states; MOVE J moves only the joints, MOVE P only the pose.
#pragma once

#include <atomic>
#include <chrono>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

#include "client/piper/can_bus.h"
#include "client/piper/piper_protocol.h"

namespace stwam::piper {

struct SimPiperOptions {
  double rate_hz = 200.0;  // Simulation and feedback rate.
  double tau_s = 0.05;     // Time constant of the first-order lag of joints and gripper.
  Joints initial{};        // Start pose (rad); zeros are inside the limits.
  double initial_gripper_m = 0.0;
  // Start end pose: about where the flange of a Piper with J2/J3 raised is (m, rad).
  EndPose initial_pose{0.25, 0.0, 0.30, 0.0, 1.4835, 0.0};
  double reach_m = 0.65;       // Pose targets beyond this distance from the base origin are refused.
  Joints rest{};               // Where the joints come to rest unpowered (folded: J2 = J3 = 0).
  double descent_rad_s = 0.5;  // The e-stop's slow descent towards `rest`.
  bool motor7_is_all = true;
  CrashProtection crash_protection{1, 1, 1, 1, 1, 1};
  std::string firmware = "S-V1.6-3";
};

// Runs its own thread from construction to destruction. Thread-safe accessors.
class SimPiper {
 public:
  // `bus` (not owned) is the arm's endpoint and must outlive the SimPiper.
  SimPiper(CanBus* bus, const SimPiperOptions& options = {});
  ~SimPiper();
  SimPiper(const SimPiper&) = delete;
  SimPiper& operator=(const SimPiper&) = delete;

  struct Snapshot {
    Joints q{};
    Joints target{};
    EndPose pose, pose_target;
    double gripper_m = 0, gripper_target_m = 0;
    bool enabled[7] = {};  // Motors 1..6 and the gripper (index 6).
    ArmStatus status;
    int64_t joint_commands = 0;     // Complete J1..J6 target sets applied.
    int64_t pose_commands = 0;      // Complete 0x152..0x154 pose targets applied.
    int64_t rejected_commands = 0;  // Targets ignored (disabled, wrong mode, e-stop, beyond limits).
    int64_t enable_frames = 0, disable_frames = 0, estop_frames = 0, malformed_frames = 0;
    int64_t resets = 0;         // 0x150 0x02 frames.
    double max_fall_rad = 0;    // The largest joint distance fallen at a reset.
    int64_t clear_errors = 0;   // 0x475 frames with clear-error.
    uint8_t gripper_error = 0;  // Injected 0x2A8 fault bits.
  };
  Snapshot snapshot() const;

  // Sets arm_status (e.g. kArmCollision) as a fault the arm reports from now on.
  void InjectArmFault(uint8_t arm_status);
  // Sets driver status error bits of motor 1..6 (e.g. 0x04 over-current).
  void InjectMotorError(int motor, uint8_t bits);
  // Sets 0x2A8 fault bits (kGripperFaultBits, e.g. 0x04 over-current).
  void InjectGripperError(uint8_t bits);

 private:
  void Loop();
  void Handle(const CanFrame& f);
  bool HandleSetting(const CanFrame& f);
  void HandleEnable(const MotorEnable& m);
  void HandleJointTargets(const JointPair& p);
  void HandleEmergency(EmergencyAction e);
  void Step(double dt);
  void Publish();

  CanBus* bus_;
  SimPiperOptions options_;
  mutable std::mutex mu_;
  Snapshot s_;
  MotionControl mode_;
  bool have_mode_ = false;
  Joints pending_{};
  int pending_mask_ = 0;
  EndPose pending_pose_;
  int pending_pose_mask_ = 0;
  uint8_t motor_error_[6] = {};
  std::atomic<bool> stop_{false};
  std::thread thread_;
};

}  // namespace stwam::piper
