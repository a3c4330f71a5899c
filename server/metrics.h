// Prometheus metrics of the server (names as in the operator docs):
//   stwam_request_duration_seconds{rpc,code}  histogram   stwam_requests_total{rpc,code}  counter
//   stwam_queue_duration_seconds              histogram   stwam_frames_total              counter
//   stwam_inference_duration_seconds{stage}   histogram   stwam_sessions_active           gauge
//   stwam_batch_size                          histogram   stwam_queue_depth               gauge
//   stwam_history_encode_duration_seconds     histogram   stwam_model_ready               gauge
//   stwam_stream_queued_responses             gauge (answers waiting for StreamSession clients to read them)
// Duration buckets span 1 ms to 10 s. The exposer (HTTP /metrics) is created by the binary.
#pragma once

#include <memory>
#include <string>

#include "absl/status/status.h"
#include "server/scheduler.h"

namespace prometheus {
class Registry;
class Counter;
class Gauge;
class Histogram;
template <typename T>
class Family;
}  // namespace prometheus

namespace stwam::server {

// Thread-safe.
class Metrics final : public SchedulerObserver {
 public:
  Metrics();
  ~Metrics() override;

  std::shared_ptr<prometheus::Registry> registry() const { return registry_; }

  // One finished RPC (a stream message counts under rpc "StreamSession/<kind>").
  void ObserveRequest(const std::string& rpc, absl::StatusCode code, double seconds);
  void AddFrames(int count);
  void SetSessionsActive(size_t count);
  void SetModelReady(bool ready);
  // `delta` responses were queued for (+) or handed to (-) a StreamSession writer.
  void AddStreamQueued(int delta);

  // SchedulerObserver.
  void OnQueueDepth(size_t depth) override;
  void OnQueueWait(double seconds) override;
  void OnBatch(int size, const StageTimings& timings) override;
  void OnFramesEncoded(int count, double seconds) override;

  // The text exposition of all metrics (what /metrics serves).
  std::string Serialize() const;

 private:
  std::shared_ptr<prometheus::Registry> registry_;
  prometheus::Family<prometheus::Histogram>* request_duration_;
  prometheus::Family<prometheus::Counter>* requests_total_;
  prometheus::Family<prometheus::Histogram>* inference_duration_;
  prometheus::Histogram* queue_duration_;
  prometheus::Histogram* batch_size_;
  prometheus::Histogram* history_duration_;
  prometheus::Counter* frames_total_;
  prometheus::Gauge* sessions_active_;
  prometheus::Gauge* queue_depth_;
  prometheus::Gauge* model_ready_;
  prometheus::Gauge* stream_queued_;
};

// "OK", "INVALID_ARGUMENT", ... (the gRPC spelling).
std::string StatusCodeName(absl::StatusCode code);

}  // namespace stwam::server
