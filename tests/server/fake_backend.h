// A ModelBackend double for scheduler and service unit tests: deterministic outputs computed from
// the inputs, an event log, and a gate that holds the next model call until released.
#pragma once

#include <condition_variable>
#include <mutex>
#include <string>
#include <vector>

#include "server/model_backend.h"

namespace stwam::server::testing {

class FakeBackend : public ModelBackend {
 public:
  FakeBackend() : config_(PresetConfig("tiny")) {}

  const ModelConfig& config() const override { return config_; }
  std::string device() const override { return "fake"; }
  std::string dtype() const override { return "float32"; }

  absl::StatusOr<std::shared_ptr<const TextContext>> EncodeInstruction(const std::string&) override {
    return std::shared_ptr<const TextContext>();
  }

  // Latent of a frame: {image[0]}.
  absl::StatusOr<std::vector<std::shared_ptr<const Latent>>> EncodeFrames(
      const std::vector<const std::vector<float>*>& images) override {
    std::vector<std::shared_ptr<const Latent>> out;
    for (const auto* im : images) out.push_back(std::make_shared<Latent>(Latent{(*im)[0]}));
    Log("frames:" + std::to_string(images.size()));
    return out;
  }

  // actions[k] = state[0] + 1000 * sum of history latents (current frame = image[0]) + seed; a
  // query whose state[0] is 666 makes the whole call fail.
  absl::StatusOr<BatchOutput> Act(const std::vector<QueryInput>& batch) override {
    {
      std::unique_lock<std::mutex> lock(mu_);
      batch_sizes_.push_back(static_cast<int>(batch.size()));
      for (const auto& q : batch) order_.push_back((*q.state)[0]);
      events_.push_back("act:" + std::to_string(batch.size()));
      if (block_next_) {
        blocked_ = true;
        cv_.notify_all();
        cv_.wait(lock, [&] { return !block_next_; });
        blocked_ = false;
      }
    }
    BatchOutput out;
    for (const auto& q : batch) {
      if ((*q.state)[0] == 666.0f) return absl::InvalidArgumentError("query has the poison state");
      float h = 0;
      for (const auto& l : q.history) h += l ? (*l)[0] : (*q.image)[0];
      QueryOutput o;
      o.actions.assign(static_cast<size_t>(config_.action_horizon * config_.action_dim),
                       (*q.state)[0] + 1000 * h + static_cast<float>(q.noise_seed));
      o.current = std::make_shared<Latent>(Latent{(*q.image)[0]});
      out.outputs.push_back(std::move(o));
    }
    out.timings.total = 1;
    return out;
  }

  void BlockNext() {
    std::lock_guard<std::mutex> lock(mu_);
    block_next_ = true;
  }
  void WaitUntilBlocked() {
    std::unique_lock<std::mutex> lock(mu_);
    cv_.wait(lock, [&] { return blocked_; });
  }
  void Release() {
    {
      std::lock_guard<std::mutex> lock(mu_);
      block_next_ = false;
    }
    cv_.notify_all();
  }

  std::vector<int> batch_sizes() {
    std::lock_guard<std::mutex> lock(mu_);
    return batch_sizes_;
  }
  std::vector<float> order() {
    std::lock_guard<std::mutex> lock(mu_);
    return order_;
  }
  std::vector<std::string> events() {
    std::lock_guard<std::mutex> lock(mu_);
    return events_;
  }

 private:
  void Log(const std::string& e) {
    std::lock_guard<std::mutex> lock(mu_);
    events_.push_back(e);
  }

  ModelConfig config_;
  std::mutex mu_;
  std::condition_variable cv_;
  bool block_next_ = false, blocked_ = false;
  std::vector<int> batch_sizes_;
  std::vector<float> order_;
  std::vector<std::string> events_;
};

}  // namespace stwam::server::testing
