// The Piper CAN codec against byte strings worked out by hand from piper_sdk v0.6.1's layouts: ids,
// big-endian layouts, units, limits, negative values; round trips; rejection of malformed frames
// and out-of-range inputs. piper_sdk_vectors_test.cc checks the same codec against vectors
// generated from the SDK's own code.
#include "client/piper/piper_protocol.h"

#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "client/piper/can_bus.h"

namespace stwam::piper {
namespace {

constexpr double kHalfCount = 0.5e-3 * 3.14159265358979323846 / 180.0 + 1e-12;  // Half of 0.001 deg, in rad.

CanFrame F(uint32_t id, std::initializer_list<int> bytes) {
  CanFrame f;
  f.id = id;
  f.len = static_cast<uint8_t>(bytes.size());
  int i = 0;
  for (int b : bytes) f.data[i++] = static_cast<uint8_t>(b);
  return f;
}

#define EXPECT_FRAME(actual, expected) EXPECT_EQ(FrameToString(actual), FrameToString(expected))

TEST(PiperProtocol, UnitConversions) {
  EXPECT_EQ(RadToMilliDeg(M_PI / 2), 90000);
  EXPECT_EQ(RadToMilliDeg(-1.5), -85944);  // -85.94367 deg
  EXPECT_EQ(RadToMilliDeg(0.0), 0);
  EXPECT_EQ(MetersToMicro(0.07), 70000);
  EXPECT_EQ(MetersToMicro(-0.05), -50000);
  EXPECT_NEAR(MilliDegToRad(90000), M_PI / 2, 1e-12);
  EXPECT_NEAR(MicroToMeters(-50000), -0.05, 1e-12);
  EXPECT_THROW(RadToMilliDeg(std::nan("")), std::invalid_argument);
  EXPECT_THROW(RadToMilliDeg(1e9), std::invalid_argument);  // 5.7e13 counts: outside int32.
  EXPECT_THROW(MetersToMicro(INFINITY), std::invalid_argument);
}

TEST(PiperProtocol, EncodeCommandsByHand) {
  EXPECT_FRAME(EncodeMotorEnable({kAllMotors, true}), F(0x471, {0x07, 0x02, 0, 0, 0, 0, 0, 0}));
  EXPECT_FRAME(EncodeMotorEnable({3, false}), F(0x471, {0x03, 0x01, 0, 0, 0, 0, 0, 0}));
  EXPECT_FRAME(EncodeMotorEnable({0xFF, true}), F(0x471, {0xFF, 0x02, 0, 0, 0, 0, 0, 0}));

  MotionControl mc;  // CAN control, MOVE J, 50 %.
  EXPECT_FRAME(EncodeMotionControl(mc), F(0x151, {0x01, 0x01, 0x32, 0x00, 0x00, 0x00, 0, 0}));
  mc.speed_percent = 100;
  mc.install_pos = 0x01;
  EXPECT_FRAME(EncodeMotionControl(mc), F(0x151, {0x01, 0x01, 0x64, 0x00, 0x00, 0x01, 0, 0}));

  // J1 = +90 deg = 90000 = 0x00015F90; J2 = -45.5 deg = -45500 = 0xFFFF4E44.
  EXPECT_FRAME(EncodeJointPair(kIdJointTarget12, 0, M_PI / 2, -45.5 * M_PI / 180),
               F(0x155, {0x00, 0x01, 0x5f, 0x90, 0xff, 0xff, 0x4e, 0x44}));
  // The SDK limits: 2.6179 rad = 149995 (0x249EB), 3.14 = 179909 (0x2BEC5), -2.967 = -169997
  // (0xFFFD67F3), 1.745 = 99981 (0x1868D), -1.22 = -69901 (0xFFFEEEF3), 2.094 = 119977 (0x1D4A9).
  const JointLimits sdk;
  EXPECT_EQ(RadToMilliDeg(sdk.upper[0]), 149995);
  EXPECT_EQ(RadToMilliDeg(sdk.upper[5]), 120000);  // 2.09439 rad.
  const auto upper = EncodeJointTargets({2.6179, 3.14, -2.967, 1.745, -1.22, 2.094});
  EXPECT_FRAME(upper[0], F(0x155, {0x00, 0x02, 0x49, 0xeb, 0x00, 0x02, 0xbe, 0xc5}));
  EXPECT_FRAME(upper[1], F(0x156, {0xff, 0xfd, 0x67, 0xf3, 0x00, 0x01, 0x86, 0x8d}));
  EXPECT_FRAME(upper[2], F(0x157, {0xff, 0xfe, 0xee, 0xf3, 0x00, 0x01, 0xd4, 0xa9}));
  const auto lower = EncodeJointTargets({-2.618, 0.0, 0.0, -1.745, 1.22, -2.094});
  EXPECT_FRAME(lower[0], F(0x155, {0xff, 0xfd, 0xb6, 0x10, 0x00, 0x00, 0x00, 0x00}));
  EXPECT_FRAME(lower[1], F(0x156, {0x00, 0x00, 0x00, 0x00, 0xff, 0xfe, 0x79, 0x73}));
  EXPECT_FRAME(lower[2], F(0x157, {0x00, 0x01, 0x11, 0x0d, 0xff, 0xfe, 0x2b, 0x57}));
  // -1.5 rad = -85944 = 0xFFFEB048.
  EXPECT_FRAME(EncodeJointPair(kIdJointTarget12, 2, -1.5, 0.0),
               F(0x157, {0xff, 0xfe, 0xb0, 0x48, 0x00, 0x00, 0x00, 0x00}));

  // Gripper 50 mm = 50000 = 0xC350, effort 1000 = 0x03E8, enable.
  GripperCommand g;
  g.stroke_m = 0.05;
  EXPECT_FRAME(EncodeGripperCommand(g), F(0x159, {0x00, 0x00, 0xc3, 0x50, 0x03, 0xe8, 0x01, 0x00}));
  g.stroke_m = 0.07;  // The full stroke: 70000 = 0x11170.
  g.effort = 5000;    // 0x1388
  g.code = 0x03;
  g.set_zero = true;
  EXPECT_FRAME(EncodeGripperCommand(g), F(0x159, {0x00, 0x01, 0x11, 0x70, 0x13, 0x88, 0x03, 0xae}));

  EXPECT_FRAME(EncodeEmergency(EmergencyAction::kStop), F(0x150, {0x01, 0, 0, 0, 0, 0, 0, 0}));
  EXPECT_FRAME(EncodeEmergency(EmergencyAction::kReset), F(0x150, {0x02, 0, 0, 0, 0, 0, 0, 0}));
  MotionCtrl1 m1;
  m1.track = 0x03;
  m1.drag_teach = 0x07;
  EXPECT_FRAME(EncodeMotionCtrl1(m1), F(0x150, {0x00, 0x03, 0x07, 0, 0, 0, 0, 0}));
  EXPECT_FRAME(EncodeJointConfig(ClearJointErrors()), F(0x475, {0x07, 0x00, 0x00, 0x01, 0xf4, 0xae, 0, 0}));
  EXPECT_FRAME(EncodeFirmwareQuery(), F(0x4AF, {0x01, 0, 0, 0, 0, 0, 0, 0}));

  // End pose: x 0.1 m = 100000 (0x186A0), y -0.05 m = -50000 (0xFFFF3CB0), z 0.2 m = 200000
  // (0x30D40), rx -90 deg = -90000 (0xFFFEA070), ry 0, rz 180 deg = 180000 (0x2BF20).
  EndPose p{0.1, -0.05, 0.2, -M_PI / 2, 0.0, M_PI};
  const auto pose = EncodeEndPose(kIdEndPoseXY, p);
  EXPECT_FRAME(pose[0], F(0x152, {0x00, 0x01, 0x86, 0xa0, 0xff, 0xff, 0x3c, 0xb0}));
  EXPECT_FRAME(pose[1], F(0x153, {0x00, 0x03, 0x0d, 0x40, 0xff, 0xfe, 0xa0, 0x70}));
  EXPECT_FRAME(pose[2], F(0x154, {0x00, 0x00, 0x00, 0x00, 0x00, 0x02, 0xbf, 0x20}));
}

TEST(PiperProtocol, DecodeFeedbackByHand) {
  // Status: CAN mode, collision (0x07), MOVE J, moving, err_code 0x0104: byte 6 = 0x01 joint 1
  // angle limit, byte 7 = 0x04 joint 3 communication error.
  auto s = DecodeArmStatus(F(0x2A1, {0x01, 0x07, 0x01, 0x00, 0x01, 0x00, 0x01, 0x04}));
  ASSERT_TRUE(s.ok()) << s.status();
  EXPECT_EQ(s->ctrl_mode, 0x01);
  EXPECT_EQ(s->arm_status, kArmCollision);
  EXPECT_EQ(s->motion_status, 0x01);
  EXPECT_EQ(s->err_code, 0x0104);
  EXPECT_TRUE(IsFault(*s));
  const std::string d = DescribeArmStatus(*s);
  EXPECT_NE(d.find("collision"), std::string::npos) << d;
  EXPECT_NE(d.find("joint 1 angle limit"), std::string::npos) << d;
  EXPECT_NE(d.find("joint 3 communication error"), std::string::npos) << d;
  EXPECT_TRUE(AngleLimitError(*s, 1));
  EXPECT_FALSE(AngleLimitError(*s, 3));
  EXPECT_TRUE(CommunicationError(*s, 3));
  EXPECT_FALSE(CommunicationError(*s, 1));

  auto normal = DecodeArmStatus(F(0x2A1, {0x01, 0x00, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00}));
  ASSERT_TRUE(normal.ok());
  EXPECT_FALSE(IsFault(*normal));
  auto teach = DecodeArmStatus(F(0x2A1, {0x01, 0x0C, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00}));
  ASSERT_TRUE(teach.ok());
  EXPECT_FALSE(IsFault(*teach));  // Teach execute is a state, not a fault.
  auto estop = DecodeArmStatus(F(0x2A1, {0x01, 0x01, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00}));
  ASSERT_TRUE(estop.ok());
  EXPECT_TRUE(IsFault(*estop));
  auto limit_bit = DecodeArmStatus(F(0x2A1, {0x01, 0x00, 0x01, 0x00, 0x00, 0x00, 0x20, 0x00}));
  ASSERT_TRUE(limit_bit.ok());
  EXPECT_TRUE(IsFault(*limit_bit));  // Joint 6 angle limit with arm_status normal.
  EXPECT_TRUE(AngleLimitError(*limit_bit, 6));
  // A status value the SDK does not know is kept, is a fault, and its error bits still decode.
  auto unknown = DecodeArmStatus(F(0x2A1, {0x01, 0x20, 0x01, 0x00, 0x00, 0x00, 0x00, 0x02}));
  ASSERT_TRUE(unknown.ok()) << unknown.status();
  EXPECT_EQ(unknown->arm_status, 0x20);
  EXPECT_FALSE(IsKnownArmStatus(unknown->arm_status));
  EXPECT_TRUE(IsFault(*unknown));
  EXPECT_TRUE(CommunicationError(*unknown, 2));
  const std::string du = DescribeArmStatus(*unknown);
  EXPECT_NE(du.find("0x20 (unknown)"), std::string::npos) << du;
  EXPECT_NE(du.find("joint 2 communication error"), std::string::npos) << du;

  // Joint feedback J3 = -1.5 rad (0xFFFEB048), J4 = +90 deg.
  auto j = DecodeJointPair(kIdJointFeedback12, F(0x2A6, {0xff, 0xfe, 0xb0, 0x48, 0x00, 0x01, 0x5f, 0x90}));
  ASSERT_TRUE(j.ok()) << j.status();
  EXPECT_EQ(j->pair, 1);
  EXPECT_NEAR(j->first, -1.5, kHalfCount);
  EXPECT_NEAR(j->second, M_PI / 2, 1e-12);

  // Gripper 30 mm (0x7530), effort -100 (0xFF9C), enabled (bit 6).
  auto g = DecodeGripperFeedback(F(0x2A8, {0x00, 0x00, 0x75, 0x30, 0xff, 0x9c, 0x40, 0x00}));
  ASSERT_TRUE(g.ok());
  EXPECT_NEAR(g->stroke_m, 0.03, 1e-12);
  EXPECT_EQ(g->effort, -100);
  EXPECT_EQ(g->status, 0x40);

  // Motor 2 high speed: -1000 (0xFC18) = -1 rad/s, 500 (0x01F4) = 0.5 A, position 1234 (0x4D2).
  auto h = DecodeMotorHighSpeed(F(0x252, {0xfc, 0x18, 0x01, 0xf4, 0x00, 0x00, 0x04, 0xd2}));
  ASSERT_TRUE(h.ok());
  EXPECT_EQ(h->motor, 2);
  EXPECT_NEAR(h->speed_rad_s, -1.0, 1e-12);
  EXPECT_NEAR(h->current_a, 0.5, 1e-12);
  EXPECT_EQ(h->position_raw, 1234);

  // Motor 5 low speed: 24.0 V (0x00F0), driver 35 C, motor 30 C, enabled + over-current (0x44),
  // bus 300 mA (0x012C).
  auto l = DecodeMotorLowSpeed(F(0x265, {0x00, 0xf0, 0x00, 0x23, 0x1e, 0x44, 0x01, 0x2c}));
  ASSERT_TRUE(l.ok());
  EXPECT_EQ(l->motor, 5);
  EXPECT_EQ(l->voltage_dv, 240);
  EXPECT_EQ(l->driver_temp_c, 35);
  EXPECT_EQ(l->motor_temp_c, 30);
  EXPECT_TRUE(l->enabled());
  EXPECT_EQ(l->status & kMotorErrorBits, 0x04);
  EXPECT_EQ(l->bus_current_ma, 300);
  auto cold = DecodeMotorLowSpeed(F(0x261, {0x00, 0xf0, 0xff, 0xf6, 0xfb, 0x00, 0x00, 0x00}));
  ASSERT_TRUE(cold.ok());
  EXPECT_EQ(cold->driver_temp_c, -10);
  EXPECT_EQ(cold->motor_temp_c, -5);
  EXPECT_FALSE(cold->enabled());

  EndPose p;
  ASSERT_TRUE(
      DecodeEndPoseFrame(kIdEndPoseFeedbackXY, F(0x2A3, {0x00, 0x03, 0x0d, 0x40, 0xff, 0xfe, 0xa0, 0x70}), &p).ok());
  EXPECT_NEAR(p.z, 0.2, 1e-12);
  EXPECT_NEAR(p.rx, -M_PI / 2, 1e-12);
}

TEST(PiperProtocol, DecodeCommandsByHand) {
  auto e = DecodeMotorEnable(F(0x471, {0x07, 0x02, 0, 0, 0, 0, 0, 0}));
  ASSERT_TRUE(e.ok());
  EXPECT_EQ(e->motor, 7);
  EXPECT_TRUE(e->enable);
  auto m = DecodeMotionControl(F(0x151, {0x01, 0x01, 0x32, 0x00, 0x00, 0x00, 0, 0}));
  ASSERT_TRUE(m.ok());
  EXPECT_EQ(m->speed_percent, 50);
  auto g = DecodeGripperCommand(F(0x159, {0x00, 0x01, 0x11, 0x70, 0x13, 0x88, 0x03, 0xae}));
  ASSERT_TRUE(g.ok());
  EXPECT_NEAR(g->stroke_m, 0.07, 1e-12);
  EXPECT_EQ(g->effort, 5000);
  EXPECT_TRUE(g->set_zero);
  auto x = DecodeEmergency(F(0x150, {0x02, 0, 0, 0, 0, 0, 0, 0}));
  ASSERT_TRUE(x.ok());
  EXPECT_EQ(*x, EmergencyAction::kReset);
  auto m1 = DecodeMotionCtrl1(F(0x150, {0x00, 0x08, 0x01, 0, 0, 0, 0, 0}));
  ASSERT_TRUE(m1.ok());
  EXPECT_EQ(m1->track, 0x08);
  EXPECT_EQ(m1->drag_teach, 0x01);
  auto mit = DecodeMotionControl(F(0x151, {0x01, 0x01, 0x32, 0xff, 0x00, 0x00, 0, 0}));
  ASSERT_TRUE(mit.ok()) << mit.status();  // 0xFF: "invalid" mit mode, a value the SDK sends.
  EXPECT_EQ(mit->mit_mode, 0xFF);
}

TEST(PiperProtocol, RoundTrips) {
  std::mt19937 rng(7);
  const JointLimits lim;
  for (int it = 0; it < 200; ++it) {
    Joints q;
    for (int j = 0; j < 6; ++j) q[j] = std::uniform_real_distribution<double>(lim.lower[j] - 1, lim.upper[j] + 1)(rng);
    for (uint32_t base : {kIdJointTarget12, kIdJointFeedback12}) {
      const auto frames = base == kIdJointTarget12 ? EncodeJointTargets(q) : EncodeJointFeedback(q);
      for (int p = 0; p < 3; ++p) {
        EXPECT_EQ(frames[p].id, base + static_cast<uint32_t>(p));
        auto d = DecodeJointPair(base, frames[p]);
        ASSERT_TRUE(d.ok());
        EXPECT_EQ(d->pair, p);
        EXPECT_NEAR(d->first, q[2 * p], kHalfCount);
        EXPECT_NEAR(d->second, q[2 * p + 1], kHalfCount);
        // Decoding and re-encoding gives the same bytes.
        EXPECT_FRAME(EncodeJointPair(base, p, d->first, d->second), frames[p]);
      }
    }
    GripperCommand g;
    g.stroke_m = std::uniform_real_distribution<double>(0, 0.07)(rng);
    g.effort = static_cast<uint16_t>(rng() % 5001);
    g.code = static_cast<uint8_t>(rng() % 4);
    g.set_zero = rng() % 2;
    auto gd = DecodeGripperCommand(EncodeGripperCommand(g));
    ASSERT_TRUE(gd.ok());
    EXPECT_NEAR(gd->stroke_m, g.stroke_m, 0.5e-6 + 1e-12);
    EXPECT_EQ(gd->effort, g.effort);
    EXPECT_EQ(gd->code, g.code);
    EXPECT_EQ(gd->set_zero, g.set_zero);

    ArmStatus s;
    s.ctrl_mode = 1;
    s.arm_status = static_cast<uint8_t>(rng() % 16);
    s.motion_status = rng() % 2;
    s.trajectory_num = static_cast<uint8_t>(rng());
    s.err_code = static_cast<uint16_t>(rng());
    auto sd = DecodeArmStatus(EncodeArmStatus(s));
    ASSERT_TRUE(sd.ok());
    EXPECT_EQ(sd->arm_status, s.arm_status);
    EXPECT_EQ(sd->err_code, s.err_code);
    EXPECT_EQ(sd->trajectory_num, s.trajectory_num);

    MotorLowSpeed l;
    l.motor = 1 + static_cast<int>(rng() % 6);
    l.voltage_dv = static_cast<uint16_t>(rng());
    l.driver_temp_c = static_cast<int16_t>(rng());
    l.motor_temp_c = static_cast<int8_t>(rng());
    l.status = static_cast<uint8_t>(rng());
    l.bus_current_ma = static_cast<uint16_t>(rng());
    auto ld = DecodeMotorLowSpeed(EncodeMotorLowSpeed(l));
    ASSERT_TRUE(ld.ok());
    EXPECT_EQ(ld->motor, l.motor);
    EXPECT_EQ(ld->driver_temp_c, l.driver_temp_c);
    EXPECT_EQ(ld->motor_temp_c, l.motor_temp_c);
    EXPECT_EQ(ld->status, l.status);

    MotorHighSpeed h;
    h.motor = 1 + static_cast<int>(rng() % 6);
    h.speed_rad_s = std::uniform_real_distribution<double>(-30, 30)(rng);
    h.current_a = std::uniform_real_distribution<double>(-30, 30)(rng);
    h.position_raw = static_cast<int32_t>(rng());
    auto hd = DecodeMotorHighSpeed(EncodeMotorHighSpeed(h));
    ASSERT_TRUE(hd.ok());
    EXPECT_EQ(hd->motor, h.motor);
    EXPECT_NEAR(hd->speed_rad_s, h.speed_rad_s, 0.5e-3 + 1e-12);
    EXPECT_NEAR(hd->current_a, h.current_a, 0.5e-3 + 1e-12);
    EXPECT_EQ(hd->position_raw, h.position_raw);

    EndPose p{std::uniform_real_distribution<double>(-0.7, 0.7)(rng), -0.3, 0.45, 1.0, -2.0, 3.0};
    EndPose pd;
    for (const auto& f : EncodeEndPose(kIdEndPoseFeedbackXY, p))
      ASSERT_TRUE(DecodeEndPoseFrame(kIdEndPoseFeedbackXY, f, &pd).ok());
    EXPECT_NEAR(pd.x, p.x, 0.5e-6 + 1e-12);
    EXPECT_NEAR(pd.rz, p.rz, kHalfCount);
  }
  for (EmergencyAction a : {EmergencyAction::kNone, EmergencyAction::kStop, EmergencyAction::kReset}) {
    auto d = DecodeEmergency(EncodeEmergency(a));
    ASSERT_TRUE(d.ok());
    EXPECT_EQ(*d, a);
  }
  for (int motor : {1, 6, 7, 0xFF}) {
    for (bool en : {false, true}) {
      auto d = DecodeMotorEnable(EncodeMotorEnable({static_cast<uint8_t>(motor), en}));
      ASSERT_TRUE(d.ok());
      EXPECT_EQ(d->motor, motor);
      EXPECT_EQ(d->enable, en);
    }
  }
}

TEST(PiperProtocol, RejectsMalformedFrames) {
  auto bad = [](const absl::Status& st, const std::string& needle) {
    if (st.ok()) return ::testing::AssertionFailure() << "accepted";
    if (st.code() != absl::StatusCode::kInvalidArgument || st.message().find(needle) == absl::string_view::npos)
      return ::testing::AssertionFailure() << st;
    return ::testing::AssertionSuccess();
  };
  // Wrong length.
  EXPECT_TRUE(bad(DecodeArmStatus(F(0x2A1, {0x01, 0x00, 0x01, 0x00, 0x00, 0x00})).status(), "8 data bytes"));
  EXPECT_TRUE(bad(DecodeJointPair(kIdJointFeedback12, F(0x2A5, {0, 0, 0, 0})).status(), "8 data bytes"));
  // Wrong id.
  EXPECT_TRUE(bad(DecodeJointPair(kIdJointFeedback12, F(0x2A8, {0, 0, 0, 0, 0, 0, 0, 0})).status(), "expected id"));
  EXPECT_TRUE(bad(DecodeJointPair(kIdJointTarget12, F(0x2A5, {0, 0, 0, 0, 0, 0, 0, 0})).status(), "expected id"));
  EXPECT_TRUE(bad(DecodeMotorLowSpeed(F(0x267, {0, 0, 0, 0, 0, 0, 0, 0})).status(), "expected id"));
  EXPECT_TRUE(bad(DecodeMotorHighSpeed(F(0x250, {0, 0, 0, 0, 0, 0, 0, 0})).status(), "expected id"));
  EXPECT_TRUE(bad(DecodeGripperFeedback(F(0x159, {0, 0, 0, 0, 0, 0, 0, 0})).status(), "expected id"));
  // Bad enumerated values.
  EXPECT_TRUE(bad(DecodeMotorEnable(F(0x471, {0x07, 0x03, 0, 0, 0, 0, 0, 0})).status(), "enable code"));
  EXPECT_TRUE(bad(DecodeMotorEnable(F(0x471, {0x00, 0x02, 0, 0, 0, 0, 0, 0})).status(), "motor number"));
  EXPECT_TRUE(bad(DecodeMotionControl(F(0x151, {0x01, 0x01, 0x65, 0, 0, 0, 0, 0})).status(), "speed"));
  EXPECT_TRUE(bad(DecodeMotionControl(F(0x151, {0x01, 0x01, 0x32, 0x12, 0, 0, 0, 0})).status(), "mit mode"));
  EXPECT_TRUE(bad(DecodeMotionControl(F(0x151, {0x02, 0x01, 0x32, 0x00, 0, 0, 0, 0})).status(), "ctrl mode"));
  EXPECT_TRUE(bad(DecodeMotionControl(F(0x151, {0x01, 0x06, 0x32, 0x00, 0, 0, 0, 0})).status(), "move mode"));
  EXPECT_TRUE(DecodeMotionControl(F(0x151, {0x01, 0x05, 0x32, 0x00, 0, 0, 0, 0})).ok());  // MOVE CPV (V1.8-1).
  EXPECT_TRUE(bad(DecodeMotionControl(F(0x151, {0x01, 0x01, 0x32, 0x00, 0, 0x04, 0, 0})).status(), "install"));
  EXPECT_TRUE(bad(DecodeEmergency(F(0x150, {0x03, 0, 0, 0, 0, 0, 0, 0})).status(), "emergency code"));
  EXPECT_TRUE(bad(DecodeGripperCommand(F(0x159, {0, 0, 0, 0, 0x03, 0xe8, 0x01, 0x55})).status(), "set-zero"));
  EXPECT_TRUE(bad(DecodeGripperCommand(F(0x159, {0, 0, 0, 0, 0x03, 0xe8, 0x04, 0x00})).status(), "gripper code"));
  EXPECT_TRUE(bad(DecodeGripperCommand(F(0x159, {0, 0, 0, 0, 0x13, 0x89, 0x01, 0x00})).status(), "effort"));
  EXPECT_TRUE(bad(DecodeMotionCtrl1(F(0x150, {0x00, 0x09, 0, 0, 0, 0, 0, 0})).status(), "trajectory"));
  EXPECT_TRUE(bad(DecodeMotionCtrl1(F(0x150, {0x00, 0x00, 0x08, 0, 0, 0, 0, 0})).status(), "drag-teach"));
  EXPECT_TRUE(bad(DecodeJointConfig(F(0x475, {0x08, 0, 0, 0, 0, 0, 0, 0})).status(), "motor number"));
  EXPECT_TRUE(bad(DecodeJointConfig(F(0x475, {0x07, 0, 0, 0x01, 0xf5, 0xae, 0, 0})).status(), "acceleration"));
  EXPECT_TRUE(bad(DecodeJointConfig(F(0x475, {0x07, 0, 0, 0, 0, 0x01, 0, 0})).status(), "clear-error"));
  EXPECT_TRUE(
      bad(DecodeCrashProtection(kIdCrashProtectionFeedback, F(0x47B, {9, 0, 0, 0, 0, 0, 0, 0})).status(), "level"));
  // Out-of-range inputs to the encoders.
  EXPECT_THROW(EncodeMotorEnable({8, true}), std::invalid_argument);
  MotionControl mc;
  mc.speed_percent = 101;
  EXPECT_THROW(EncodeMotionControl(mc), std::invalid_argument);
  GripperCommand g;
  g.effort = 5001;
  EXPECT_THROW(EncodeGripperCommand(g), std::invalid_argument);
  EXPECT_THROW(EncodeJointTargets({0, NAN, 0, 0, 0, 0}), std::invalid_argument);
  EXPECT_THROW(EncodeJointPair(kIdJointTarget12, 3, 0, 0), std::invalid_argument);
  MotorHighSpeed h;
  h.speed_rad_s = 40;  // 40000 counts: outside int16.
  EXPECT_THROW(EncodeMotorHighSpeed(h), std::invalid_argument);
  JointConfig jc;
  jc.max_acc = 501;
  EXPECT_THROW(EncodeJointConfig(jc), std::invalid_argument);
  EXPECT_THROW(EncodeCrashProtection(kIdCrashProtectionConfig, {0, 0, 9, 0, 0, 0}), std::invalid_argument);
  MotionCtrl1 m1;
  m1.track = 9;
  EXPECT_THROW(EncodeMotionCtrl1(m1), std::invalid_argument);
}

TEST(PiperBus, InProcessBusDeliversInOrderToThePeer) {
  auto [a, b] = MakeInProcessBus();
  RecordingBus rec(a.get());
  for (int i = 0; i < 5; ++i) ASSERT_TRUE(rec.Send(EncodeMotorEnable({static_cast<uint8_t>(i + 1), true})).ok());
  for (int i = 0; i < 5; ++i) {
    auto f = b->Receive(std::chrono::milliseconds(100));
    ASSERT_TRUE(f.ok() && f->has_value());
    EXPECT_EQ((*f)->data[0], i + 1);
  }
  auto none = b->Receive(std::chrono::microseconds(0));
  ASSERT_TRUE(none.ok());
  EXPECT_FALSE(none->has_value());
  auto self = a->Receive(std::chrono::microseconds(0));  // The sender does not hear itself.
  ASSERT_TRUE(self.ok());
  EXPECT_FALSE(self->has_value());
  EXPECT_EQ(rec.sent().size(), 5u);
}

TEST(PiperBus, SocketCanMissingInterfaceIsNotFound) {
  auto bus = OpenSocketCan("stwamnocan9");
  ASSERT_FALSE(bus.ok());
  // Containers without PF_CAN fail earlier, in socket(): INTERNAL.
  EXPECT_TRUE(bus.status().code() == absl::StatusCode::kNotFound || bus.status().code() == absl::StatusCode::kInternal)
      << bus.status();
  EXPECT_FALSE(OpenSocketCan("").ok());
}

}  // namespace
}  // namespace stwam::piper
