#include "server/dynamic_batcher.h"

#include <algorithm>
#include <exception>
#include <string>

namespace stwam::server {

namespace {

double SecondsSince(Clock::time_point t, Clock::time_point now) {
  return std::chrono::duration<double>(now - t).count();
}

}  // namespace

DynamicBatcher::DynamicBatcher(std::vector<ModelBackend*> backends, BatchingOptions options,
                               SchedulerObserver* observer)
    : policy_(options), observer_(observer) {
  for (ModelBackend* b : backends) threads_.emplace_back([this, b] { WorkerLoop(b); });
}

DynamicBatcher::~DynamicBatcher() { Stop(); }

absl::Status DynamicBatcher::Enqueue(std::unique_ptr<QueryRequest> request) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_) return absl::UnavailableError("the server is shutting down");
    if (threads_.empty()) return absl::UnavailableError("the batcher has no model backend");
    if (queries_.size() >= policy_.options().max_queue_size) {
      return absl::ResourceExhaustedError("query queue is full (" + std::to_string(queries_.size()) +
                                          " waiting); retry later");
    }
    request->enqueue_time = Clock::now();
    Key key{policy_.DueTime(*request), next_seq_++};
    queries_.emplace(key, std::move(request));
    ReportDepthLocked();
  }
  cv_.notify_one();
  return absl::OkStatus();
}

absl::Status DynamicBatcher::EnqueueFrames(std::vector<FrameRequest> frames) {
  if (frames.empty()) return absl::OkStatus();
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (stopping_) return absl::UnavailableError("the server is shutting down");
    if (threads_.empty()) return absl::UnavailableError("the batcher has no model backend");
    for (auto& f : frames) frames_.push_back(std::move(f));
  }
  cv_.notify_one();
  return absl::OkStatus();
}

void DynamicBatcher::Stop() {
  std::vector<std::thread> threads;
  {
    std::lock_guard<std::mutex> lock(mu_);
    stopping_ = true;
    threads.swap(threads_);
  }
  cv_.notify_all();
  for (auto& t : threads) t.join();
}

size_t DynamicBatcher::queue_depth() const {
  std::lock_guard<std::mutex> lock(mu_);
  return queries_.size();
}

void DynamicBatcher::ReportDepthLocked() {
  if (observer_) observer_->OnQueueDepth(queries_.size());
}

void DynamicBatcher::WorkerLoop(ModelBackend* backend) {
  const size_t max_batch = static_cast<size_t>(policy_.options().max_batch_size);
  std::unique_lock<std::mutex> lock(mu_);
  for (;;) {
    if (!frames_.empty()) {
      // History first: a query enqueued after these frames may read them.
      std::vector<FrameRequest> frames;
      while (!frames_.empty() && frames.size() < max_batch) {
        frames.push_back(std::move(frames_.front()));
        frames_.pop_front();
      }
      lock.unlock();
      RunFrames(backend, std::move(frames));
      lock.lock();
      continue;
    }
    if (!queries_.empty()) {
      const auto now = Clock::now();
      // Drop cancelled and expired queries first so they neither run nor count towards a batch.
      std::vector<std::pair<std::unique_ptr<QueryRequest>, absl::Status>> dropped;
      for (auto it = queries_.begin(); it != queries_.end();) {
        absl::Status why;
        if (BatchPolicy::ShouldDrop(*it->second, now, &why)) {
          dropped.emplace_back(std::move(it->second), why);
          it = queries_.erase(it);
        } else {
          ++it;
        }
      }
      if (!dropped.empty()) {
        ReportDepthLocked();
        lock.unlock();
        for (auto& [req, why] : dropped) {
          if (req->current) req->current->SetFailed();
          req->on_done(why);
        }
        lock.lock();
        continue;
      }
      Clock::time_point oldest = Clock::time_point::max();
      for (const auto& [key, req] : queries_) oldest = std::min(oldest, req->enqueue_time);
      const auto dispatch_at = stopping_ ? now : policy_.DispatchTime(queries_.size(), oldest);
      if (now < dispatch_at) {
        cv_.wait_until(lock, dispatch_at);
        continue;
      }
      std::vector<std::unique_ptr<QueryRequest>> batch;
      while (!queries_.empty() && batch.size() < max_batch) {
        batch.push_back(std::move(queries_.begin()->second));
        queries_.erase(queries_.begin());
      }
      ReportDepthLocked();
      lock.unlock();
      RunQueries(backend, std::move(batch));
      lock.lock();
      continue;
    }
    if (stopping_) return;
    cv_.wait(lock);
  }
}

