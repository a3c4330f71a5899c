#include "client/piper/target_mailbox.h"

namespace stwam::piper {

bool TargetMailbox::Publish(const Target& t, std::chrono::milliseconds wait) {
  std::unique_lock<std::mutex> lock(mu_);
  taken_cv_.wait_for(lock, wait, [&] { return !slot_.has_value() || cancelled_; });
  const bool overwrote = slot_.has_value();
  slot_ = t;
  return !overwrote;
}

std::optional<Target> TargetMailbox::Take() {
  std::lock_guard<std::mutex> lock(mu_);
  std::optional<Target> t;
  t.swap(slot_);
  if (t) {
    ++taken_;
    taken_cv_.notify_one();
  }
  return t;
}

void TargetMailbox::Cancel() {
  std::lock_guard<std::mutex> lock(mu_);
  cancelled_ = true;
  taken_cv_.notify_all();
}

bool TargetMailbox::Pending() const {
  std::lock_guard<std::mutex> lock(mu_);
  return slot_.has_value();
}

int64_t TargetMailbox::taken() const {
  std::lock_guard<std::mutex> lock(mu_);
  return taken_;
}

}  // namespace stwam::piper
