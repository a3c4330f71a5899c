// A simulated Piper arm on a CanBus endpoint, for tests and for trying stwam-piper without an arm
// (--can=sim). It answers enable/disable per motor, follows joint targets (CAN control, MOVE J,
// enabled motors only), end-pose targets (CAN control, MOVE P, all six motors enabled) and
// gripper commands with a first-order lag, honours emergency stop and resume, and reports status,
// end-pose, joint, gripper and per-motor feedback at `rate_hz`. Joint targets outside the SDK
// limits are refused the way the arm does (status 0x04, the joint's limit bit); pose targets
// farther than `reach_m` from the base are refused with status 0x02 (no IK solution). Faults can be
// injected.
//
// There is no kinematics: the end pose is simulated directly (no IK), so joints and pose are two
// independent states; MOVE J moves only the joints, MOVE P only the pose.
#pragma once

#include <atomic>
#include <chrono>
#include <memory>
#include <mutex>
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
  double reach_m = 0.65;  // Pose targets beyond this distance from the base origin are refused.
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
  };
  Snapshot snapshot() const;

  // Sets arm_status (e.g. kArmCollision) as a fault the arm reports from now on.
  void InjectArmFault(uint8_t arm_status);
  // Sets driver status error bits of motor 1..6 (e.g. 0x04 over-current).
  void InjectMotorError(int motor, uint8_t bits);

 private:
  void Loop();
  void Handle(const CanFrame& f);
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
