// The Agilex Piper CAN protocol as Agilex's piper_sdk v0.6.1 encodes and decodes it
// (piper_sdk/protocol/protocol_v2/piper_protocol_v2.py, piper_msgs/msg_v2/): standard 11-bit ids,
// 8 data bytes, multi-byte fields big-endian, angles int32 in 0.001 deg, lengths int32 in 0.001 mm.
// tests/data/piper_sdk_vectors.json holds vectors generated from the SDK's code for every frame here.
//
// Encoders take SI units (rad, m) and throw std::invalid_argument for non-finite or out-of-range
// inputs (a caller bug). Decoders validate id, length and enumerated byte values and return
// INVALID_ARGUMENT for malformed frames (they come from the bus). Every command frame also has a
// decoder (the simulated arm reads them) and every feedback frame an encoder (the simulated arm
// writes them), so each layout is written once and round-trips.
#pragma once

#include <array>
#include <cstdint>
#include <optional>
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
constexpr uint32_t kIdMotorHighSpeed1 = 0x251;      // 0x251..0x256: per-motor speed/current/position.
constexpr uint32_t kIdMotorLowSpeed1 = 0x261;       // 0x261..0x266: per-motor voltage/temperature/status.
constexpr uint32_t kIdMotorLimitQuery = 0x472;      // Client -> arm: ask for a motor's limits.
constexpr uint32_t kIdMotorLimitFeedback = 0x473;   // Arm -> client: its answer.
constexpr uint32_t kIdJointConfig = 0x475;          // Client -> arm: zero point, acceleration, clear errors.
constexpr uint32_t kIdInstructionResponse = 0x476;  // Arm -> client: acknowledgement of a 0x47x setting.
constexpr uint32_t kIdParamEnquiry = 0x477;         // Client -> arm: parameter queries and resets.
constexpr uint32_t kIdCrashProtectionConfig = 0x47A;
constexpr uint32_t kIdCrashProtectionFeedback = 0x47B;
constexpr uint32_t kIdFirmware = 0x4AF;  // Both ways: the query and the version text in pieces.

// Unit conversions (rounded to the nearest count; std::invalid_argument when not finite or
// outside int32).
int32_t RadToMilliDeg(double rad);
double MilliDegToRad(int32_t mdeg);
int32_t MetersToMicro(double m);  // 0.001 mm counts.
double MicroToMeters(int32_t um);

// ---- Commands (client -> arm) ----

// 0x471: b0 motor, b1 0x01 disable / 0x02 enable. The SDK contradicts itself on b0 = 7: its
// interface (EnablePiper/DisablePiper, EnableArm's docs) sends 7 for "all motors" and then checks
// the six joint motors, while its message docs (arm_motor_enable_disable.py) call 7 the gripper
// and 0xFF all motors. Callers must not depend on either reading (see ArmLink).
constexpr uint8_t kAllMotors = 7;
constexpr uint8_t kAllMotorsAlt = 0xFF;
struct MotorEnable {
  uint8_t motor = kAllMotors;
  bool enable = false;
};
CanFrame EncodeMotorEnable(const MotorEnable& m);
absl::StatusOr<MotorEnable> DecodeMotorEnable(const CanFrame& f);

// 0x151: b0 ctrl mode (0x00 standby, 0x01 CAN, 0x03 ethernet, 0x04 wifi, 0x07 offline), b1 move
// mode (0x00 P, 0x01 J, 0x02 L, 0x03 C, 0x04 M from firmware V1.5-2, 0x05 CPV from V1.8-1), b2 speed
// 0..100 %, b3 mit mode (0x00 position-velocity, 0xAD MIT, 0xFF invalid), b4 offline-trajectory
// dwell (s; 255 ends the trajectory), b5 install position (0x00 invalid, 0x01 horizontal, 0x02 left,
// 0x03 right). This client only sends P and J with mit mode 0x00.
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

