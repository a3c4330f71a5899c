// Action-chunk execution: turns one observation per control step into one action per step,
// querying the policy every `replan_steps` and pushing every other observation as history.
//
// Schedule (N = replan_steps, H = the chunk horizon, L = prefetch_lead):
//   - Without prefetch, queries go out at steps 0, N, 2N, ... with that step's observation and
//     block; the chunk answering step q supplies actions for steps q .. q+H-1 (action 0 is for q).
//   - With prefetch, the first query (step 0) blocks; afterwards the query for the replan point
//     r = kN is sent asynchronously at step r - L with that step's observation, and its chunk takes
//     over at step r, skipping its first L actions (they are in the past by then: this compensates
//     the query latency). Steps r-L+1 .. r-1 keep executing the current chunk while the query is
//     in flight. If the chunk has not arrived by step r the executor waits for it
//     (wait_for_prefetch, deterministic) or, when that is off and the current chunk still covers
//     step r, goes on with the current chunk and switches when the new one is there.
//     Requires 1 <= L < N and N + L <= H. With track_delay the lead follows the observed delay:
//     the largest ceil(round trip x control_hz) of the last delay_window queries, kept within
//     those limits (prefetch_lead until the first measurement).
//   - With rtc (real-time chunking; prefetch and kLatest), each prefetched query also carries the
//     executing chunk's actions from its own step on as RealTimeChunking.prefix, delay = L (the steps
//     that run before the new chunk takes over) and execution_horizon = N. The server returns a chunk
//     whose first L actions are those actions and whose next ones continue them smoothly.
//   - Every observation that is not a query's observation is pushed as a history frame
//     (push_history), so the server sees one frame per control step. Frames observed while a
//     prefetched query is in flight are held back and pushed in one PushFrames right after its
//     chunk arrives: a unary Act running on another thread could otherwise reach the server after
//     a later frame and be refused as a step going backwards. The next query needs them only as
//     history, so nothing is lost; Reset() drops frames still held (stats.frames_dropped).
// Aggregation of overlapping actions (a step covered by several received chunks that have taken
// over):
//   - kLatest: the newest chunk's action.
//   - kAverage: the weighted mean over those chunks, weight exp(-average_decay * age) with
//     age = t - chunk.step (0 decay = plain mean; > 0 favours the newer predictions), in the manner
//     of ACT's temporal ensembling. Every dimension, the gripper included, is averaged.
#pragma once

#include <chrono>
#include <cstdint>
#include <deque>
#include <future>
#include <memory>
#include <optional>
#include <vector>

#include "absl/status/statusor.h"
#include "stwam/v1/policy.pb.h"

namespace stwam::client {

namespace v1 = ::stwam::v1;

class Session;
class SessionStream;

// Where chunks come from. ActAsync must be callable while a PushFrames runs on another thread.
class ChunkSource {
 public:
  virtual ~ChunkSource() = default;
  virtual absl::Status PushFrames(const std::vector<v1::Observation>& frames) = 0;
  // `rtc`: nullptr for plain sampling; the source copies it before returning.
  virtual std::future<absl::StatusOr<v1::ActionChunk>> ActAsync(const v1::Observation& observation,
                                                                const v1::RealTimeChunking* rtc) = 0;
};

// Unary Act/PushFrames of `session` (not owned); ActAsync runs Act on a helper thread.
std::unique_ptr<ChunkSource> MakeUnarySource(Session* session);
// The StreamSession RPC (not owned); history frames are sent without waiting for their acks, whose
// errors surface at the next PushFrames or query.
std::unique_ptr<ChunkSource> MakeStreamSource(SessionStream* stream);

// Forwards to `inner` (not owned), delivering each chunk `extra_latency_ms` after it arrived: a
// remote GPU emulated on a local server. Frames pass straight through.
std::unique_ptr<ChunkSource> MakeDelayedSource(ChunkSource* inner, int extra_latency_ms);

enum class Aggregation { kLatest, kAverage };
// "latest" / "average"; INVALID_ARGUMENT otherwise.
absl::StatusOr<Aggregation> ParseAggregation(const std::string& name);

struct ExecutorOptions {
  int replan_steps = 0;  // 0: PolicyInfo.replan_steps.
  bool prefetch = false;
  int prefetch_lead = 1;
  bool wait_for_prefetch = true;
  Aggregation aggregation = Aggregation::kLatest;
  double average_decay = 0.0;
  bool push_history = true;
  bool rtc = false;          // Real-time chunking (needs prefetch and kLatest).
  bool track_delay = false;  // Prefetch lead from the observed delay (needs prefetch).
  double control_hz = 20.0;  // Converts round trips to control steps for track_delay.
  int delay_window = 8;      // Queries over which track_delay takes the maximum.
};

struct ExecutorStats {
  int64_t steps = 0;
  int64_t queries = 0;          // Act calls.
  int64_t chunks_executed = 0;  // Chunks that supplied at least one executed action.
  int64_t frames_pushed = 0;    // History frames (non-query observations).
  int64_t late_prefetches = 0;  // Prefetched chunks not there at their replan point.
  int64_t frames_dropped = 0;   // Held-back frames dropped by Reset().
  // Time the robot stood still waiting for a chunk: a blocking query's round trip, and the part of
  // a late prefetch's round trip not covered by the steps executed meanwhile (at control_hz).
  double wait_s = 0;
  int last_lead = 0;  // Lead of the latest prefetched query, in control steps.
  // Prefetched queries and the sum of their leads (with rtc, their delays d), in control steps.
  int64_t prefetches = 0, lead_sum = 0;
  // Jerk: mean over action dimensions of |a[t] - 2 a[t-1] + a[t-2]|, summed over executed steps
  // whose three actions came from more than one chunk (boundary) or from one (within).
  double boundary_jerk_sum = 0, within_jerk_sum = 0;
  int64_t boundary_jerk_steps = 0, within_jerk_steps = 0;

