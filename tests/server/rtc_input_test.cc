// DecodeRtc: the real-time-chunking fields of an ActRequest against the model's limits.
#include <gtest/gtest.h>

#include <cmath>
#include <string>

#include "server/observation.h"

namespace stwam::server {
namespace {

v1::RealTimeChunking Rtc(int prefix_steps, int delay, int execution_horizon, int action_dim = 7) {
  v1::RealTimeChunking r;
  for (int i = 0; i < prefix_steps * action_dim; ++i) r.add_prefix(0.01f * static_cast<float>(i));
  r.set_prefix_steps(prefix_steps);
  r.set_delay(delay);
  r.set_execution_horizon(execution_horizon);
  return r;
}

std::string Error(const v1::RealTimeChunking& r) {
  RtcInput out;
  const absl::Status st = DecodeRtc(r, PresetConfig("tiny"), &out);  // Horizon 32, 7 action dims.
  if (st.ok()) return "";
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument) << st;
  return std::string(st.message());
}

TEST(DecodeRtc, CopiesAValidRequest) {
  RtcInput out;
  ASSERT_TRUE(DecodeRtc(Rtc(24, 4, 8), PresetConfig("tiny"), &out).ok());
  EXPECT_EQ(out.prefix_steps, 24);
  EXPECT_EQ(out.delay, 4);
  EXPECT_EQ(out.execution_horizon, 8);
  ASSERT_EQ(out.prefix.size(), 24u * 7u);
  EXPECT_FLOAT_EQ(out.prefix[100], 1.0f);
  EXPECT_EQ(Error(Rtc(0, 0, 0)), "");     // d = 0: nothing frozen, plain guidance towards nothing.
  EXPECT_EQ(Error(Rtc(32, 16, 16)), "");  // The edge d = s = H - d.
}

TEST(DecodeRtc, ErrorsNameTheFieldAndTheLimit) {
  EXPECT_EQ(Error(Rtc(24, -1, 8)), "rtc.delay -1 must be >= 0");
  EXPECT_EQ(Error(Rtc(24, 9, 8)), "rtc.delay 9 must be <= rtc.execution_horizon 8");
  EXPECT_EQ(Error(Rtc(24, 4, 29)), "rtc.execution_horizon 29 must be <= action_horizon - rtc.delay = 28");
  EXPECT_EQ(Error(Rtc(3, 4, 8)), "rtc.prefix_steps 3 must be between rtc.delay = 4 and action_horizon = 32");
  EXPECT_EQ(Error(Rtc(33, 4, 8)), "rtc.prefix_steps 33 must be between rtc.delay = 4 and action_horizon = 32");
  auto r = Rtc(24, 4, 8);
  r.mutable_prefix()->RemoveLast();
  EXPECT_EQ(Error(r), "rtc.prefix has 167 values; rtc.prefix_steps x action_dim = 168");
  r = Rtc(24, 4, 8);
  r.set_prefix(5, INFINITY);
  EXPECT_EQ(Error(r), "rtc.prefix[5] is not finite; all values must be");
}

}  // namespace
}  // namespace stwam::server
