// The model as the server sees it: plain buffers in and out, no torch types. A backend owns no
// thread; the DynamicBatcher calls it from one worker thread per backend. One implementation wraps
// stwam::Policy (policy_backend.cc, the only server file that includes LibTorch); unit tests use
// small doubles.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "model/config.h"
#include "model/stage_timings.h"
#include "server/frame_history.h"

namespace stwam {
struct TextContext;
}

namespace stwam::server {

// One query of a batch. Pointers stay valid for the duration of the call.
struct QueryInput {
  const std::vector<float>* image = nullptr;  // [3, H, W] composite in [-1, 1], row-major.
  const std::vector<float>* state = nullptr;  // [state_dim], raw.
  // One latent per history offset, oldest first; nullptr = use the current frame for that slot.
  std::vector<std::shared_ptr<const Latent>> history;
  std::shared_ptr<const TextContext> text;
  uint64_t noise_seed = 0;
};

struct QueryOutput {
  std::vector<float> actions;             // [horizon, action_dim], row-major, un-normalized.
  std::shared_ptr<const Latent> current;  // The current frame's DINO latent, kept as history.
};

struct BatchOutput {
  std::vector<QueryOutput> outputs;  // One per query, in order.
  StageTimings timings;              // total: the whole call, including any extra history encode.
};

// One loaded model on one device.
class ModelBackend {
 public:
  virtual ~ModelBackend() = default;

  virtual const ModelConfig& config() const = 0;
  // E.g. "cpu float32", for logs and PolicyInfo.
  virtual std::string device() const = 0;
  virtual std::string dtype() const = 0;

  // Encodes an instruction. Thread-safe; INVALID_ARGUMENT for unusable text, INTERNAL otherwise.
  virtual absl::StatusOr<std::shared_ptr<const TextContext>> EncodeInstruction(const std::string& instruction) = 0;

  // DINO latents of history frames, one per image. Not thread-safe: one EncodeFrames or Act at a time.
  virtual absl::StatusOr<std::vector<std::shared_ptr<const Latent>>> EncodeFrames(
      const std::vector<const std::vector<float>*>& images) = 0;

  // Runs a batch of independent queries. Not thread-safe: one EncodeFrames or Act at a time.
  virtual absl::StatusOr<BatchOutput> Act(const std::vector<QueryInput>& batch) = 0;
};

// Runs dummy queries at batch sizes 1 and `max_batch_size` (and a history encode) so the first real
// request does not pay for lazy initialization. Returns the first error.
absl::Status WarmUp(ModelBackend& backend, int max_batch_size);

// Fault injection for tests (--debug_fail_every_n_batches): forwards to `inner`, except that every
// `every_n`th Act call throws std::runtime_error, as a model that breaks mid-batch would. The
// batcher must turn that into INTERNAL for that batch only.
std::unique_ptr<ModelBackend> WithInjectedFaults(std::unique_ptr<ModelBackend> inner, int every_n);

}  // namespace stwam::server