  double BoundaryJerk() const { return boundary_jerk_steps ? boundary_jerk_sum / boundary_jerk_steps : 0.0; }
  double WithinJerk() const { return within_jerk_steps ? within_jerk_sum / within_jerk_steps : 0.0; }
  double MeanLead() const { return prefetches ? static_cast<double>(lead_sum) / static_cast<double>(prefetches) : 0.0; }
};

// Not thread-safe: one control loop drives it.
class ChunkExecutor {
 public:
  // `source` must outlive the executor. `horizon` and `action_dim` come from PolicyInfo; a
  // replan_steps of 0 takes `default_replan_steps`. Throws std::invalid_argument when the options
  // break the constraints above.
  ChunkExecutor(ChunkSource* source, int action_dim, int horizon, int default_replan_steps,
                const ExecutorOptions& options);
  ~ChunkExecutor();

  // Starts a new episode: forgets all chunks (waits for and drops an in-flight prefetch); the next
  // Step must be step 0. Stats are kept (see ResetStats).
  void Reset();
  void ResetStats() { stats_ = {}; }

  // The action for observation.step(), which must be 0, 1, 2, ... in turn (INVALID_ARGUMENT
  // otherwise). Errors of the source are returned as they are; a chunk with the wrong step,
  // horizon or action_dim is INTERNAL.
  absl::StatusOr<std::vector<float>> Step(const v1::Observation& observation);

  int replan_steps() const { return replan_; }
  const ExecutorStats& stats() const { return stats_; }

 private:
  struct Chunk {
    int64_t step = 0;         // The observation step it answers.
    int64_t active_from = 0;  // First step at which it takes part.
    std::vector<float> actions;
    bool used = false;
  };
  absl::Status Accept(absl::StatusOr<v1::ActionChunk> chunk, int64_t query_step, int64_t active_from);
  absl::Status Push(const v1::Observation& observation);
  absl::Status FlushDeferred();
  // Sends the query due at observation.step() and takes a chunk that is due; sets *queried when
  // the observation went out with a query.
  absl::Status Replan(const v1::Observation& observation, bool* queried);
  int Lead() const;
  void RecordDelay(std::chrono::steady_clock::time_point sent);
  std::optional<v1::RealTimeChunking> RtcFor(int64_t t, int64_t active_from) const;
  void RecordJerk(const std::vector<float>& action, int64_t source);

  ChunkSource* source_;
  int action_dim_, horizon_, replan_;
  ExecutorOptions options_;
  std::deque<Chunk> chunks_;
  std::optional<std::future<absl::StatusOr<v1::ActionChunk>>> pending_;
  int64_t pending_step_ = -1, pending_active_ = -1;
  std::chrono::steady_clock::time_point pending_sent_{};
  std::deque<int> delays_;             // Observed delays in control steps, newest last.
  std::vector<float> prev_action_[2];  // a[t-1], a[t-2] and the chunks they came from.
  int64_t prev_source_[2] = {-1, -1};
  std::vector<v1::Observation> deferred_;
  int64_t next_step_ = 0;
  int64_t next_replan_ = 0;  // Step at which the next chunk takes over.
  ExecutorStats stats_;
};

}  // namespace stwam::client
