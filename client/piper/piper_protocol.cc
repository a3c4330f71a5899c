#include "client/piper/piper_protocol.h"

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <stdexcept>

#include "absl/status/status.h"
#include "absl/strings/str_format.h"

namespace stwam::piper {
namespace {

constexpr double kPi = 3.14159265358979323846;

void PutI32(CanFrame* f, int at, int32_t v) {
  const auto u = static_cast<uint32_t>(v);
  f->data[at] = static_cast<uint8_t>(u >> 24);
  f->data[at + 1] = static_cast<uint8_t>(u >> 16);
  f->data[at + 2] = static_cast<uint8_t>(u >> 8);
  f->data[at + 3] = static_cast<uint8_t>(u);
}
void PutU16(CanFrame* f, int at, uint16_t v) {
  f->data[at] = static_cast<uint8_t>(v >> 8);
  f->data[at + 1] = static_cast<uint8_t>(v);
}
int32_t GetI32(const CanFrame& f, int at) {
  const uint32_t u = (uint32_t{f.data[at]} << 24) | (uint32_t{f.data[at + 1]} << 16) | (uint32_t{f.data[at + 2]} << 8) |
                     uint32_t{f.data[at + 3]};
  return static_cast<int32_t>(u);
}
uint16_t GetU16(const CanFrame& f, int at) {
  return static_cast<uint16_t>((uint16_t{f.data[at]} << 8) | uint16_t{f.data[at + 1]});
}

CanFrame Frame(uint32_t id) {
  CanFrame f;
  f.id = id;
  f.len = 8;
  return f;
}

int32_t ToCount(double v, double scale, const char* what) {
  const double c = std::round(v * scale);
  if (!std::isfinite(c) || c > std::numeric_limits<int32_t>::max() || c < std::numeric_limits<int32_t>::min()) {
    throw std::invalid_argument(absl::StrFormat("piper: %s %g is not finite or outside the int32 range", what, v));
  }
  return static_cast<int32_t>(c);
}

// The id in [base, base + count) and 8 data bytes.
absl::Status CheckFrame(const CanFrame& f, uint32_t base, uint32_t count, const char* what) {
  if (f.id < base || f.id >= base + count) {
    return absl::InvalidArgumentError(
        absl::StrFormat("piper: %s frame expected id 0x%X..0x%X, got 0x%X", what, base, base + count - 1, f.id));
  }
  if (f.len != 8) {
    return absl::InvalidArgumentError(
        absl::StrFormat("piper: %s frame 0x%X must have 8 data bytes, has %d", what, f.id, f.len));
  }
  return absl::OkStatus();
}

absl::Status Bad(const CanFrame& f, const char* field, int value) {
  return absl::InvalidArgumentError(absl::StrFormat("piper: frame 0x%X: invalid %s 0x%02X", f.id, field, value));
}

}  // namespace

bool operator==(const CanFrame& a, const CanFrame& b) {
  if (a.id != b.id || a.len != b.len) return false;
  for (int i = 0; i < a.len && i < 8; ++i) {
    if (a.data[i] != b.data[i]) return false;
  }
  return true;
}

std::string FrameToString(const CanFrame& f) {
  std::string s = absl::StrFormat("0x%03X [%d]", f.id, f.len);
  for (int i = 0; i < f.len && i < 8; ++i) s += absl::StrFormat(" %02x", f.data[i]);
  return s;
}

int32_t RadToMilliDeg(double rad) { return ToCount(rad, 180.0 / kPi * 1000.0, "angle (rad)"); }
double MilliDegToRad(int32_t mdeg) { return static_cast<double>(mdeg) / 1000.0 * kPi / 180.0; }
int32_t MetersToMicro(double m) { return ToCount(m, 1e6, "length (m)"); }
double MicroToMeters(int32_t um) { return static_cast<double>(um) * 1e-6; }

CanFrame EncodeMotorEnable(const MotorEnable& m) {
  if (!((m.motor >= 1 && m.motor <= 7) || m.motor == 0xFF)) {
    throw std::invalid_argument(absl::StrFormat("piper: motor number %d must be 1..7 or 0xFF", m.motor));
  }
  CanFrame f = Frame(kIdMotorEnable);
  f.data[0] = m.motor;
  f.data[1] = m.enable ? 0x02 : 0x01;
  return f;
}

absl::StatusOr<MotorEnable> DecodeMotorEnable(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdMotorEnable, 1, "motor enable"); !st.ok()) return st;
  MotorEnable m;
  m.motor = f.data[0];
  if (!((m.motor >= 1 && m.motor <= 7) || m.motor == 0xFF)) return Bad(f, "motor number", m.motor);
  if (f.data[1] != 0x01 && f.data[1] != 0x02) return Bad(f, "enable code", f.data[1]);
  m.enable = f.data[1] == 0x02;
  return m;
}