// 0x150: b0 emergency (0x00 none, 0x01 emergency stop, 0x02 = the SDK's ResetPiper(): the motors
// lose power at once and the arm FALLS, clearing every error), b1 trajectory control (0x00 off,
// 0x01 pause, 0x02 continue, 0x03 clear current, 0x04 clear all, 0x05 get current, 0x06 terminate,
// 0x07 transfer, 0x08 end of transfer), b2 drag-teach control (0x00 off, 0x01 start recording,
// 0x02 stop recording, 0x03 execute, 0x04 pause, 0x05 continue, 0x06 terminate, 0x07 move to the
// start); b3..b7 0 (the SDK's encoder writes zeros there).
enum class EmergencyAction : uint8_t { kNone = 0x00, kStop = 0x01, kReset = 0x02 };
struct MotionCtrl1 {
  EmergencyAction emergency = EmergencyAction::kNone;
  uint8_t track = 0;
  uint8_t drag_teach = 0;
};
CanFrame EncodeMotionCtrl1(const MotionCtrl1& m);
absl::StatusOr<MotionCtrl1> DecodeMotionCtrl1(const CanFrame& f);
// Shorthands with b1 = b2 = 0 (the SDK's EmergencyStop(a) and, for kReset, ResetPiper()).
CanFrame EncodeEmergency(EmergencyAction a);
absl::StatusOr<EmergencyAction> DecodeEmergency(const CanFrame& f);

// 0x475 (JointConfig): b0 motor (1..6, 7 = all joints), b1 0xAE = set the current position as zero,
// b2 0xAE = b3-4 is effective, b3-4 max acceleration uint16 (0.01 rad/s^2, 0..500, 0x7FFF invalid),
// b5 0xAE = clear the joint's error code. The arm acknowledges with 0x476 index 0x75.
struct JointConfig {
  uint8_t motor = 7;
  bool set_zero = false;
  bool acc_effective = false;
  uint16_t max_acc = 500;
  bool clear_error = false;
};
CanFrame EncodeJointConfig(const JointConfig& c);
absl::StatusOr<JointConfig> DecodeJointConfig(const CanFrame& f);
// What the SDK's JointConfig(motor, clear_err=0xAE) sends: clear the error code of `motor` (7: all).
inline JointConfig ClearJointErrors(uint8_t motor = 7) {
  JointConfig c;
  c.motor = motor;
  c.clear_error = true;
  return c;
}

// 0x472: b0 motor 1..6 (the SDK also accepts 7), b1 0x01 = angle limits and max speed (answered by
// 0x473), 0x02 = max acceleration (answered by 0x47C, not decoded here).
struct MotorLimitQuery {
  uint8_t motor = 1;
  uint8_t content = 0x01;
};
CanFrame EncodeMotorLimitQuery(const MotorLimitQuery& q);
absl::StatusOr<MotorLimitQuery> DecodeMotorLimitQuery(const CanFrame& f);

// 0x477: b0 enquiry (0x01 end velocity/acceleration -> 0x478, 0x02 collision protection -> 0x47B,
// 0x03 trajectory index, 0x04 gripper/teach pendant -> 0x47E), b1 setting (0x01 end v/acc to
// defaults, 0x02 ALL joint limits, speeds and accelerations to defaults), b2 0x48x feedback (0x01 /
// 0x02), b3 0xAE = b4 is effective, b4 end load (0x00 none, 0x01 half, 0x02 full, 0x03 invalid).
struct ParamEnquiry {
  uint8_t enquiry = 0;
  uint8_t setting = 0;
  uint8_t feedback_48x = 0;
  uint8_t load_effective = 0;
  uint8_t load = 0;
};
CanFrame EncodeParamEnquiry(const ParamEnquiry& p);
absl::StatusOr<ParamEnquiry> DecodeParamEnquiry(const CanFrame& f);

// 0x47A (set) / 0x47B (report): b0..b5 collision-protection level of joints 1..6, 0 = no collision
// detection, 1..8 more and more sensitive.
using CrashProtection = std::array<uint8_t, kNumJoints>;
// `id` is kIdCrashProtectionConfig or kIdCrashProtectionFeedback; levels must be 0..8.
CanFrame EncodeCrashProtection(uint32_t id, const CrashProtection& levels);
absl::StatusOr<CrashProtection> DecodeCrashProtection(uint32_t id, const CanFrame& f);

// 0x4AF query: b0 0x01 (the SDK's SearchPiperFirmwareVersion()).
CanFrame EncodeFirmwareQuery();
// The arm answers with 0x4AF frames whose bytes, concatenated, contain the version: the 8 bytes
// from the first "S-V" (fewer at the end of the data); nullopt when there is no "S-V" (the SDK's
// GetPiperFirmwareVersion returns -0x4AF then).
std::optional<std::string> FirmwareVersion(const std::string& concatenated);

// ---- Feedback (arm -> client) ----

