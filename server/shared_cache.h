// A thread-safe cache of immutable values keyed by string: an LRU of strong references plus weak
// references to every value still alive elsewhere, so two sessions with the same instruction share
// one encoded text context even after it fell out of the LRU.
#pragma once

#include <cstddef>
#include <functional>
#include <list>
#include <memory>
#include <mutex>
#include <string>
#include <unordered_map>
#include <utility>

#include "absl/status/statusor.h"

namespace stwam::server {

template <typename T>
class SharedCache {
 public:
  using Ptr = std::shared_ptr<const T>;
  using Factory = std::function<absl::StatusOr<Ptr>(const std::string& key)>;

  // `capacity`: strong entries kept (>= 1). `factory` makes a missing value; it is called without
  // the cache lock held and may run concurrently for different keys.
  SharedCache(size_t capacity, Factory factory)
      : capacity_(capacity < 1 ? 1 : capacity), factory_(std::move(factory)) {}

  // The value for `key`, made by the factory on a miss. Concurrent misses for the same key may both
  // call the factory; the first result stored wins and is returned to both. Factory errors are
  // returned and not cached.
  absl::StatusOr<Ptr> Get(const std::string& key) {
    {
      std::lock_guard<std::mutex> lock(mu_);
      if (Ptr hit = LookupLocked(key)) {
        ++hits_;
        return hit;
      }
      ++misses_;
    }
    absl::StatusOr<Ptr> made = factory_(key);
    if (!made.ok()) return made.status();
    std::lock_guard<std::mutex> lock(mu_);
    if (Ptr raced = LookupLocked(key)) return raced;
    InsertLocked(key, *made);
    return *made;
  }

  size_t hits() const {
    std::lock_guard<std::mutex> lock(mu_);
    return hits_;
  }
  size_t misses() const {
    std::lock_guard<std::mutex> lock(mu_);
    return misses_;
  }
  // Strong (LRU) entries.
  size_t size() const {
    std::lock_guard<std::mutex> lock(mu_);
    return lru_.size();
  }

 private:
  using Lru = std::list<std::pair<std::string, Ptr>>;

  Ptr LookupLocked(const std::string& key) {
    if (auto it = index_.find(key); it != index_.end()) {
      lru_.splice(lru_.begin(), lru_, it->second);
      return it->second->second;
    }
    if (auto it = alive_.find(key); it != alive_.end()) {
      if (Ptr p = it->second.lock()) {
        InsertLocked(key, p);
        return p;
      }
      alive_.erase(it);
    }
    return nullptr;
  }

  void InsertLocked(const std::string& key, const Ptr& value) {
    lru_.emplace_front(key, value);
    index_[key] = lru_.begin();
    alive_[key] = value;
    while (lru_.size() > capacity_) {
      index_.erase(lru_.back().first);
      lru_.pop_back();
    }
    // Forget dead weak entries now and then so the map stays proportional to live values.
    if (alive_.size() > 2 * capacity_ + 16) {
      for (auto it = alive_.begin(); it != alive_.end();) it = it->second.expired() ? alive_.erase(it) : std::next(it);
    }
  }

  const size_t capacity_;
  const Factory factory_;
  mutable std::mutex mu_;
  Lru lru_;
  std::unordered_map<std::string, typename Lru::iterator> index_;
  std::unordered_map<std::string, std::weak_ptr<const T>> alive_;
  size_t hits_ = 0, misses_ = 0;
};

}  // namespace stwam::server