CanFrame EncodeMotionControl(const MotionControl& m) {
  if (m.speed_percent > 100) {
    throw std::invalid_argument(absl::StrFormat("piper: speed %d%% must be 0..100", m.speed_percent));
  }
  CanFrame f = Frame(kIdMotionControl);
  f.data[0] = m.ctrl_mode;
  f.data[1] = m.move_mode;
  f.data[2] = m.speed_percent;
  f.data[3] = m.mit_mode;
  f.data[4] = m.dwell;
  f.data[5] = m.install_pos;
  return f;
}

absl::StatusOr<MotionControl> DecodeMotionControl(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdMotionControl, 1, "motion control"); !st.ok()) return st;
  MotionControl m;
  m.ctrl_mode = f.data[0];
  m.move_mode = f.data[1];
  m.speed_percent = f.data[2];
  m.mit_mode = f.data[3];
  m.dwell = f.data[4];
  m.install_pos = f.data[5];
  if (m.ctrl_mode != 0x00 && m.ctrl_mode != 0x01 && m.ctrl_mode != 0x03 && m.ctrl_mode != 0x04 && m.ctrl_mode != 0x07)
    return Bad(f, "ctrl mode", m.ctrl_mode);
  if (m.move_mode > 0x05) return Bad(f, "move mode", m.move_mode);
  if (m.speed_percent > 100) return Bad(f, "speed percent", m.speed_percent);
  if (m.mit_mode != 0x00 && m.mit_mode != 0xAD && m.mit_mode != 0xFF) return Bad(f, "mit mode", m.mit_mode);
  if (m.install_pos > 0x03) return Bad(f, "install position", m.install_pos);
  return m;
}

CanFrame EncodeJointPair(uint32_t base_id, int pair, double first_rad, double second_rad) {
  if (pair < 0 || pair > 2) throw std::invalid_argument("piper: joint pair must be 0..2");
  CanFrame f = Frame(base_id + static_cast<uint32_t>(pair));
  PutI32(&f, 0, RadToMilliDeg(first_rad));
  PutI32(&f, 4, RadToMilliDeg(second_rad));
  return f;
}

namespace {
std::array<CanFrame, 3> EncodeJoints(uint32_t base, const Joints& q) {
  return {EncodeJointPair(base, 0, q[0], q[1]), EncodeJointPair(base, 1, q[2], q[3]),
          EncodeJointPair(base, 2, q[4], q[5])};
}
}  // namespace

std::array<CanFrame, 3> EncodeJointTargets(const Joints& q) { return EncodeJoints(kIdJointTarget12, q); }
std::array<CanFrame, 3> EncodeJointFeedback(const Joints& q) { return EncodeJoints(kIdJointFeedback12, q); }

absl::StatusOr<JointPair> DecodeJointPair(uint32_t base_id, const CanFrame& f) {
  if (auto st = CheckFrame(f, base_id, 3, "joint"); !st.ok()) return st;
  JointPair p;
  p.pair = static_cast<int>(f.id - base_id);
  p.first = MilliDegToRad(GetI32(f, 0));
  p.second = MilliDegToRad(GetI32(f, 4));
  return p;
}

