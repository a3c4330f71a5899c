#include "server/frame_history.h"

#include <algorithm>
#include <string>

namespace stwam::server {

void FrameSlot::SetReady(std::shared_ptr<const Latent> latent) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (state_ != State::kPending) return;
    latent_ = std::move(latent);
    state_ = State::kReady;
  }
  cv_.notify_all();
}

void FrameSlot::SetFailed() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (state_ != State::kPending) return;
    state_ = State::kFailed;
  }
  cv_.notify_all();
}

bool FrameSlot::failed() const {
  std::lock_guard<std::mutex> lock(mu_);
  return state_ == State::kFailed;
}

bool FrameSlot::ready() const {
  std::lock_guard<std::mutex> lock(mu_);
  return state_ == State::kReady;
}

std::shared_ptr<const Latent> FrameSlot::Wait() const {
  std::unique_lock<std::mutex> lock(mu_);
  cv_.wait(lock, [this] { return state_ != State::kPending; });
  return latent_;
}

FrameHistory::FrameHistory(std::vector<int> offsets) : offsets_(std::move(offsets)) {
  for (int o : offsets_) min_offset_ = std::min(min_offset_, o);
}

std::optional<int64_t> FrameHistory::latest_step() const {
  if (frames_.empty()) return std::nullopt;
  return frames_.back()->step();
}

absl::Status FrameHistory::CheckStep(int64_t step) const {
  if (step < 0) return absl::InvalidArgumentError("step " + std::to_string(step) + " is negative; steps start at 0");
  auto latest = latest_step();
  if (latest && step < *latest) {
    return absl::FailedPreconditionError("step " + std::to_string(step) + " is before the session's latest step " +
                                         std::to_string(*latest) +
                                         "; steps must not go backwards within an episode (ResetSession starts a new "
                                         "episode)");
  }
  return absl::OkStatus();
}

absl::Status FrameHistory::Add(std::shared_ptr<FrameSlot> slot) {
  if (auto st = CheckStep(slot->step()); !st.ok()) return st;
  if (!first_) first_ = slot->step();
  if (!frames_.empty() && frames_.back()->step() == slot->step()) {
    frames_.back() = std::move(slot);
  } else {
    frames_.push_back(std::move(slot));
  }
  Prune();
  return absl::OkStatus();
}

// Later queries run at steps >= latest, so they read targets >= latest + min_offset. The newest
// frame at or below that bound still serves targets in a gap; everything older is unreachable.
void FrameHistory::Prune() {
  if (frames_.empty()) return;
  const int64_t bound = frames_.back()->step() + min_offset_;
  // Index of the newest usable frame with step <= bound; a failed frame cannot serve, so keep
  // looking further back for one that can (a pending one may still fail, which we accept).
  size_t keep_from = 0;
  for (size_t i = frames_.size(); i-- > 0;) {
    if (frames_[i]->step() <= bound && !frames_[i]->failed()) {
      keep_from = i;
      break;
    }
  }
  frames_.erase(frames_.begin(), frames_.begin() + static_cast<std::ptrdiff_t>(keep_from));
}

std::vector<std::shared_ptr<FrameSlot>> FrameHistory::Select(int64_t step) const {
  const int64_t first = first_.value_or(step);
  std::vector<std::shared_ptr<FrameSlot>> out;
  out.reserve(offsets_.size());
  for (int o : offsets_) {
    const int64_t target = std::clamp<int64_t>(step + o, first, step);
    std::shared_ptr<FrameSlot> chosen;
    if (target < step) {
      for (auto it = frames_.rbegin(); it != frames_.rend(); ++it) {
        if ((*it)->step() <= target && !(*it)->failed()) {
          chosen = *it;
          break;
        }
      }
    }
    out.push_back(std::move(chosen));
  }
  return out;
}

void FrameHistory::Clear() {
  frames_.clear();
  first_.reset();
}

}  // namespace stwam::server
