#include "server/model_backend.h"

#include <algorithm>
#include <stdexcept>

namespace stwam::server {

namespace {

class FaultInjectingBackend final : public ModelBackend {
 public:
  FaultInjectingBackend(std::unique_ptr<ModelBackend> inner, int every_n)
      : inner_(std::move(inner)), every_n_(every_n) {}

  const ModelConfig& config() const override { return inner_->config(); }
  std::string device() const override { return inner_->device(); }
  std::string dtype() const override { return inner_->dtype(); }
  absl::StatusOr<std::shared_ptr<const TextContext>> EncodeInstruction(const std::string& instruction) override {
    return inner_->EncodeInstruction(instruction);
  }
  absl::StatusOr<std::vector<std::shared_ptr<const Latent>>> EncodeFrames(
      const std::vector<const std::vector<float>*>& images) override {
    return inner_->EncodeFrames(images);
  }
  absl::StatusOr<BatchOutput> Act(const std::vector<QueryInput>& batch) override {
    if (++calls_ % every_n_ == 0) {
      throw std::runtime_error("injected model fault in call " + std::to_string(calls_) +
                               " (--debug_fail_every_n_batches=" + std::to_string(every_n_) + ")");
    }
    return inner_->Act(batch);
  }

 private:
  std::unique_ptr<ModelBackend> inner_;
  const int every_n_;
  int64_t calls_ = 0;  // Act is called from one thread at a time.
};

}  // namespace

std::unique_ptr<ModelBackend> WithInjectedFaults(std::unique_ptr<ModelBackend> inner, int every_n) {
  if (every_n <= 0) return inner;
  return std::make_unique<FaultInjectingBackend>(std::move(inner), every_n);
}

absl::Status WarmUp(ModelBackend& backend, int max_batch_size) {
  const ModelConfig& c = backend.config();
  auto text = backend.EncodeInstruction("warm up");
  if (!text.ok()) return text.status();
  const std::vector<float> image(static_cast<size_t>(3) * c.image_height * c.image_width, 0.0f);
  const std::vector<float> state(static_cast<size_t>(c.state_dim), 0.0f);
  auto latents = backend.EncodeFrames({&image});
  if (!latents.ok()) return latents.status();
  // Batch 1 without history (first step of an episode), then a full batch with history.
  for (int b : {1, std::max(1, max_batch_size)}) {
    std::vector<QueryInput> batch(static_cast<size_t>(b));
    for (auto& q : batch) {
      q.image = &image;
      q.state = &state;
      q.text = *text;
      q.history.assign(c.history_offsets.size(), b == 1 ? nullptr : (*latents)[0]);
    }
    auto out = backend.Act(batch);
    if (!out.ok()) return out.status();
  }
  return absl::OkStatus();
}

}  // namespace stwam::server