std::array<CanFrame, 3> EncodeEndPose(uint32_t base_id, const EndPose& p) {
  std::array<CanFrame, 3> out = {Frame(base_id), Frame(base_id + 1), Frame(base_id + 2)};
  PutI32(&out[0], 0, MetersToMicro(p.x));
  PutI32(&out[0], 4, MetersToMicro(p.y));
  PutI32(&out[1], 0, MetersToMicro(p.z));
  PutI32(&out[1], 4, RadToMilliDeg(p.rx));
  PutI32(&out[2], 0, RadToMilliDeg(p.ry));
  PutI32(&out[2], 4, RadToMilliDeg(p.rz));
  return out;
}

absl::Status DecodeEndPoseFrame(uint32_t base_id, const CanFrame& f, EndPose* pose) {
  if (auto st = CheckFrame(f, base_id, 3, "end pose"); !st.ok()) return st;
  switch (f.id - base_id) {
    case 0:
      pose->x = MicroToMeters(GetI32(f, 0));
      pose->y = MicroToMeters(GetI32(f, 4));
      break;
    case 1:
      pose->z = MicroToMeters(GetI32(f, 0));
      pose->rx = MilliDegToRad(GetI32(f, 4));
      break;
    default:
      pose->ry = MilliDegToRad(GetI32(f, 0));
      pose->rz = MilliDegToRad(GetI32(f, 4));
  }
  return absl::OkStatus();
}

CanFrame EncodeGripperCommand(const GripperCommand& g) {
  if (g.effort > 5000)
    throw std::invalid_argument(absl::StrFormat("piper: gripper effort %d must be 0..5000", g.effort));
  if (g.code > 0x03) throw std::invalid_argument(absl::StrFormat("piper: gripper code %d must be 0..3", g.code));
  CanFrame f = Frame(kIdGripperCommand);
  PutI32(&f, 0, MetersToMicro(g.stroke_m));
  PutU16(&f, 4, g.effort);
  f.data[6] = g.code;
  f.data[7] = g.set_zero ? 0xAE : 0x00;
  return f;
}

absl::StatusOr<GripperCommand> DecodeGripperCommand(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdGripperCommand, 1, "gripper command"); !st.ok()) return st;
  GripperCommand g;
  g.stroke_m = MicroToMeters(GetI32(f, 0));
  g.effort = GetU16(f, 4);
  g.code = f.data[6];
  if (g.effort > 5000) return Bad(f, "gripper effort (high byte)", f.data[4]);
  if (g.code > 0x03) return Bad(f, "gripper code", g.code);
  if (f.data[7] != 0x00 && f.data[7] != 0xAE) return Bad(f, "gripper set-zero", f.data[7]);
  g.set_zero = f.data[7] == 0xAE;
  return g;
}

CanFrame EncodeMotionCtrl1(const MotionCtrl1& m) {
  const auto e = static_cast<uint8_t>(m.emergency);
  if (e > 0x02 || m.track > 0x08 || m.drag_teach > 0x07) {
    throw std::invalid_argument(
        absl::StrFormat("piper: 0x150 emergency %d / track %d / drag-teach %d out of range", e, m.track, m.drag_teach));
  }
  CanFrame f = Frame(kIdEmergencyStop);
  f.data[0] = e;
  f.data[1] = m.track;
  f.data[2] = m.drag_teach;
  return f;
}

absl::StatusOr<MotionCtrl1> DecodeMotionCtrl1(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdEmergencyStop, 1, "motion control 1"); !st.ok()) return st;
  if (f.data[0] > 0x02) return Bad(f, "emergency code", f.data[0]);
  if (f.data[1] > 0x08) return Bad(f, "trajectory control", f.data[1]);
  if (f.data[2] > 0x07) return Bad(f, "drag-teach control", f.data[2]);
  MotionCtrl1 m;
  m.emergency = static_cast<EmergencyAction>(f.data[0]);
  m.track = f.data[1];
  m.drag_teach = f.data[2];
  return m;
}

