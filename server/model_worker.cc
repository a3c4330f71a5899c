#include "server/model_worker.h"

#include <algorithm>

namespace stwam::server {

absl::Status WarmUp(ModelWorker& worker, int max_batch_size) {
  const ModelConfig& c = worker.config();
  auto text = worker.EncodeInstruction("warm up");
  if (!text.ok()) return text.status();
  const std::vector<float> image(static_cast<size_t>(3) * c.image_height * c.image_width, 0.0f);
  const std::vector<float> state(static_cast<size_t>(c.state_dim), 0.0f);
  auto latents = worker.EncodeFrames({&image});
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
    auto out = worker.Act(batch);
    if (!out.ok()) return out.status();
  }
  return absl::OkStatus();
}

}  // namespace stwam::server
