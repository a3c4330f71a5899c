#include "client/executor_flags.h"

#include <string>

#include "absl/flags/flag.h"

ABSL_FLAG(int, replan_steps, 0, "query every N control steps (0: the server's recommendation)");
ABSL_FLAG(bool, prefetch, false, "query the next chunk before the current one runs out");
ABSL_FLAG(int, prefetch_lead, 2, "with --prefetch: steps before the replan point the query is sent");
ABSL_FLAG(std::string, aggregation, "latest", "overlapping chunks: latest or average (temporal ensembling)");
ABSL_FLAG(double, average_decay, 0.0, "with --aggregation=average: weight exp(-decay * age)");
ABSL_FLAG(bool, rtc, false,
          "real-time chunking (with --prefetch, latest aggregation): each prefetched query carries the executing "
          "chunk's remaining actions, delay = the lead, execution horizon = replan steps");
ABSL_FLAG(bool, track_delay, false,
          "with --prefetch: the lead follows the observed delay, the largest round trip of the last 8 queries in "
          "control steps");

namespace stwam::client {

absl::StatusOr<ExecutorOptions> ExecutorOptionsFromFlags(double control_hz) {
  ExecutorOptions o;
  o.replan_steps = absl::GetFlag(FLAGS_replan_steps);
  o.prefetch = absl::GetFlag(FLAGS_prefetch);
  o.prefetch_lead = absl::GetFlag(FLAGS_prefetch_lead);
  o.average_decay = absl::GetFlag(FLAGS_average_decay);
  o.rtc = absl::GetFlag(FLAGS_rtc);
  o.track_delay = absl::GetFlag(FLAGS_track_delay);
  o.control_hz = control_hz;
  absl::StatusOr<Aggregation> aggregation = ParseAggregation(absl::GetFlag(FLAGS_aggregation));
  if (!aggregation.ok()) return aggregation.status();
  o.aggregation = *aggregation;
  return o;
}

}  // namespace stwam::client