CanFrame EncodeEmergency(EmergencyAction a) {
  MotionCtrl1 m;
  m.emergency = a;
  return EncodeMotionCtrl1(m);
}

absl::StatusOr<EmergencyAction> DecodeEmergency(const CanFrame& f) {
  auto m = DecodeMotionCtrl1(f);
  if (!m.ok()) return m.status();
  return m->emergency;
}

namespace {
bool IsFlag(uint8_t b) { return b == 0x00 || b == 0xAE; }
uint8_t Flag(bool on) { return on ? 0xAE : 0x00; }
}  // namespace

CanFrame EncodeJointConfig(const JointConfig& c) {
  if (c.motor < 1 || c.motor > 7) throw std::invalid_argument("piper: 0x475 motor must be 1..7");
  if (c.max_acc > 500 && c.max_acc != 0x7FFF) {
    throw std::invalid_argument(
        absl::StrFormat("piper: 0x475 max acceleration %d must be 0..500 or 0x7FFF", c.max_acc));
  }
  CanFrame f = Frame(kIdJointConfig);
  f.data[0] = c.motor;
  f.data[1] = Flag(c.set_zero);
  f.data[2] = Flag(c.acc_effective);
  PutU16(&f, 3, c.max_acc);
  f.data[5] = Flag(c.clear_error);
  return f;
}

absl::StatusOr<JointConfig> DecodeJointConfig(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdJointConfig, 1, "joint config"); !st.ok()) return st;
  JointConfig c;
  c.motor = f.data[0];
  c.max_acc = GetU16(f, 3);
  if (c.motor < 1 || c.motor > 7) return Bad(f, "motor number", c.motor);
  if (!IsFlag(f.data[1])) return Bad(f, "set-zero flag", f.data[1]);
  if (!IsFlag(f.data[2])) return Bad(f, "acceleration flag", f.data[2]);
  if (!IsFlag(f.data[5])) return Bad(f, "clear-error flag", f.data[5]);
  if (c.max_acc > 500 && c.max_acc != 0x7FFF) return Bad(f, "max acceleration (high byte)", f.data[3]);
  c.set_zero = f.data[1] == 0xAE;
  c.acc_effective = f.data[2] == 0xAE;
  c.clear_error = f.data[5] == 0xAE;
  return c;
}

CanFrame EncodeMotorLimitQuery(const MotorLimitQuery& q) {
  if (q.motor < 1 || q.motor > 7 || (q.content != 0x01 && q.content != 0x02)) {
    throw std::invalid_argument("piper: 0x472 motor must be 1..7 and content 0x01 or 0x02");
  }
  CanFrame f = Frame(kIdMotorLimitQuery);
  f.data[0] = q.motor;
  f.data[1] = q.content;
  return f;
}

absl::StatusOr<MotorLimitQuery> DecodeMotorLimitQuery(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdMotorLimitQuery, 1, "motor limit query"); !st.ok()) return st;
  if (f.data[0] < 1 || f.data[0] > 7) return Bad(f, "motor number", f.data[0]);
  if (f.data[1] != 0x01 && f.data[1] != 0x02) return Bad(f, "query content", f.data[1]);
  return MotorLimitQuery{f.data[0], f.data[1]};
}

CanFrame EncodeParamEnquiry(const ParamEnquiry& p) {
  if (p.enquiry > 0x04 || p.setting > 0x02 || p.feedback_48x > 0x02 || !IsFlag(p.load_effective) || p.load > 0x03) {
    throw std::invalid_argument("piper: 0x477 field out of range");
  }
  CanFrame f = Frame(kIdParamEnquiry);
  f.data[0] = p.enquiry;
  f.data[1] = p.setting;
  f.data[2] = p.feedback_48x;
  f.data[3] = p.load_effective;
  f.data[4] = p.load;
  return f;
}

