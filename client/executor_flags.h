// The chunk-execution flags of the client binaries that drive a robot (stwam-sim, stwam-piper),
// defined once here, and the ExecutorOptions they make:
//   --replan_steps   query every N control steps (0: the server's recommendation)
//   --prefetch       query the next chunk before the current one runs out; --prefetch_lead=L steps early
//   --aggregation    overlapping chunks: latest or average (--average_decay)
//   --rtc            real-time chunking of prefetched queries
//   --track_delay    the prefetch lead follows the observed delay
// A binary has these flags when it links stwam_executor_flags (see chunk_executor.h for their meaning).
#pragma once

#include "absl/status/statusor.h"
#include "client/chunk_executor.h"

namespace stwam::client {

// ExecutorOptions from the parsed flags, with `control_hz` (the robot's control rate) for
// --track_delay. INVALID_ARGUMENT for an unknown --aggregation; the executor's constructor checks the
// rest. Reads process-wide flags: call after ParseFlags.
absl::StatusOr<ExecutorOptions> ExecutorOptionsFromFlags(double control_hz);

}  // namespace stwam::client
