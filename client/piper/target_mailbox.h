// Hands control-step targets from the policy thread to the servo loop, one at a time.
#pragma once

#include <array>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <mutex>
#include <optional>

namespace stwam::piper {

// A control step's target: joints (rad), or x, y, z (m), rx, ry, rz (rad) in the eef action space.
struct Target {
  int64_t step = 0;
  std::array<double, 6> v{};
  double gripper_m = 0;
};

// Thread-safe. One producer, one consumer.
class TargetMailbox {
 public:
  // Stores `t`. While the previous target has not been taken, first waits up to `wait` for the
  // consumer (a starved servo loop must not lose a step, in eef_delta a delta), then overwrites it.
  // Returns false when it overwrote an untaken target.
  bool Publish(const Target& t, std::chrono::milliseconds wait);
  // The target published since the last Take, if any.
  std::optional<Target> Take();
  // Wakes a waiting Publish and makes later ones not wait (the run is ending).
  void Cancel();
  // True while a published target has not been taken.
  bool Pending() const;
  // The number of targets taken so far.
  int64_t taken() const;

 private:
  mutable std::mutex mu_;
  std::condition_variable taken_cv_;
  std::optional<Target> slot_;
  int64_t taken_ = 0;
  bool cancelled_ = false;
};

}  // namespace stwam::piper