absl::StatusOr<ParamEnquiry> DecodeParamEnquiry(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdParamEnquiry, 1, "parameter enquiry"); !st.ok()) return st;
  ParamEnquiry p{f.data[0], f.data[1], f.data[2], f.data[3], f.data[4]};
  if (p.enquiry > 0x04) return Bad(f, "enquiry", p.enquiry);
  if (p.setting > 0x02) return Bad(f, "setting", p.setting);
  if (p.feedback_48x > 0x02) return Bad(f, "0x48x feedback", p.feedback_48x);
  if (!IsFlag(p.load_effective)) return Bad(f, "load flag", p.load_effective);
  if (p.load > 0x03) return Bad(f, "end load", p.load);
  return p;
}

CanFrame EncodeCrashProtection(uint32_t id, const CrashProtection& levels) {
  if (id != kIdCrashProtectionConfig && id != kIdCrashProtectionFeedback) {
    throw std::invalid_argument("piper: collision protection id must be 0x47A or 0x47B");
  }
  CanFrame f = Frame(id);
  for (int j = 0; j < kNumJoints; ++j) {
    if (levels[j] > 8) throw std::invalid_argument("piper: collision protection level must be 0..8");
    f.data[j] = levels[j];
  }
  return f;
}

absl::StatusOr<CrashProtection> DecodeCrashProtection(uint32_t id, const CanFrame& f) {
  if (auto st = CheckFrame(f, id, 1, "collision protection"); !st.ok()) return st;
  CrashProtection levels{};
  for (int j = 0; j < kNumJoints; ++j) {
    if (f.data[j] > 8) return Bad(f, "collision protection level", f.data[j]);
    levels[j] = f.data[j];
  }
  return levels;
}

CanFrame EncodeFirmwareQuery() {
  CanFrame f = Frame(kIdFirmware);
  f.data[0] = 0x01;
  return f;
}

std::optional<std::string> FirmwareVersion(const std::string& concatenated) {
  const size_t at = concatenated.find("S-V");
  if (at == std::string::npos) return std::nullopt;
  return concatenated.substr(at, 8);
}

CanFrame EncodeArmStatus(const ArmStatus& s) {
  CanFrame f = Frame(kIdArmStatus);
  f.data[0] = s.ctrl_mode;
  f.data[1] = s.arm_status;
  f.data[2] = s.mode_feedback;
  f.data[3] = s.teach_status;
  f.data[4] = s.motion_status;
  f.data[5] = s.trajectory_num;
  PutU16(&f, 6, s.err_code);
  return f;
}

absl::StatusOr<ArmStatus> DecodeArmStatus(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdArmStatus, 1, "arm status"); !st.ok()) return st;
  ArmStatus s;
  s.ctrl_mode = f.data[0];
  s.arm_status = f.data[1];
  s.mode_feedback = f.data[2];
  s.teach_status = f.data[3];
  s.motion_status = f.data[4];
  s.trajectory_num = f.data[5];
  s.err_code = GetU16(f, 6);
  return s;
}

bool IsKnownArmStatus(uint8_t arm_status) { return arm_status <= 0x0F; }

bool AngleLimitError(const ArmStatus& s, int joint) {
  return joint >= 1 && joint <= 6 && (s.err_code & (1u << (joint + 7))) != 0;
}

bool CommunicationError(const ArmStatus& s, int joint) {
  return joint >= 1 && joint <= 6 && (s.err_code & (1u << (joint - 1))) != 0;
}

bool IsFault(const ArmStatus& s) {
  const bool teach = s.arm_status >= 0x0B && s.arm_status <= 0x0D;
  return (s.arm_status != kArmNormal && !teach) || s.err_code != 0;
}