// 0x2A1: b0 ctrl mode, b1 arm status, b2 mode feedback, b3 teach status, b4 motion status (0x00
// reached, 0x01 moving), b5 trajectory number, b6-7 error code uint16 BE: b6 (bits 8-13) joint 1-6
// angle limit exceeded, b7 (bits 0-5) joint 1-6 communication error (arm_feedback_status.py).
// Every byte is kept as received: a value the SDK does not know (its enum's UNKNOWN) is not an
// error of the frame.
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
constexpr uint16_t kErrAngleLimitBits = 0x3F00;     // Byte 6.
constexpr uint16_t kErrCommunicationBits = 0x003F;  // Byte 7.
CanFrame EncodeArmStatus(const ArmStatus& s);
absl::StatusOr<ArmStatus> DecodeArmStatus(const CanFrame& f);
// True for the arm_status values the SDK names (0x00..0x0F).
bool IsKnownArmStatus(uint8_t arm_status);
// `joint` 1..6: the angle-limit / communication flag of the error code.
bool AngleLimitError(const ArmStatus& s, int joint);
bool CommunicationError(const ArmStatus& s, int joint);
// True when the status must stop a run: any arm_status but normal and the teach-mode states
// 0x0B..0x0D (record/execute/pause), unknown values included, or any error-code bit (the
// reserved ones included: they may be faults of a newer firmware).
bool IsFault(const ArmStatus& s);
std::string DescribeArmStatus(const ArmStatus& s);

// 0x2A8: b0-3 stroke int32 (0.001 mm), b4-5 effort int16 (0.001 N*m), b6 status bits (bit0
// voltage low, bit1 motor over-temperature, bit2 over-current, bit3 driver over-temperature,
// bit4 sensor error, bit5 driver error, bit6 enabled, bit7 homed).
constexpr uint8_t kGripperFaultBits = 0x3F;
constexpr uint8_t kGripperEnabledBit = 0x40;
struct GripperFeedback {
  double stroke_m = 0;
  int16_t effort = 0;
  uint8_t status = 0;
};
CanFrame EncodeGripperFeedback(const GripperFeedback& g);
absl::StatusOr<GripperFeedback> DecodeGripperFeedback(const CanFrame& f);

// 0x251..0x256 (motor 1..6): b0-1 speed int16 (0.001 rad/s), b2-3 current int16 (0.001 A; the
// SDK decodes it signed), b4-7 position int32 (raw counts as the driver reports them).
struct MotorHighSpeed {
  int motor = 1;
  double speed_rad_s = 0;
  double current_a = 0;
  int32_t position_raw = 0;
  double effort_nm = 0;  // Decoded only: MotorEffortNm(motor, current_a).
};
// The torque the SDK derives from a motor's current (arm_feedback_high_spd.py cal_effort): current
// times 1.18125 N*m/A for motors 1..3, 0.95844 for motors 4..6.
double MotorEffortNm(int motor, double current_a);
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

// 0x473 (answer to 0x472 content 0x01): b0 motor, b1-2 max angle int16 (0.1 deg), b3-4 min angle
// int16 (0.1 deg), b5-6 max joint speed uint16 (0.001 rad/s).
struct MotorLimits {
  int motor = 1;
  double max_angle_rad = 0, min_angle_rad = 0;
  double max_speed_rad_s = 0;
};
CanFrame EncodeMotorLimits(const MotorLimits& m);
absl::StatusOr<MotorLimits> DecodeMotorLimits(const CanFrame& f);

// 0x476: b0 the low byte of the acknowledged setting's id (0x71 for 0x471, 0x75 for 0x475), b1
// 0x01 when a zero point was set.
struct InstructionResponse {
  uint8_t index = 0;
  uint8_t zero_ok = 0;
};
CanFrame EncodeInstructionResponse(const InstructionResponse& r);
absl::StatusOr<InstructionResponse> DecodeInstructionResponse(const CanFrame& f);

// The SDK interface's abnormal-data filter (C_PiperInterface_V2, on by default): it drops a whole
// feedback frame when a value is beyond |1e6| um (1 m) for x, y, z, |361000| mdeg for rx, ry, rz,
// |3000000| mdeg for a joint (its comment says 300 deg, its code compares with 3000 deg) or
// |150000| um for the gripper stroke. True for a 0x2A2..0x2A8 frame it would drop.
bool IsAbnormalFeedback(const CanFrame& f);

// The SDK joint limits (rad, piper_param_manager.py) and gripper stroke range (m).
struct JointLimits {
  Joints lower{-2.6179, 0.0, -2.967, -1.745, -1.22, -2.09439};
  Joints upper{2.6179, 3.14, 0.0, 1.745, 1.22, 2.09439};
  double gripper_max_m = 0.07;
};

}  // namespace stwam::piper
