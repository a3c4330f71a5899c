#include "client/chunk_executor.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <stdexcept>
#include <string>
#include <thread>

#include "client/policy_client.h"

namespace stwam::client {

namespace {

class UnarySource : public ChunkSource {
 public:
  explicit UnarySource(Session* s) : s_(s) {}
  absl::Status PushFrames(const std::vector<v1::Observation>& frames) override {
    return s_->PushFrames(frames).status();
  }
  std::future<absl::StatusOr<v1::ActionChunk>> ActAsync(const v1::Observation& observation,
                                                        const v1::RealTimeChunking* rtc) override {
    std::optional<v1::RealTimeChunking> copy;
    if (rtc) copy = *rtc;
    return std::async(std::launch::async, [s = s_, observation, copy = std::move(copy)] {
      return s->Act(observation, copy ? &*copy : nullptr);
    });
  }

 private:
  Session* s_;
};

class StreamSource : public ChunkSource {
 public:
  explicit StreamSource(SessionStream* s) : s_(s) {}
  absl::Status PushFrames(const std::vector<v1::Observation>& frames) override {
    // Collect the acks that have arrived; report the first error.
    while (!acks_.empty() && acks_.front().wait_for(std::chrono::seconds(0)) == std::future_status::ready) {
      auto r = acks_.front().get();
      acks_.pop_front();
      if (!r.ok()) return r.status();
    }
    acks_.push_back(s_->SendFrames(frames));
    return absl::OkStatus();
  }
  std::future<absl::StatusOr<v1::ActionChunk>> ActAsync(const v1::Observation& observation,
                                                        const v1::RealTimeChunking* rtc) override {
    return s_->SendAct(observation, rtc);
  }

 private:
  SessionStream* s_;
  std::deque<std::future<absl::StatusOr<v1::PushFramesResponse>>> acks_;
};

class DelayedSource : public ChunkSource {
 public:
  DelayedSource(ChunkSource* inner, int extra_latency_ms) : inner_(inner), extra_(extra_latency_ms) {}
  absl::Status PushFrames(const std::vector<v1::Observation>& frames) override { return inner_->PushFrames(frames); }
  std::future<absl::StatusOr<v1::ActionChunk>> ActAsync(const v1::Observation& observation,
                                                        const v1::RealTimeChunking* rtc) override {
    return std::async(std::launch::async, [f = inner_->ActAsync(observation, rtc), extra = extra_]() mutable {
      auto chunk = f.get();
      std::this_thread::sleep_for(std::chrono::milliseconds(extra));
      return chunk;
    });
  }

 private:
  ChunkSource* inner_;
  int extra_;
};

}  // namespace

std::unique_ptr<ChunkSource> MakeDelayedSource(ChunkSource* inner, int extra_latency_ms) {
  if (extra_latency_ms < 0) throw std::invalid_argument("MakeDelayedSource: extra_latency_ms must be >= 0");
  return std::make_unique<DelayedSource>(inner, extra_latency_ms);
}

std::unique_ptr<ChunkSource> MakeUnarySource(Session* session) { return std::make_unique<UnarySource>(session); }
std::unique_ptr<ChunkSource> MakeStreamSource(SessionStream* stream) { return std::make_unique<StreamSource>(stream); }

absl::StatusOr<Aggregation> ParseAggregation(const std::string& name) {
  if (name == "latest") return Aggregation::kLatest;
  if (name == "average") return Aggregation::kAverage;
  return absl::InvalidArgumentError("unknown aggregation '" + name + "' (known: latest, average)");
}

ChunkExecutor::ChunkExecutor(ChunkSource* source, int action_dim, int horizon, int default_replan_steps,
                             const ExecutorOptions& options)
    : source_(source),
      action_dim_(action_dim),
      horizon_(horizon),
      replan_(options.replan_steps > 0 ? options.replan_steps : default_replan_steps),
      options_(options) {
  if (action_dim_ <= 0 || horizon_ <= 0)
    throw std::invalid_argument("ChunkExecutor: action_dim and horizon must be > 0");
  if (replan_ <= 0 || replan_ > horizon_) {
    throw std::invalid_argument("ChunkExecutor: replan_steps " + std::to_string(replan_) + " must be in 1.." +
                                std::to_string(horizon_) + " (the chunk horizon)");
  }
  if (options_.prefetch) {
    const int lead = options_.prefetch_lead;
    if (lead < 1 || lead >= replan_ || replan_ + lead > horizon_) {
      throw std::invalid_argument("ChunkExecutor: prefetch_lead " + std::to_string(lead) +
                                  " needs 1 <= lead < replan_steps (" + std::to_string(replan_) +
                                  ") and replan_steps + lead <= horizon (" + std::to_string(horizon_) + ")");
    }
  }
  if (!(options_.average_decay >= 0)) throw std::invalid_argument("ChunkExecutor: average_decay must be >= 0");
  if (options_.rtc && (!options_.prefetch || options_.aggregation != Aggregation::kLatest)) {
    throw std::invalid_argument("ChunkExecutor: rtc needs prefetch and the latest aggregation");
  }
  if (options_.track_delay && (!options_.prefetch || !(options_.control_hz > 0) || options_.delay_window < 1)) {
    throw std::invalid_argument("ChunkExecutor: track_delay needs prefetch, control_hz > 0 and delay_window >= 1");
  }
}

ChunkExecutor::~ChunkExecutor() {
  if (pending_) pending_->wait();
}

void ChunkExecutor::Reset() {
  if (pending_) {
    pending_->wait();
    pending_.reset();
  }
  stats_.frames_dropped += static_cast<int64_t>(deferred_.size());
  deferred_.clear();
  chunks_.clear();
  next_step_ = 0;
  next_replan_ = 0;
  for (int i = 0; i < 2; ++i) {
    prev_action_[i].clear();
    prev_source_[i] = -1;
  }
}

int ChunkExecutor::Lead() const {
  if (!options_.track_delay || delays_.empty()) return options_.prefetch_lead;
  const int observed = *std::max_element(delays_.begin(), delays_.end());
  return std::clamp(observed, 1, std::min(replan_ - 1, horizon_ - replan_));
}

void ChunkExecutor::RecordDelay(std::chrono::steady_clock::time_point sent) {
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - sent).count();
  delays_.push_back(static_cast<int>(std::ceil(seconds * options_.control_hz)));
  while (static_cast<int>(delays_.size()) > options_.delay_window) delays_.pop_front();
}

