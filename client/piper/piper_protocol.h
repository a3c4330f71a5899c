// The Agilex Piper CAN protocol (piper_sdk v2 layout): standard 11-bit ids, 8 data bytes,
// multi-byte fields big-endian, angles int32 in 0.001 deg, lengths int32 in 0.001 mm.
//
// Encoders take SI units (rad, m) and throw std::invalid_argument for non-finite or out-of-range
// inputs (a caller bug). Decoders validate id, length and enumerated byte values and return
// INVALID_ARGUMENT for malformed frames (they come from the bus). Every command frame also has a
// decoder (the simulated arm reads them) and every feedback frame an encoder (the simulated arm
// writes them), so each layout is written once and round-trips.
#pragma once

#include <array>
#include <cstdint>
#include <string>

#include "absl/status/statusor.h"

namespace stwam::piper {

struct CanFrame {
  uint32_t id = 0;
  uint8_t len = 8;
  std::array<uint8_t, 8> data{};
};
bool operator==(const CanFrame& a, const CanFrame& b);
std::string FrameToString(const CanFrame& f);  // "0x155 [8] 00 01 5f 90 ...", for logs and test failures.

constexpr int kNumJoints = 6;
using Joints = std::array<double, kNumJoints>;

// Frame ids.
constexpr uint32_t kIdEmergencyStop = 0x150;  // Client -> arm.
constexpr uint32_t kIdMotionControl = 0x151;
constexpr uint32_t kIdEndPoseXY = 0x152;      // 0x152..0x154: end-pose targets (MOVE P).
constexpr uint32_t kIdJointTarget12 = 0x155;  // 0x155..0x157: joint targets J1J2, J3J4, J5J6.
constexpr uint32_t kIdGripperCommand = 0x159;
constexpr uint32_t kIdMotorEnable = 0x471;
constexpr uint32_t kIdArmStatus = 0x2A1;          // Arm -> client.
constexpr uint32_t kIdEndPoseFeedbackXY = 0x2A2;  // 0x2A2..0x2A4.
constexpr uint32_t kIdJointFeedback12 = 0x2A5;    // 0x2A5..0x2A7.
constexpr uint32_t kIdGripperFeedback = 0x2A8;
constexpr uint32_t kIdMotorHighSpeed1 = 0x251;  // 0x251..0x256: per-motor speed/current/position.
constexpr uint32_t kIdMotorLowSpeed1 = 0x261;   // 0x261..0x266: per-motor voltage/temperature/status.

// Unit conversions (rounded to the nearest count; std::invalid_argument when not finite or
// outside int32).
int32_t RadToMilliDeg(double rad);
double MilliDegToRad(int32_t mdeg);
int32_t MetersToMicro(double m);  // 0.001 mm counts.
double MicroToMeters(int32_t um);

// ---- Commands (client -> arm) ----

// 0x471: b0 motor (1..6, 7 = all incl. gripper, 0xFF), b1 0x01 disable / 0x02 enable.
constexpr uint8_t kAllMotors = 7;
struct MotorEnable {
  uint8_t motor = kAllMotors;
  bool enable = false;
};
CanFrame EncodeMotorEnable(const MotorEnable& m);
absl::StatusOr<MotorEnable> DecodeMotorEnable(const CanFrame& f);

// 0x151: b0 ctrl mode (0x00 standby, 0x01 CAN, 0x03 ethernet, 0x04 wifi, 0x07 offline), b1 move
// mode (0x00 P, 0x01 J, 0x02 L, 0x03 C, 0x04 M from firmware V1.5-2, 0x05 CPV from V1.8-1), b2 speed
// 0..100 %, b3 mit mode (0x00 position-velocity, 0xAD MIT), b4 dwell time, b5 install position (0x00
// invalid, 0x01 horizontal, 0x02 left, 0x03 right). This client only sends P and J.
constexpr uint8_t kCtrlModeCan = 0x01;
constexpr uint8_t kMoveModeP = 0x00;
constexpr uint8_t kMoveModeJ = 0x01;
struct MotionControl {
  uint8_t ctrl_mode = kCtrlModeCan;
  uint8_t move_mode = kMoveModeJ;
  uint8_t speed_percent = 50;
  uint8_t mit_mode = 0x00;
  uint8_t dwell = 0;
  uint8_t install_pos = 0x00;
};
CanFrame EncodeMotionControl(const MotionControl& m);
absl::StatusOr<MotionControl> DecodeMotionControl(const CanFrame& f);

// 0x155/0x156/0x157 (targets) and 0x2A5/0x2A6/0x2A7 (feedback): two int32 BE angles each.
// `pair` is 0 (J1J2), 1 (J3J4) or 2 (J5J6).
CanFrame EncodeJointPair(uint32_t base_id, int pair, double first_rad, double second_rad);
std::array<CanFrame, 3> EncodeJointTargets(const Joints& q);
std::array<CanFrame, 3> EncodeJointFeedback(const Joints& q);
struct JointPair {
  int pair = 0;                  // 0..2
  double first = 0, second = 0;  // rad
};
// `base_id` is kIdJointTarget12 or kIdJointFeedback12; the frame's id must be base_id + 0..2.
absl::StatusOr<JointPair> DecodeJointPair(uint32_t base_id, const CanFrame& f);

// 0x152/0x153/0x154 (targets) and 0x2A2/0x2A3/0x2A4 (feedback): X,Y (0.001 mm) / Z (0.001 mm),
// RX (0.001 deg) / RY, RZ (0.001 deg).
struct EndPose {
  double x = 0, y = 0, z = 0;     // m
  double rx = 0, ry = 0, rz = 0;  // rad (Euler angles as the arm reports them)
};
std::array<CanFrame, 3> EncodeEndPose(uint32_t base_id, const EndPose& p);
// Decodes one of the three frames into the matching fields of `pose`; `base_id` as above.
absl::Status DecodeEndPoseFrame(uint32_t base_id, const CanFrame& f, EndPose* pose);

// 0x159: b0-3 stroke int32 (0.001 mm), b4-5 effort uint16 (0.001 N*m, 0..5000), b6 code (0x00
// disable, 0x01 enable, 0x02 disable + clear error, 0x03 enable + clear error), b7 0xAE set zero
// (0x00 otherwise).
struct GripperCommand {
  double stroke_m = 0;
  uint16_t effort = 1000;
  uint8_t code = 0x01;
  bool set_zero = false;
};
CanFrame EncodeGripperCommand(const GripperCommand& g);
absl::StatusOr<GripperCommand> DecodeGripperCommand(const CanFrame& f);

// 0x150: b0 0x01 emergency stop, 0x02 resume (b1 track control, b2 drag-teach control: 0).
enum class EmergencyAction : uint8_t { kNone = 0x00, kStop = 0x01, kResume = 0x02 };
CanFrame EncodeEmergency(EmergencyAction a);
absl::StatusOr<EmergencyAction> DecodeEmergency(const CanFrame& f);

// ---- Feedback (arm -> client) ----

// 0x2A1: b0 ctrl mode, b1 arm status, b2 mode feedback, b3 teach status, b4 motion status (0x00
// reached, 0x01 moving), b5 trajectory number, b6-7 error code uint16 BE: bits 0-5 joint 1-6
// angle limit exceeded, bits 8-13 joint 1-6 communication error.
struct ArmStatus {
  uint8_t ctrl_mode = 0;
  uint8_t arm_status = 0;
  uint8_t mode_feedback = 0;
  uint8_t teach_status = 0;
  uint8_t motion_status = 0;
  uint8_t trajectory_num = 0;
  uint16_t err_code = 0;
};
// arm_status values (piper_sdk).
constexpr uint8_t kArmNormal = 0x00;
constexpr uint8_t kArmEmergencyStop = 0x01;
constexpr uint8_t kArmJointLimit = 0x04;
constexpr uint8_t kArmCollision = 0x07;
CanFrame EncodeArmStatus(const ArmStatus& s);
absl::StatusOr<ArmStatus> DecodeArmStatus(const CanFrame& f);
// True for arm_status codes that must stop a run: every non-zero code except the teach-mode
// states 0x0B..0x0D (record/execute/pause), and any error-code bit.
bool IsFault(const ArmStatus& s);
std::string DescribeArmStatus(const ArmStatus& s);

// 0x2A8: b0-3 stroke int32 (0.001 mm), b4-5 effort int16 (0.001 N*m), b6 status bits (bit0
// voltage low, bit1 motor over-temperature, bit2 over-current, bit3 driver over-temperature,
// bit4 sensor error, bit5 driver error, bit6 enabled, bit7 homed).
struct GripperFeedback {
  double stroke_m = 0;
  int16_t effort = 0;
  uint8_t status = 0;
};
CanFrame EncodeGripperFeedback(const GripperFeedback& g);
absl::StatusOr<GripperFeedback> DecodeGripperFeedback(const CanFrame& f);

// 0x251..0x256 (motor 1..6): b0-1 speed int16 (0.001 rad/s), b2-3 current int16 (0.001 A), b4-7
// position int32 (raw counts as the driver reports them).
struct MotorHighSpeed {
  int motor = 1;
  double speed_rad_s = 0;
  double current_a = 0;
  int32_t position_raw = 0;
};
CanFrame EncodeMotorHighSpeed(const MotorHighSpeed& m);
absl::StatusOr<MotorHighSpeed> DecodeMotorHighSpeed(const CanFrame& f);

// 0x261..0x266 (motor 1..6): b0-1 voltage uint16 (0.1 V), b2-3 driver temperature int16 (deg C),
// b4 motor temperature int8 (deg C), b5 driver status bits (bit0 voltage low, bit1 motor
// over-temperature, bit2 over-current, bit3 driver over-temperature, bit4 collision, bit5 driver
// error, bit6 enabled, bit7 stall), b6-7 bus current uint16 (0.001 A).
constexpr uint8_t kMotorEnabledBit = 0x40;
constexpr uint8_t kMotorErrorBits = 0xBF;  // Every bit except "enabled".
struct MotorLowSpeed {
  int motor = 1;
  uint16_t voltage_dv = 0;
  int16_t driver_temp_c = 0;
  int8_t motor_temp_c = 0;
  uint8_t status = 0;
  uint16_t bus_current_ma = 0;
  bool enabled() const { return (status & kMotorEnabledBit) != 0; }
};
CanFrame EncodeMotorLowSpeed(const MotorLowSpeed& m);
absl::StatusOr<MotorLowSpeed> DecodeMotorLowSpeed(const CanFrame& f);

// The SDK joint limits (rad) and gripper stroke range (m).
struct JointLimits {
  Joints lower{-2.618, 0.0, -2.967, -1.745, -1.22, -2.094};
  Joints upper{2.618, 3.14, 0.0, 1.745, 1.22, 2.094};
  double gripper_max_m = 0.07;
};

}  // namespace stwam::piper
