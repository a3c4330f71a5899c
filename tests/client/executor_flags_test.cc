// ExecutorOptions from the shared chunk-execution flags: defaults, values and the errors.
#include "client/executor_flags.h"

#include <gtest/gtest.h>

#include <string>

#include "absl/flags/declare.h"
#include "absl/flags/flag.h"
#include "absl/flags/reflection.h"

ABSL_DECLARE_FLAG(int, replan_steps);
ABSL_DECLARE_FLAG(bool, prefetch);
ABSL_DECLARE_FLAG(int, prefetch_lead);
ABSL_DECLARE_FLAG(std::string, aggregation);
ABSL_DECLARE_FLAG(double, average_decay);
ABSL_DECLARE_FLAG(bool, rtc);
ABSL_DECLARE_FLAG(bool, track_delay);

namespace stwam::client {
namespace {

class ExecutorFlags : public ::testing::Test {
  absl::FlagSaver saver_;  // Every test starts from the flags' defaults.
};

TEST_F(ExecutorFlags, DefaultsAreThePlainSchedule) {
  auto o = ExecutorOptionsFromFlags(20.0);
  ASSERT_TRUE(o.ok()) << o.status();
  EXPECT_EQ(o->replan_steps, 0);
  EXPECT_FALSE(o->prefetch);
  EXPECT_EQ(o->prefetch_lead, 2);
  EXPECT_EQ(o->aggregation, Aggregation::kLatest);
  EXPECT_FALSE(o->rtc);
  EXPECT_FALSE(o->track_delay);
  EXPECT_DOUBLE_EQ(o->control_hz, 20.0);
}

TEST_F(ExecutorFlags, ValuesAndAnUnknownAggregation) {
  absl::SetFlag(&FLAGS_replan_steps, 12);
  absl::SetFlag(&FLAGS_prefetch, true);
  absl::SetFlag(&FLAGS_prefetch_lead, 5);
  absl::SetFlag(&FLAGS_aggregation, "average");
  absl::SetFlag(&FLAGS_average_decay, 0.25);
  absl::SetFlag(&FLAGS_rtc, true);
  absl::SetFlag(&FLAGS_track_delay, true);
  auto o = ExecutorOptionsFromFlags(30.0);
  ASSERT_TRUE(o.ok()) << o.status();
  EXPECT_EQ(o->replan_steps, 12);
  EXPECT_TRUE(o->prefetch);
  EXPECT_EQ(o->prefetch_lead, 5);
  EXPECT_EQ(o->aggregation, Aggregation::kAverage);
  EXPECT_DOUBLE_EQ(o->average_decay, 0.25);
  EXPECT_TRUE(o->rtc);
  EXPECT_TRUE(o->track_delay);
  EXPECT_DOUBLE_EQ(o->control_hz, 30.0);
  absl::SetFlag(&FLAGS_aggregation, "median");
  auto bad = ExecutorOptionsFromFlags(20.0);
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(bad.status().message(), "unknown aggregation 'median' (known: latest, average)");
}

}  // namespace
}  // namespace stwam::client
