// CAN transports for the Piper client: Linux SocketCAN (a real arm on can0) and an in-process
// bus (the simulated arm, tests), behind one interface.
#pragma once

#include <chrono>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "client/piper/piper_protocol.h"

namespace stwam::piper {

// Send and Receive are each thread-safe; frames are delivered in the order sent.
class CanBus {
 public:
  virtual ~CanBus() = default;
  // Sends one standard-id frame. UNAVAILABLE / INTERNAL on a bus error (e.g. interface down).
  virtual absl::Status Send(const CanFrame& frame) = 0;
  // The next received frame, waiting at most `timeout` (0: do not wait); nullopt on timeout.
  virtual absl::StatusOr<std::optional<CanFrame>> Receive(std::chrono::microseconds timeout) = 0;
};

// A CAN_RAW socket bound to `interface` (e.g. "can0"; bring it up first: `ip link set can0 up type
// can bitrate 1000000`). Extended-id, RTR and error frames are skipped on receive. NOT_FOUND when
// the interface does not exist, INTERNAL for other socket errors.
absl::StatusOr<std::unique_ptr<CanBus>> OpenSocketCan(const std::string& interface);

// Two connected endpoints: every frame one sends, the other receives (not itself). Each endpoint
// may be used from its own threads; either may be destroyed first.
std::pair<std::unique_ptr<CanBus>, std::unique_ptr<CanBus>> MakeInProcessBus();

// Forwards to `inner` (not owned) and keeps a copy of every frame sent successfully, stamped with
// the time of sending. Thread-safe.
class RecordingBus : public CanBus {
 public:
  struct Sent {
    std::chrono::steady_clock::time_point time;
    CanFrame frame;
  };
  explicit RecordingBus(CanBus* inner) : inner_(inner) {}
  absl::Status Send(const CanFrame& frame) override;
  absl::StatusOr<std::optional<CanFrame>> Receive(std::chrono::microseconds timeout) override {
    return inner_->Receive(timeout);
  }
  std::vector<Sent> sent() const;

 private:
  CanBus* inner_;
  mutable std::mutex mu_;
  std::vector<Sent> sent_;
};

}  // namespace stwam::piper