std::string DescribeArmStatus(const ArmStatus& s) {
  static const char* const kNames[16] = {"normal",
                                         "emergency stop",
                                         "no IK solution",
                                         "singularity",
                                         "target angle exceeds limit",
                                         "joint communication error",
                                         "joint brake not released",
                                         "collision",
                                         "over-speed during drag teaching",
                                         "joint status error",
                                         "other error",
                                         "teach record",
                                         "teach execute",
                                         "teach pause",
                                         "main controller over-temperature",
                                         "release resistor over-temperature"};
  std::string out = absl::StrFormat("arm_status 0x%02X (%s)", s.arm_status,
                                    IsKnownArmStatus(s.arm_status) ? kNames[s.arm_status] : "unknown");
  for (int j = 1; j <= 6; ++j) {
    if (AngleLimitError(s, j)) out += absl::StrFormat(", joint %d angle limit", j);
    if (CommunicationError(s, j)) out += absl::StrFormat(", joint %d communication error", j);
  }
  const uint16_t reserved = s.err_code & static_cast<uint16_t>(~(kErrAngleLimitBits | kErrCommunicationBits));
  if (reserved != 0) out += absl::StrFormat(", reserved error bits 0x%04X", reserved);
  return out;
}

CanFrame EncodeGripperFeedback(const GripperFeedback& g) {
  CanFrame f = Frame(kIdGripperFeedback);
  PutI32(&f, 0, MetersToMicro(g.stroke_m));
  PutU16(&f, 4, static_cast<uint16_t>(g.effort));
  f.data[6] = g.status;
  return f;
}

absl::StatusOr<GripperFeedback> DecodeGripperFeedback(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdGripperFeedback, 1, "gripper feedback"); !st.ok()) return st;
  GripperFeedback g;
  g.stroke_m = MicroToMeters(GetI32(f, 0));
  g.effort = static_cast<int16_t>(GetU16(f, 4));
  g.status = f.data[6];
  return g;
}

CanFrame EncodeMotorHighSpeed(const MotorHighSpeed& m) {
  if (m.motor < 1 || m.motor > 6) throw std::invalid_argument("piper: motor must be 1..6");
  CanFrame f = Frame(kIdMotorHighSpeed1 + static_cast<uint32_t>(m.motor - 1));
  const int32_t speed = ToCount(m.speed_rad_s, 1000, "motor speed (rad/s)");
  const int32_t current = ToCount(m.current_a, 1000, "motor current (A)");
  if (speed < INT16_MIN || speed > INT16_MAX || current < INT16_MIN || current > INT16_MAX) {
    throw std::invalid_argument("piper: motor speed or current outside the int16 range");
  }
  PutU16(&f, 0, static_cast<uint16_t>(static_cast<int16_t>(speed)));
  PutU16(&f, 2, static_cast<uint16_t>(static_cast<int16_t>(current)));
  PutI32(&f, 4, m.position_raw);
  return f;
}

absl::StatusOr<MotorHighSpeed> DecodeMotorHighSpeed(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdMotorHighSpeed1, 6, "motor high-speed feedback"); !st.ok()) return st;
  MotorHighSpeed m;
  m.motor = static_cast<int>(f.id - kIdMotorHighSpeed1) + 1;
  m.speed_rad_s = static_cast<int16_t>(GetU16(f, 0)) / 1000.0;
  m.current_a = static_cast<int16_t>(GetU16(f, 2)) / 1000.0;
  m.position_raw = GetI32(f, 4);
  m.effort_nm = MotorEffortNm(m.motor, m.current_a);
  return m;
}

double MotorEffortNm(int motor, double current_a) {
  if (motor >= 1 && motor <= 3) return current_a * 1.18125;
  if (motor >= 4 && motor <= 6) return current_a * 0.95844;
  return 0.0;
}

CanFrame EncodeMotorLowSpeed(const MotorLowSpeed& m) {
  if (m.motor < 1 || m.motor > 6) throw std::invalid_argument("piper: motor must be 1..6");
  CanFrame f = Frame(kIdMotorLowSpeed1 + static_cast<uint32_t>(m.motor - 1));
  PutU16(&f, 0, m.voltage_dv);
  PutU16(&f, 2, static_cast<uint16_t>(m.driver_temp_c));
  f.data[4] = static_cast<uint8_t>(m.motor_temp_c);
  f.data[5] = m.status;
  PutU16(&f, 6, m.bus_current_ma);
  return f;
}