std::optional<v1::RealTimeChunking> ChunkExecutor::RtcFor(int64_t t, int64_t active_from) const {
  if (!options_.rtc || chunks_.empty()) return std::nullopt;
  const Chunk& c = chunks_.back();
  const int64_t offset = t - c.step, steps = horizon_ - offset;
  if (offset < 0 || steps < active_from - t) return std::nullopt;  // It cannot cover the delay.
  v1::RealTimeChunking rtc;
  rtc.mutable_prefix()->Add(c.actions.begin() + offset * action_dim_, c.actions.end());
  rtc.set_prefix_steps(static_cast<int32_t>(steps));
  rtc.set_delay(static_cast<int32_t>(active_from - t));
  rtc.set_execution_horizon(replan_);
  return rtc;
}

void ChunkExecutor::RecordJerk(const std::vector<float>& action, int64_t source) {
  if (!prev_action_[1].empty()) {
    double sum = 0;
    for (size_t d = 0; d < action.size(); ++d) {
      sum += std::abs(static_cast<double>(action[d]) - 2.0 * prev_action_[0][d] + prev_action_[1][d]);
    }
    const double jerk = sum / static_cast<double>(action.size());
    if (source != prev_source_[0] || source != prev_source_[1]) {
      stats_.boundary_jerk_sum += jerk;
      stats_.boundary_jerk_steps++;
    } else {
      stats_.within_jerk_sum += jerk;
      stats_.within_jerk_steps++;
    }
  }
  prev_action_[1] = std::move(prev_action_[0]);
  prev_source_[1] = prev_source_[0];
  prev_action_[0] = action;
  prev_source_[0] = source;
}

absl::Status ChunkExecutor::Accept(absl::StatusOr<v1::ActionChunk> chunk, int64_t query_step, int64_t active_from) {
  if (!chunk.ok()) return chunk.status();
  if (chunk->step() != query_step || chunk->horizon() != horizon_ || chunk->action_dim() != action_dim_ ||
      chunk->actions_size() != horizon_ * action_dim_) {
    return absl::InternalError("chunk for step " + std::to_string(query_step) + " has step " +
                               std::to_string(chunk->step()) + ", horizon " + std::to_string(chunk->horizon()) +
                               ", action_dim " + std::to_string(chunk->action_dim()) + " and " +
                               std::to_string(chunk->actions_size()) + " values; want horizon " +
                               std::to_string(horizon_) + ", action_dim " + std::to_string(action_dim_));
  }
  Chunk c;
  c.step = query_step;
  c.active_from = active_from;
  c.actions.assign(chunk->actions().begin(), chunk->actions().end());
  if (options_.aggregation == Aggregation::kLatest) {
    // Older chunks can never win again.
    chunks_.clear();
  }
  chunks_.push_back(std::move(c));
  return absl::OkStatus();
}

absl::Status ChunkExecutor::Push(const v1::Observation& observation) {
  if (!options_.push_history) return absl::OkStatus();
  if (pending_) {
    deferred_.push_back(observation);
    return absl::OkStatus();
  }
  absl::Status st = source_->PushFrames({observation});
  if (st.ok()) stats_.frames_pushed++;
  return st;
}

