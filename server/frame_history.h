// Per-session observation history: DINO latents of past frames keyed by control step, and the rules
// that pick the frames a query at step t sees. Torch-free; latents are opaque float buffers.
//
// Rules (also the API contract of PushFrames/Act):
//   - Steps are >= 0 and never go backwards within an episode: a step below the latest step is
//     rejected with FAILED_PRECONDITION.
//   - A step equal to the latest step replaces that frame (idempotent retry; an Act at the step of a
//     pushed frame supersedes it with the Act's own observation).
//   - A query at step t reads, for each offset o, the frame at clamp(t + o, first, t), where `first`
//     is the episode's first step. The index t itself is the query's own (current) frame.
//   - Gaps (steps the client skipped) resolve to the nearest earlier frame that exists.
//   - Frames whose encoding failed are skipped as if they were never pushed.
#pragma once

#include <condition_variable>
#include <cstdint>
#include <deque>
#include <memory>
#include <mutex>
#include <optional>
#include <vector>

#include "absl/status/status.h"

namespace stwam::server {

// One frame's DINO latent, [dino_dim, h, w] row-major float32.
using Latent = std::vector<float>;

// A history frame whose latent is computed asynchronously by a model backend. Thread-safe.
class FrameSlot {
 public:
  explicit FrameSlot(int64_t step) : step_(step) {}

  int64_t step() const { return step_; }

  // The first of SetReady/SetFailed wins; later calls are ignored. Wakes waiters.
  void SetReady(std::shared_ptr<const Latent> latent);
  void SetFailed();

  bool failed() const;
  bool ready() const;

  // Blocks until the slot is ready or failed. Returns the latent, or nullptr when it failed.
  std::shared_ptr<const Latent> Wait() const;

 private:
  enum class State { kPending, kReady, kFailed };
  const int64_t step_;
  mutable std::mutex mu_;
  mutable std::condition_variable cv_;
  State state_ = State::kPending;
  std::shared_ptr<const Latent> latent_;
};

// The frames one episode still needs. Not thread-safe (the owning Session locks it).
class FrameHistory {
 public:
  // `offsets`: the model's history offsets (e.g. -24, -16, -8, -1), oldest first.
  explicit FrameHistory(std::vector<int> offsets);

  // OK when a frame or query at `step` is acceptable now (see the rules above); otherwise
  // INVALID_ARGUMENT (negative) or FAILED_PRECONDITION (backwards), naming both steps.
  absl::Status CheckStep(int64_t step) const;

  // Adds `slot` (replacing a frame at the same step) after CheckStep, and drops frames that no
  // later query can select.
  absl::Status Add(std::shared_ptr<FrameSlot> slot);

  // The frames a query at `step` (which must pass CheckStep) reads, one per offset, oldest first;
  // nullptr means the query's own current frame.
  std::vector<std::shared_ptr<FrameSlot>> Select(int64_t step) const;

  void Clear();

  std::optional<int64_t> first_step() const { return first_; }
  std::optional<int64_t> latest_step() const;
  size_t size() const { return frames_.size(); }
  const std::vector<int>& offsets() const { return offsets_; }

 private:
  void Prune();

  std::vector<int> offsets_;
  int min_offset_ = 0;  // The most negative offset (0 when none is negative).
  std::optional<int64_t> first_;
  std::deque<std::shared_ptr<FrameSlot>> frames_;  // Ascending, unique steps.
};

}  // namespace stwam::server