absl::StatusOr<MotorLowSpeed> DecodeMotorLowSpeed(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdMotorLowSpeed1, 6, "motor low-speed feedback"); !st.ok()) return st;
  MotorLowSpeed m;
  m.motor = static_cast<int>(f.id - kIdMotorLowSpeed1) + 1;
  m.voltage_dv = GetU16(f, 0);
  m.driver_temp_c = static_cast<int16_t>(GetU16(f, 2));
  m.motor_temp_c = static_cast<int8_t>(f.data[4]);
  m.status = f.data[5];
  m.bus_current_ma = GetU16(f, 6);
  return m;
}

CanFrame EncodeMotorLimits(const MotorLimits& m) {
  if (m.motor < 1 || m.motor > 6) throw std::invalid_argument("piper: 0x473 motor must be 1..6");
  const int32_t hi = ToCount(m.max_angle_rad, 1800.0 / kPi, "max angle (rad)");
  const int32_t lo = ToCount(m.min_angle_rad, 1800.0 / kPi, "min angle (rad)");
  const int32_t v = ToCount(m.max_speed_rad_s, 1000.0, "max speed (rad/s)");
  if (hi < INT16_MIN || hi > INT16_MAX || lo < INT16_MIN || lo > INT16_MAX || v < 0 || v > UINT16_MAX) {
    throw std::invalid_argument("piper: 0x473 value outside its 16-bit field");
  }
  CanFrame f = Frame(kIdMotorLimitFeedback);
  f.data[0] = static_cast<uint8_t>(m.motor);
  PutU16(&f, 1, static_cast<uint16_t>(static_cast<int16_t>(hi)));
  PutU16(&f, 3, static_cast<uint16_t>(static_cast<int16_t>(lo)));
  PutU16(&f, 5, static_cast<uint16_t>(v));
  return f;
}

absl::StatusOr<MotorLimits> DecodeMotorLimits(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdMotorLimitFeedback, 1, "motor limits"); !st.ok()) return st;
  if (f.data[0] < 1 || f.data[0] > 6) return Bad(f, "motor number", f.data[0]);
  MotorLimits m;
  m.motor = f.data[0];
  m.max_angle_rad = static_cast<int16_t>(GetU16(f, 1)) * kPi / 1800.0;
  m.min_angle_rad = static_cast<int16_t>(GetU16(f, 3)) * kPi / 1800.0;
  m.max_speed_rad_s = GetU16(f, 5) / 1000.0;
  return m;
}

CanFrame EncodeInstructionResponse(const InstructionResponse& r) {
  CanFrame f = Frame(kIdInstructionResponse);
  f.data[0] = r.index;
  f.data[1] = r.zero_ok;
  return f;
}

absl::StatusOr<InstructionResponse> DecodeInstructionResponse(const CanFrame& f) {
  if (auto st = CheckFrame(f, kIdInstructionResponse, 1, "instruction response"); !st.ok()) return st;
  return InstructionResponse{f.data[0], f.data[1]};
}

bool IsAbnormalFeedback(const CanFrame& f) {
  // The SDK compares the raw counts with strict ">"; int64 keeps |INT32_MIN| representable.
  auto beyond = [&](int at, int64_t bound) { return std::llabs(static_cast<int64_t>(GetI32(f, at))) > bound; };
  if (f.len != 8) return false;
  switch (f.id) {
    case kIdEndPoseFeedbackXY:
      return beyond(0, 1000000) || beyond(4, 1000000);
    case kIdEndPoseFeedbackXY + 1:
      return beyond(0, 1000000) || beyond(4, 361000);
    case kIdEndPoseFeedbackXY + 2:
      return beyond(0, 361000) || beyond(4, 361000);
    case kIdJointFeedback12:
    case kIdJointFeedback12 + 1:
    case kIdJointFeedback12 + 2:
      return beyond(0, 3000000) || beyond(4, 3000000);
    case kIdGripperFeedback:
      return beyond(0, 150000);
    default:
      return false;
  }
}

}  // namespace stwam::piper
