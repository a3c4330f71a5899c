#include "server/metrics.h"

#include <prometheus/counter.h>
#include <prometheus/gauge.h>
#include <prometheus/histogram.h>
#include <prometheus/registry.h>
#include <prometheus/text_serializer.h>

namespace stwam::server {

namespace {

const prometheus::Histogram::BucketBoundaries& DurationBuckets() {
  static const prometheus::Histogram::BucketBoundaries kBuckets = {0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1,
                                                                   0.2,   0.5,   1.0,   2.0,  5.0,  10.0};
  return kBuckets;
}

}  // namespace

std::string StatusCodeName(absl::StatusCode code) {
  switch (code) {
    case absl::StatusCode::kOk:
      return "OK";
    case absl::StatusCode::kCancelled:
      return "CANCELLED";
    case absl::StatusCode::kUnknown:
      return "UNKNOWN";
    case absl::StatusCode::kInvalidArgument:
      return "INVALID_ARGUMENT";
    case absl::StatusCode::kDeadlineExceeded:
      return "DEADLINE_EXCEEDED";
    case absl::StatusCode::kNotFound:
      return "NOT_FOUND";
    case absl::StatusCode::kAlreadyExists:
      return "ALREADY_EXISTS";
    case absl::StatusCode::kPermissionDenied:
      return "PERMISSION_DENIED";
    case absl::StatusCode::kResourceExhausted:
      return "RESOURCE_EXHAUSTED";
    case absl::StatusCode::kFailedPrecondition:
      return "FAILED_PRECONDITION";
    case absl::StatusCode::kAborted:
      return "ABORTED";
    case absl::StatusCode::kOutOfRange:
      return "OUT_OF_RANGE";
    case absl::StatusCode::kUnimplemented:
      return "UNIMPLEMENTED";
    case absl::StatusCode::kInternal:
      return "INTERNAL";
    case absl::StatusCode::kUnavailable:
      return "UNAVAILABLE";
    case absl::StatusCode::kDataLoss:
      return "DATA_LOSS";
    case absl::StatusCode::kUnauthenticated:
      return "UNAUTHENTICATED";
    default:
      return "CODE_" + std::to_string(static_cast<int>(code));
  }
}

Metrics::Metrics() : registry_(std::make_shared<prometheus::Registry>()) {
  auto& reg = *registry_;
  request_duration_ = &prometheus::BuildHistogram()
                           .Name("stwam_request_duration_seconds")
                           .Help("Server-side RPC duration by method and status code")
                           .Register(reg);
  requests_total_ =
      &prometheus::BuildCounter().Name("stwam_requests_total").Help("RPCs by method and status code").Register(reg);
  inference_duration_ = &prometheus::BuildHistogram()
                             .Name("stwam_inference_duration_seconds")
                             .Help("Model call duration per stage (total = the whole batched call)")
                             .Register(reg);
  queue_duration_ = &prometheus::BuildHistogram()
                         .Name("stwam_queue_duration_seconds")
                         .Help("Time a query waited in the batcher queue")
                         .Register(reg)
                         .Add({}, DurationBuckets());
  batch_size_ = &prometheus::BuildHistogram()
                     .Name("stwam_batch_size")
                     .Help("Queries per model call")
                     .Register(reg)
                     .Add({}, prometheus::Histogram::BucketBoundaries{1, 2, 4, 8, 16, 32, 64, 128});
  history_duration_ = &prometheus::BuildHistogram()
                           .Name("stwam_history_encode_duration_seconds")
                           .Help("Duration of one batched history-frame encode")
                           .Register(reg)
                           .Add({}, DurationBuckets());
  frames_total_ = &prometheus::BuildCounter()
                       .Name("stwam_frames_total")
                       .Help("Observation frames accepted (history pushes and Act observations)")
                       .Register(reg)
                       .Add({});
  sessions_active_ =
      &prometheus::BuildGauge().Name("stwam_sessions_active").Help("Open sessions").Register(reg).Add({});
  queue_depth_ =
      &prometheus::BuildGauge().Name("stwam_queue_depth").Help("Queries waiting in the batcher").Register(reg).Add({});
  model_ready_ = &prometheus::BuildGauge()
                      .Name("stwam_model_ready")
                      .Help("1 once the model is loaded and warmed up, 0 before and while draining")
                      .Register(reg)
                      .Add({});
  stream_queued_ = &prometheus::BuildGauge()
                        .Name("stwam_stream_queued_responses")
                        .Help("StreamSession answers queued for clients that have not read them yet (all streams)")
                        .Register(reg)
                        .Add({});
  // Pre-create the per-stage series so a scrape before the first query already lists them.
  for (const char* stage : {"vae", "dino", "vlm", "cair", "prefill", "denoise", "total"}) {
    inference_duration_->Add({{"stage", stage}}, DurationBuckets());
  }
}

Metrics::~Metrics() = default;

void Metrics::ObserveRequest(const std::string& rpc, absl::StatusCode code, double seconds) {
  const std::string c = StatusCodeName(code);
  request_duration_->Add({{"rpc", rpc}, {"code", c}}, DurationBuckets()).Observe(seconds);
  requests_total_->Add({{"rpc", rpc}, {"code", c}}).Increment();
}

void Metrics::AddFrames(int count) { frames_total_->Increment(count); }
void Metrics::SetSessionsActive(size_t count) { sessions_active_->Set(static_cast<double>(count)); }
void Metrics::SetModelReady(bool ready) { model_ready_->Set(ready ? 1 : 0); }
void Metrics::AddStreamQueued(int delta) { stream_queued_->Increment(delta); }
void Metrics::OnQueueDepth(size_t depth) { queue_depth_->Set(static_cast<double>(depth)); }
void Metrics::OnQueueWait(double seconds) { queue_duration_->Observe(seconds); }
void Metrics::OnFramesEncoded(int count, double seconds) { history_duration_->Observe(seconds); }

void Metrics::OnBatch(int size, const StageTimings& t) {
  batch_size_->Observe(size);
  const std::pair<const char*, double> stages[] = {{"vae", t.vae},    {"dino", t.dino},       {"vlm", t.vlm},
                                                   {"cair", t.cair},  {"prefill", t.prefill}, {"denoise", t.denoise},
                                                   {"total", t.total}};
  for (const auto& [stage, ms] : stages) {
    inference_duration_->Add({{"stage", stage}}, DurationBuckets()).Observe(ms / 1e3);
  }
}

std::string Metrics::Serialize() const { return prometheus::TextSerializer().Serialize(registry_->Collect()); }

}  // namespace stwam::server
