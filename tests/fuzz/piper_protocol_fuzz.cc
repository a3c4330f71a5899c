// Fuzzes the Piper CAN frame decoders (client/piper/piper_protocol.h). The input is a sequence of
// 11-byte frames: id (2 bytes, big-endian), length byte, 8 data bytes. Every frame goes through
// every Decode* function (each must reject foreign ids and bad lengths with INVALID_ARGUMENT). A
// frame that decodes must encode back to the same bytes in every position its layout defines, and
// the encoder must accept what the decoder produced (the simulated arm re-encodes decoded frames).
#include <cstddef>
#include <cstdint>
#include <string>

#include "client/piper/piper_protocol.h"
#include "fuzz/fuzz_util.h"

namespace stwam::piper {
namespace {

// The frame's bytes [0, n) equal `want`'s, and its id and length too.
void SameBytes(const CanFrame& got, const CanFrame& want, int n, const char* what) {
  bool same = got.id == want.id && got.len == want.len;
  for (int i = 0; i < n; ++i) same = same && got.data[i] == want.data[i];
  FUZZ_CHECK(same, "%s: decoded %s re-encodes as %s", what, FrameToString(want).c_str(), FrameToString(got).c_str());
}

template <typename T>
bool Rejects(const absl::StatusOr<T>& r, const char* what) {
  if (r.ok()) return false;
  FUZZ_CHECK(r.status().code() == absl::StatusCode::kInvalidArgument, "%s: %s", what, r.status().ToString().c_str());
  return true;
}

void DecodeAll(const CanFrame& f) {
  (void)FrameToString(f);
  FUZZ_CHECK(f == f, "frame unequal to itself");

  if (auto m = DecodeMotorEnable(f); !Rejects(m, "motor enable"))
    SameBytes(EncodeMotorEnable(*m), f, 2, "motor enable");
  if (auto m = DecodeMotionControl(f); !Rejects(m, "motion control"))
    SameBytes(EncodeMotionControl(*m), f, 6, "motion control");
  for (uint32_t base : {kIdJointTarget12, kIdJointFeedback12}) {
    if (auto p = DecodeJointPair(base, f); !Rejects(p, "joint pair")) {
      FUZZ_CHECK(p->pair >= 0 && p->pair <= 2, "pair %d", p->pair);
      SameBytes(EncodeJointPair(base, p->pair, p->first, p->second), f, 8, "joint pair");
    }
  }
  for (uint32_t base : {kIdEndPoseXY, kIdEndPoseFeedbackXY}) {
    EndPose pose;
    const absl::Status st = DecodeEndPoseFrame(base, f, &pose);
    if (st.ok()) {
      SameBytes(EncodeEndPose(base, pose)[f.id - base], f, 8, "end pose");
    } else {
      FUZZ_CHECK(st.code() == absl::StatusCode::kInvalidArgument, "end pose: %s", st.ToString().c_str());
    }
  }
  if (auto g = DecodeGripperCommand(f); !Rejects(g, "gripper command"))
    SameBytes(EncodeGripperCommand(*g), f, 8, "gripper command");
  if (auto e = DecodeEmergency(f); !Rejects(e, "emergency")) SameBytes(EncodeEmergency(*e), f, 1, "emergency");
  if (auto m = DecodeMotionCtrl1(f); !Rejects(m, "motion control 1"))
    SameBytes(EncodeMotionCtrl1(*m), f, 3, "motion control 1");
  if (auto c = DecodeJointConfig(f); !Rejects(c, "joint config"))
    SameBytes(EncodeJointConfig(*c), f, 6, "joint config");
  if (auto q = DecodeMotorLimitQuery(f); !Rejects(q, "motor limit query"))
    SameBytes(EncodeMotorLimitQuery(*q), f, 2, "motor limit query");
  if (auto p = DecodeParamEnquiry(f); !Rejects(p, "parameter enquiry"))
    SameBytes(EncodeParamEnquiry(*p), f, 5, "parameter enquiry");
  for (uint32_t id : {kIdCrashProtectionConfig, kIdCrashProtectionFeedback}) {
    if (auto c = DecodeCrashProtection(id, f); !Rejects(c, "collision protection"))
      SameBytes(EncodeCrashProtection(id, *c), f, 6, "collision protection");
  }
  if (auto m = DecodeMotorLimits(f); !Rejects(m, "motor limits"))
    SameBytes(EncodeMotorLimits(*m), f, 7, "motor limits");
  if (auto r = DecodeInstructionResponse(f); !Rejects(r, "instruction response"))
    SameBytes(EncodeInstructionResponse(*r), f, 2, "instruction response");
  (void)IsAbnormalFeedback(f);
  if (auto s = DecodeArmStatus(f); !Rejects(s, "arm status")) {
    SameBytes(EncodeArmStatus(*s), f, 8, "arm status");
    (void)IsFault(*s);
    (void)DescribeArmStatus(*s);
  }
  if (auto g = DecodeGripperFeedback(f); !Rejects(g, "gripper feedback"))
    SameBytes(EncodeGripperFeedback(*g), f, 7, "gripper feedback");
  if (auto m = DecodeMotorHighSpeed(f); !Rejects(m, "motor high speed"))
    SameBytes(EncodeMotorHighSpeed(*m), f, 8, "motor high speed");
  if (auto m = DecodeMotorLowSpeed(f); !Rejects(m, "motor low speed"))
    SameBytes(EncodeMotorLowSpeed(*m), f, 8, "motor low speed");
}

}  // namespace
}  // namespace stwam::piper

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  for (size_t at = 0; at + 11 <= size; at += 11) {
    stwam::piper::CanFrame f;
    f.id = (uint32_t{data[at]} << 8) | data[at + 1];
    f.len = data[at + 2];
    for (int i = 0; i < 8; ++i) f.data[i] = data[at + 3 + i];
    stwam::piper::DecodeAll(f);
  }
  return 0;
}