absl::Status ChunkExecutor::FlushDeferred() {
  if (deferred_.empty()) return absl::OkStatus();
  std::vector<v1::Observation> frames;
  frames.swap(deferred_);
  absl::Status st = source_->PushFrames(frames);
  if (st.ok()) stats_.frames_pushed += static_cast<int64_t>(frames.size());
  return st;
}

absl::Status ChunkExecutor::Replan(const v1::Observation& observation, bool* queried) {
  const int64_t t = observation.step();
  using Clock = std::chrono::steady_clock;
  if (!options_.prefetch || t == 0) {
    if (t != next_replan_) return absl::OkStatus();
    stats_.queries++;
    *queried = true;
    const auto sent = Clock::now();
    auto chunk = source_->ActAsync(observation, nullptr).get();
    stats_.wait_s += std::chrono::duration<double>(Clock::now() - sent).count();
    if (options_.track_delay) RecordDelay(sent);
    if (absl::Status st = Accept(std::move(chunk), t, t); !st.ok()) return st;
    next_replan_ = t + replan_;
    return absl::OkStatus();
  }
  if (!pending_ && t >= next_replan_ - Lead()) {
    stats_.queries++;
    *queried = true;
    const std::optional<v1::RealTimeChunking> rtc = RtcFor(t, next_replan_);
    pending_sent_ = Clock::now();
    pending_ = source_->ActAsync(observation, rtc ? &*rtc : nullptr);
    pending_step_ = t;
    pending_active_ = next_replan_;
    stats_.last_lead = static_cast<int>(next_replan_ - t);
    stats_.prefetches++;
    stats_.lead_sum += stats_.last_lead;
  }
  if (!pending_ || t < pending_active_) return absl::OkStatus();
  bool ready = pending_->wait_for(std::chrono::seconds(0)) == std::future_status::ready;
  if (!ready && t == pending_active_) stats_.late_prefetches++;
  bool covered = false;
  for (const auto& c : chunks_) covered |= c.step + horizon_ > t;
  if (!ready && (options_.wait_for_prefetch || !covered)) {
    pending_->wait();
    // The robot stood still for the part of the round trip that the steps executed meanwhile did not
    // cover at control_hz. A real-time loop measures that as its own wait; a simulation that runs
    // those steps faster than real time would otherwise count the whole round trip.
    const double round_trip = std::chrono::duration<double>(Clock::now() - pending_sent_).count();
    const double covered_s =
        options_.control_hz > 0 ? static_cast<double>(t - pending_step_) / options_.control_hz : 0.0;
    stats_.wait_s += std::max(0.0, round_trip - covered_s);
    ready = true;
  }
  if (!ready) return absl::OkStatus();
  if (options_.track_delay) RecordDelay(pending_sent_);
  auto result = pending_->get();
  pending_.reset();
  if (absl::Status st = Accept(std::move(result), pending_step_, t); !st.ok()) return st;
  next_replan_ = t + replan_;
  return FlushDeferred();
}

absl::StatusOr<std::vector<float>> ChunkExecutor::Step(const v1::Observation& observation) {
  const int64_t t = observation.step();
  if (t != next_step_) {
    return absl::InvalidArgumentError("ChunkExecutor: observation step " + std::to_string(t) + ", expected " +
                                      std::to_string(next_step_));
  }
  bool queried = false;
  if (absl::Status st = Replan(observation, &queried); !st.ok()) return st;

  // Chunks that no longer cover t are done.
  while (!chunks_.empty() && chunks_.front().step + horizon_ <= t) chunks_.pop_front();
  std::vector<float> action(static_cast<size_t>(action_dim_), 0.0f);
  double total = 0;
  int64_t newest = -1;
  for (auto it = chunks_.rbegin(); it != chunks_.rend(); ++it) {
    if (it->active_from > t || it->step > t) continue;
    const double w = options_.aggregation == Aggregation::kAverage
                         ? std::exp(-options_.average_decay * static_cast<double>(t - it->step))
                         : 1.0;
    const float* a = it->actions.data() + (t - it->step) * action_dim_;
    for (int d = 0; d < action_dim_; ++d) action[static_cast<size_t>(d)] += static_cast<float>(w * a[d]);
    total += w;
    newest = std::max(newest, it->step);
    if (!it->used) {
      it->used = true;
      stats_.chunks_executed++;
    }
    if (options_.aggregation == Aggregation::kLatest) break;
  }
  if (total <= 0) {
    return absl::InternalError("ChunkExecutor: no chunk covers step " + std::to_string(t));
  }
  for (auto& v : action) v = static_cast<float>(v / total);
  RecordJerk(action, newest);

  if (!queried) {
    if (absl::Status st = Push(observation); !st.ok()) return st;
  }
  stats_.steps++;
  next_step_++;
  return action;
}

}  // namespace stwam::client
