// The Piper codec against vectors generated from Agilex's piper_sdk code
// (tests/tools/piper_sdk_vectors.py -> tests/data/piper_sdk_vectors.json): the bytes of every
// command frame the client encodes, the values of every feedback frame it decodes, and the
// decisions of the SDK's abnormal-data filter. The file is found through the environment variable
// STWAM_PIPER_SDK_VECTORS or the compile definition of the same name.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <fstream>
#include <map>
#include <set>
#include <string>

#include "client/piper/arm_link.h"
#include "client/piper/piper_protocol.h"
#include "nlohmann/json.hpp"

namespace stwam::piper {
namespace {

using nlohmann::json;

constexpr double kMilliDeg = 3.14159265358979323846 / 180.0 / 1000.0;  // rad per 0.001 deg.

const json& Vectors() {
  static const json doc = [] {
    const char* env = std::getenv("STWAM_PIPER_SDK_VECTORS");
    std::string path = env != nullptr ? env : "";
#ifdef STWAM_PIPER_SDK_VECTORS
    if (path.empty()) path = STWAM_PIPER_SDK_VECTORS;
#endif
    std::ifstream in(path);
    if (!in) return json();
    return json::parse(in);
  }();
  return doc;
}

#define REQUIRE_VECTORS()                                                                                           \
  do {                                                                                                              \
    if (Vectors().is_null()) FAIL() << "tests/data/piper_sdk_vectors.json not found (set STWAM_PIPER_SDK_VECTORS)"; \
  } while (0)

CanFrame FrameOf(uint32_t id, const json& data) {
  CanFrame f;
  f.id = id;
  f.len = static_cast<uint8_t>(data.size());
  for (size_t i = 0; i < data.size() && i < 8; ++i) f.data[i] = data[i].get<uint8_t>();
  return f;
}

// The frames the client's encoder produces for one SDK call.
std::vector<CanFrame> Encode(const std::string& kind, const json& v) {
  if (kind == "motion_ctrl_1") {
    MotionCtrl1 m;
    m.emergency = static_cast<EmergencyAction>(v["emergency"].get<int>());
    m.track = v["track"].get<uint8_t>();
    m.drag_teach = v["drag_teach"].get<uint8_t>();
    return {EncodeMotionCtrl1(m)};
  }
  if (kind == "motion_ctrl_2") {
    MotionControl m;
    m.ctrl_mode = v["ctrl_mode"];
    m.move_mode = v["move_mode"];
    m.speed_percent = v["speed"];
    m.mit_mode = v["mit_mode"];
    m.dwell = v["dwell"];
    m.install_pos = v["install_pos"];
    return {EncodeMotionControl(m)};
  }
  if (kind == "joint_ctrl") {
    Joints q;
    for (int j = 0; j < 6; ++j) q[j] = v["joints_mdeg"][j].get<int32_t>() * kMilliDeg;
    const auto f = EncodeJointTargets(q);
    return {f.begin(), f.end()};
  }
  if (kind == "end_pose_ctrl") {
    const json& p = v["pose"];
    EndPose e{p[0].get<int32_t>() * 1e-6,      p[1].get<int32_t>() * 1e-6,      p[2].get<int32_t>() * 1e-6,
              p[3].get<int32_t>() * kMilliDeg, p[4].get<int32_t>() * kMilliDeg, p[5].get<int32_t>() * kMilliDeg};
    const auto f = EncodeEndPose(kIdEndPoseXY, e);
    return {f.begin(), f.end()};
  }
  if (kind == "gripper_ctrl") {
    GripperCommand g;
    g.stroke_m = v["stroke_um"].get<int32_t>() * 1e-6;
    g.effort = v["effort"];
    g.code = v["code"];
    g.set_zero = v["set_zero"].get<int>() == 0xAE;
    return {EncodeGripperCommand(g)};
  }
  if (kind == "motor_enable") return {EncodeMotorEnable({v["motor"].get<uint8_t>(), v["enable"].get<bool>()})};
  if (kind == "motor_limit_query") return {EncodeMotorLimitQuery({v["motor"], v["content"]})};
  if (kind == "joint_config") {
    JointConfig c;
    c.motor = v["motor"];
    c.set_zero = v["set_zero"].get<int>() == 0xAE;
    c.acc_effective = v["acc_effective"].get<int>() == 0xAE;
    c.max_acc = v["max_acc"];
    c.clear_error = v["clear_error"].get<int>() == 0xAE;
    return {EncodeJointConfig(c)};
  }
  if (kind == "param_enquiry") {
    return {EncodeParamEnquiry({v["enquiry"], v["setting"], v["feedback_48x"], v["load_effective"], v["load"]})};
  }
  if (kind == "crash_protection_config") {
    CrashProtection levels{};
    for (int j = 0; j < 6; ++j) levels[j] = v["levels"][j];
    return {EncodeCrashProtection(kIdCrashProtectionConfig, levels)};
  }
  if (kind == "firmware_query") return {EncodeFirmwareQuery()};
  ADD_FAILURE() << "unknown encode kind " << kind;
  return {};
}

TEST(PiperSdkVectors, CommandBytesMatchTheSdk) {
  REQUIRE_VECTORS();
  EXPECT_EQ(Vectors()["sdk_version"], "0.6.1");
  std::set<std::string> kinds;
  int frames = 0;
  for (const json& v : Vectors()["encode"]) {
    const std::string kind = v["kind"];
    kinds.insert(kind);
    const std::vector<CanFrame> got = Encode(kind, v["fields"]);
    ASSERT_EQ(got.size(), v["frames"].size()) << v["call"];
    for (size_t i = 0; i < got.size(); ++i) {
      const CanFrame want = FrameOf(v["frames"][i]["id"], v["frames"][i]["data"]);
      EXPECT_EQ(FrameToString(got[i]), FrameToString(want)) << v["call"];
      ++frames;
      // And the decoder reads back what the SDK's call meant (the simulated arm relies on it).
      if (kind == "motion_ctrl_1") {
        auto d = DecodeMotionCtrl1(want);
        ASSERT_TRUE(d.ok()) << d.status();
        EXPECT_EQ(static_cast<int>(d->emergency), v["fields"]["emergency"].get<int>());
      } else if (kind == "motor_enable") {
        auto d = DecodeMotorEnable(want);
        ASSERT_TRUE(d.ok()) << d.status();
        EXPECT_EQ(d->motor, v["fields"]["motor"].get<int>());
        EXPECT_EQ(d->enable, v["fields"]["enable"].get<bool>());
      } else if (kind == "joint_config") {
        auto d = DecodeJointConfig(want);
        ASSERT_TRUE(d.ok()) << d.status();
        EXPECT_EQ(d->clear_error, v["fields"]["clear_error"].get<int>() == 0xAE);
      } else if (kind == "motion_ctrl_2") {
        EXPECT_TRUE(DecodeMotionControl(want).ok()) << v["call"];
      }
    }
  }
  // Every command frame the client sends.
  for (const char* k : {"motion_ctrl_1", "motion_ctrl_2", "joint_ctrl", "end_pose_ctrl", "gripper_ctrl", "motor_enable",
                        "motor_limit_query", "joint_config", "param_enquiry", "firmware_query"}) {
    EXPECT_EQ(kinds.count(k), 1u) << k;
  }
  EXPECT_GE(frames, 50);
}

TEST(PiperSdkVectors, SdkCallsTheClientReliesOn) {
  REQUIRE_VECTORS();
  std::map<std::string, CanFrame> by_call;
  for (const json& v : Vectors()["encode"]) {
    if (v["frames"].size() == 1) by_call[v["call"]] = FrameOf(v["frames"][0]["id"], v["frames"][0]["data"]);
  }
  // The e-stop the client sends, and the reset it sends only for --clear_estop.
  EXPECT_EQ(FrameToString(by_call.at("EmergencyStop(0x01)")), FrameToString(EncodeEmergency(EmergencyAction::kStop)));
  EXPECT_EQ(FrameToString(by_call.at("ResetPiper()")), FrameToString(EncodeEmergency(EmergencyAction::kReset)));
  // EnablePiper/DisablePiper send motor 7: the first frame of the client's handshakes.
  EXPECT_EQ(FrameToString(by_call.at("EnablePiper()")), FrameToString(EncodeMotorEnable({kAllMotors, true})));
  EXPECT_EQ(FrameToString(by_call.at("DisablePiper()")), FrameToString(EncodeMotorEnable({kAllMotors, false})));
  EXPECT_EQ(FrameToString(by_call.at("EnableArm(255)")), FrameToString(EncodeMotorEnable({kAllMotorsAlt, true})));
  EXPECT_EQ(FrameToString(by_call.at("JointConfig(7, 0, 0, 500, 174)")),
            FrameToString(EncodeJointConfig(ClearJointErrors(7))));
}

void CheckArmStatus(const CanFrame& f, const json& want) {
  auto s = DecodeArmStatus(f);
  ASSERT_TRUE(s.ok()) << s.status();  // Every status frame is kept, unknown values included.
  EXPECT_EQ(s->ctrl_mode, want["ctrl_mode"].get<int>());
  EXPECT_EQ(s->arm_status, want["arm_status"].get<int>());
  EXPECT_EQ(IsKnownArmStatus(s->arm_status), want["arm_status_known"].get<bool>()) << want["arm_status_name"];
  EXPECT_EQ(s->mode_feedback, want["mode_feed"].get<int>());
  EXPECT_EQ(s->teach_status, want["teach_status"].get<int>());
  EXPECT_EQ(s->motion_status, want["motion_status"].get<int>());
  EXPECT_EQ(s->trajectory_num, want["trajectory_num"].get<int>());
  EXPECT_EQ(s->err_code, want["err_code"].get<int>());
  for (int j = 1; j <= 6; ++j) {
    EXPECT_EQ(AngleLimitError(*s, j), want["angle_limit"][j - 1].get<bool>()) << "joint " << j;
    EXPECT_EQ(CommunicationError(*s, j), want["comm_error"][j - 1].get<bool>()) << "joint " << j;
  }
  if (!want["arm_status_known"].get<bool>()) {
    EXPECT_TRUE(IsFault(*s));
  }
}

void CheckFeedback(const std::string& kind, const CanFrame& f, const json& want) {
  if (kind == "arm_status") return CheckArmStatus(f, want);
  if (kind == "end_pose") {
    EndPose p;
    ASSERT_TRUE(DecodeEndPoseFrame(kIdEndPoseFeedbackXY, f, &p).ok());
    const double got[3][2] = {
        {p.x * 1e6, p.y * 1e6}, {p.z * 1e6, p.rx / kMilliDeg}, {p.ry / kMilliDeg, p.rz / kMilliDeg}};
    EXPECT_EQ(std::lround(got[f.id - kIdEndPoseFeedbackXY][0]), want["first"].get<int64_t>());
    EXPECT_EQ(std::lround(got[f.id - kIdEndPoseFeedbackXY][1]), want["second"].get<int64_t>());
  } else if (kind == "joint_feedback") {
    auto p = DecodeJointPair(kIdJointFeedback12, f);
    ASSERT_TRUE(p.ok());
    EXPECT_EQ(std::llround(p->first / kMilliDeg), want["first"].get<int64_t>());
    EXPECT_EQ(std::llround(p->second / kMilliDeg), want["second"].get<int64_t>());
  } else if (kind == "gripper_feedback") {
    auto g = DecodeGripperFeedback(f);
    ASSERT_TRUE(g.ok());
    EXPECT_EQ(std::lround(g->stroke_m * 1e6), want["stroke_um"].get<int64_t>());
    EXPECT_EQ(g->effort, want["effort"].get<int>());
    EXPECT_EQ(g->status, want["status_code"].get<int>());
    const bool fault = want["voltage_too_low"].get<bool>() || want["motor_overheating"].get<bool>() ||
                       want["driver_overcurrent"].get<bool>() || want["driver_overheating"].get<bool>() ||
                       want["sensor_status"].get<bool>() || want["driver_error_status"].get<bool>();
    EXPECT_EQ((g->status & kGripperFaultBits) != 0, fault);
    EXPECT_EQ((g->status & kGripperEnabledBit) != 0, want["driver_enable_status"].get<bool>());
  } else if (kind == "high_spd") {
    auto h = DecodeMotorHighSpeed(f);
    ASSERT_TRUE(h.ok());
    EXPECT_EQ(h->motor, want["motor"].get<int>());
    EXPECT_EQ(std::lround(h->speed_rad_s * 1000), want["speed"].get<int>());
    EXPECT_EQ(std::lround(h->current_a * 1000), want["current"].get<int>());
    EXPECT_EQ(h->position_raw, want["pos"].get<int64_t>());
    EXPECT_NEAR(h->effort_nm * 1000, want["effort"].get<double>(), 1e-6);  // The SDK's effort is in 0.001 N*m.
  } else if (kind == "low_spd") {
    auto l = DecodeMotorLowSpeed(f);
    ASSERT_TRUE(l.ok());
    EXPECT_EQ(l->motor, want["motor"].get<int>());
    EXPECT_EQ(l->voltage_dv, want["vol"].get<int>());
    EXPECT_EQ(l->driver_temp_c, want["foc_temp"].get<int>());
    EXPECT_EQ(l->motor_temp_c, want["motor_temp"].get<int>());
    EXPECT_EQ(l->status, want["foc_status_code"].get<int>());
    EXPECT_EQ(l->bus_current_ma, want["bus_current"].get<int>());
    EXPECT_EQ(l->enabled(), want["enabled"].get<bool>());
    EXPECT_EQ((l->status & 0x10) != 0, want["collision"].get<bool>());
    EXPECT_EQ((l->status & 0x80) != 0, want["stall"].get<bool>());
  } else if (kind == "motor_limit_feedback") {
    auto m = DecodeMotorLimits(f);
    ASSERT_TRUE(m.ok()) << m.status();
    EXPECT_EQ(m->motor, want["motor"].get<int>());
    EXPECT_EQ(std::lround(m->max_angle_rad * 1800 / M_PI), want["max_angle"].get<int>());
    EXPECT_EQ(std::lround(m->min_angle_rad * 1800 / M_PI), want["min_angle"].get<int>());
    EXPECT_EQ(std::lround(m->max_speed_rad_s * 1000), want["max_speed"].get<int>());
    EXPECT_EQ(FrameToString(EncodeMotorLimits(*m)), FrameToString(f));
  } else if (kind == "instruction_response") {
    auto r = DecodeInstructionResponse(f);
    ASSERT_TRUE(r.ok());
    EXPECT_EQ(r->index, want["index"].get<int>());
    EXPECT_EQ(r->zero_ok, want["zero_ok"].get<int>());
  } else if (kind == "crash_protection_feedback") {
    auto c = DecodeCrashProtection(kIdCrashProtectionFeedback, f);
    ASSERT_TRUE(c.ok());
    for (int j = 0; j < 6; ++j) EXPECT_EQ((*c)[j], want["levels"][j].get<int>());
  } else {
    ADD_FAILURE() << "unknown decode kind " << kind;
  }
}

TEST(PiperSdkVectors, DecodedValuesMatchTheSdk) {
  REQUIRE_VECTORS();
  std::set<std::string> kinds;
  for (const json& v : Vectors()["decode"]) {
    const std::string kind = v["kind"];
    kinds.insert(kind);
    SCOPED_TRACE(kind + " " + v.dump());
    if (kind == "firmware") {
      ArmState arm;
      for (const json& d : v["frames"]) ApplyFeedback(FrameOf(kIdFirmware, d), {}, &arm);
      const auto version = arm.Firmware();
      if (v["values"]["version"].is_null()) {
        EXPECT_FALSE(version.has_value());
      } else {
        ASSERT_TRUE(version.has_value());
        EXPECT_EQ(*version, v["values"]["version"].get<std::string>());
      }
      continue;
    }
    CheckFeedback(kind, FrameOf(v["id"], v["data"]), v["values"]);
  }
  for (const char* k : {"arm_status", "end_pose", "joint_feedback", "gripper_feedback", "high_spd", "low_spd",
                        "motor_limit_feedback", "instruction_response", "crash_protection_feedback", "firmware"}) {
    EXPECT_EQ(kinds.count(k), 1u) << k;
  }
}

TEST(PiperSdkVectors, AbnormalDataFilterMatchesTheSdk) {
  REQUIRE_VECTORS();
  int dropped = 0, kept = 0;
  for (const json& v : Vectors()["filter"]) {
    const CanFrame f = FrameOf(v["id"], v["data"]);
    const bool accepted = v["accepted"];
    EXPECT_EQ(!IsAbnormalFeedback(f), accepted) << FrameToString(f);
    // ApplyFeedback drops exactly those frames.
    ArmState arm;
    ApplyFeedback(f, std::chrono::steady_clock::now(), &arm);
    EXPECT_EQ(arm.abnormal_frames, accepted ? 0 : 1) << FrameToString(f);
    (accepted ? kept : dropped)++;
  }
  EXPECT_GT(dropped, 10);
  EXPECT_GT(kept, 10);
}

}  // namespace
}  // namespace stwam::piper