void DynamicBatcher::RunFrames(ModelBackend* backend, std::vector<FrameRequest> frames) {
  const auto start = Clock::now();
  std::vector<const std::vector<float>*> images;
  images.reserve(frames.size());
  for (const auto& f : frames) images.push_back(&f.image);
  absl::StatusOr<std::vector<std::shared_ptr<const Latent>>> latents;
  try {
    latents = backend->EncodeFrames(images);
  } catch (const std::exception& e) {
    latents = absl::InternalError(std::string("history encoding threw: ") + e.what());
  }
  if (latents.ok() && latents->size() != frames.size()) {
    latents = absl::InternalError("history encoder returned the wrong number of latents");
  }
  for (size_t i = 0; i < frames.size(); ++i) {
    if (latents.ok() && (*latents)[i]) {
      frames[i].slot->SetReady((*latents)[i]);
    } else {
      frames[i].slot->SetFailed();
    }
  }
  if (observer_) observer_->OnFramesEncoded(static_cast<int>(frames.size()), SecondsSince(start, Clock::now()));
}

bool DynamicBatcher::TryRun(ModelBackend* backend, std::vector<std::unique_ptr<QueryRequest>>& batch,
                            absl::Status* error) {
  const auto start = Clock::now();
  std::vector<QueryInput> inputs(batch.size());
  std::vector<std::vector<int64_t>> used_steps(batch.size());
  for (size_t i = 0; i < batch.size(); ++i) {
    QueryRequest& r = *batch[i];
    QueryInput& in = inputs[i];
    in.image = &r.image;
    in.state = &r.state;
    in.text = r.text;
    in.noise_seed = r.noise_seed;
    in.history.reserve(r.history.size());
    // A history frame is normally ready by now (frames run first); with several backends another
    // one may still be encoding it. A failed frame falls back to the current frame.
    for (const auto& slot : r.history) {
      in.history.push_back(slot ? slot->Wait() : nullptr);
      used_steps[i].push_back(in.history.back() ? slot->step() : r.step);
    }
  }
  absl::StatusOr<BatchOutput> out;
  try {
    out = backend->Act(inputs);
  } catch (const std::exception& e) {
    out = absl::InternalError(std::string("model call threw: ") + e.what());
  }
  if (out.ok() && out->outputs.size() != batch.size()) {
    out = absl::InternalError("model returned " + std::to_string(out->outputs.size()) + " results for a batch of " +
                              std::to_string(batch.size()));
  }
  if (!out.ok()) {
    *error = out.status();
    return false;
  }
  if (observer_) {
    observer_->OnBatch(static_cast<int>(batch.size()), out->timings);
    for (const auto& r : batch) observer_->OnQueueWait(SecondsSince(r->enqueue_time, start));
  }
  for (size_t i = 0; i < batch.size(); ++i) {
    QueryRequest& r = *batch[i];
    QueryOutput& o = out->outputs[i];
    if (r.current) {
      if (o.current) {
        r.current->SetReady(std::move(o.current));
      } else {
        r.current->SetFailed();
      }
    }
    QueryResult result;
    result.actions = std::move(o.actions);
    result.timings = out->timings;
    result.queue_ms = 1e3 * SecondsSince(r.enqueue_time, start);
    result.batch_size = static_cast<int>(batch.size());
    result.history_steps = std::move(used_steps[i]);
    r.on_done(std::move(result));
  }
  return true;
}

void DynamicBatcher::RunQueries(ModelBackend* backend, std::vector<std::unique_ptr<QueryRequest>> batch) {
  absl::Status error;
  if (TryRun(backend, batch, &error)) return;
  if (batch.size() > 1) {
    // One bad query must not fail its batch mates: rerun each alone so only it gets the error.
    for (auto& r : batch) {
      std::vector<std::unique_ptr<QueryRequest>> single;
      single.push_back(std::move(r));
      absl::Status e;
      if (!TryRun(backend, single, &e)) {
        if (single[0]->current) single[0]->current->SetFailed();
        single[0]->on_done(e);
      }
    }
    return;
  }
  if (batch[0]->current) batch[0]->current->SetFailed();
  batch[0]->on_done(error);
}

}  // namespace stwam::server
