// Sessions: one robot episode each, with its instruction, encoded text context and frame history.
// Torch-free; the text context is an opaque shared pointer produced by the model backend.
#pragma once

#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <string_view>
#include <thread>
#include <unordered_map>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "server/frame_history.h"

namespace stwam {
struct TextContext;  // model/policy.h; only the model backend looks inside.
}

namespace stwam::server {

using Clock = std::chrono::steady_clock;

// 128 bits from the kernel CSPRNG (getrandom), as 32 lowercase hex characters. Throws
// std::runtime_error if the kernel cannot supply randomness.
std::string NewSessionId();

struct Instruction {
  std::string text;
  std::shared_ptr<const TextContext> context;  // Shared by all sessions with the same text.
};

// What an accepted Act needs: its own frame slot (to receive the current frame's latent), the
// history frames it reads (nullptr = current frame), and the instruction in force.
struct ActTicket {
  int64_t step = 0;
  uint64_t episode = 0;
  std::shared_ptr<FrameSlot> current;
  std::vector<std::shared_ptr<FrameSlot>> history;
  std::shared_ptr<const TextContext> text;
};

// One session. Thread-safe; all methods lock the session.
class Session {
 public:
  Session(std::string id, std::string owner, std::string client_name, Instruction instruction,
          std::vector<int> history_offsets, Clock::time_point now);

  const std::string& id() const { return id_; }
  // The authenticated identity that created the session ("" = anonymous); only it can use the session.
  const std::string& owner() const { return owner_; }
  const std::string& client_name() const { return client_name_; }
  std::string instruction() const;
  uint64_t episode() const;
  std::optional<int64_t> latest_step() const;
  size_t history_size() const;

  // Starts a new episode: clears the history, and replaces the instruction when one is given.
  // Returns the new episode number. An Act still in flight finishes but no longer feeds history.
  uint64_t Reset(std::optional<Instruction> instruction);

  // Adds history frames at `steps` (strictly increasing, the first >= the latest step) as new
  // pending slots and passes them to `enqueue` while still holding the session lock, so a later
  // query of this session cannot reach the model before these frames are queued for encoding.
  // All-or-nothing: on a step error nothing is added. If `enqueue` fails, the slots are marked
  // failed and its error is returned. Returns the latest step.
  absl::StatusOr<int64_t> AddFrames(
      const std::vector<int64_t>& steps,
      const std::function<absl::Status(std::vector<std::shared_ptr<FrameSlot>>)>& enqueue);

  // Accepts a query at `step`: checks the step rules and that no other Act of this session is in
  // flight (FAILED_PRECONDITION otherwise), selects its history, and records its own frame as the
  // newest history frame. Must be followed by EndAct once the query finished, whatever the outcome.
  absl::StatusOr<ActTicket> BeginAct(int64_t step);
  void EndAct();

  // Marks use now (the idle timer restarts).
  void Touch(Clock::time_point now);
  // True when unused for longer than `timeout` and no Act is in flight.
  bool IdleSince(Clock::time_point now, Clock::duration timeout) const;

 private:
  const std::string id_;
  const std::string owner_;
  const std::string client_name_;
  mutable std::mutex mu_;
  Instruction instruction_;
  FrameHistory history_;
  uint64_t episode_ = 0;
  bool act_in_flight_ = false;
  int64_t act_step_ = 0;
  Clock::time_point last_used_;
};

struct SessionStoreOptions {
  size_t max_sessions = 1024;
  size_t max_sessions_per_identity = 0;                    // 0 = only max_sessions applies.
  Clock::duration idle_timeout = std::chrono::minutes(5);  // <= 0 disables eviction.
  std::vector<int> history_offsets{-24, -16, -8, -1};
  std::function<Clock::time_point()> clock;  // Default: Clock::now. Tests inject a fake.
};

// All live sessions. Thread-safe.
class SessionStore {
 public:
  explicit SessionStore(SessionStoreOptions options);
  // Stops the reaper, if one runs.
  ~SessionStore();

  SessionStore(const SessionStore&) = delete;
  SessionStore& operator=(const SessionStore&) = delete;

  // A new session with an unguessable id, owned by `owner` (the caller's identity, "" when
  // authentication is off); RESOURCE_EXHAUSTED at the session limit or the owner's limit.
  absl::StatusOr<std::shared_ptr<Session>> Create(Instruction instruction, std::string client_name,
                                                  std::string owner = "");

  // The session and marks it used. NOT_FOUND for unknown, closed or evicted ids, and for sessions of
  // another owner (the same message: an id of someone else's session reveals nothing).
  absl::StatusOr<std::shared_ptr<Session>> Get(std::string_view id, std::string_view owner = "");

  // Removes the session (an Act in flight still completes); NOT_FOUND as for Get.
  absl::Status Close(std::string_view id, std::string_view owner = "");

  // Removes sessions idle for longer than the timeout; returns their ids.
  std::vector<std::string> EvictIdle();

  // Starts a thread that calls EvictIdle every ReaperPeriod() and passes each sweep's evicted ids
  // (often none) to `on_sweep`, until StopReaper or destruction. Call at most once.
  void StartReaper(std::function<void(const std::vector<std::string>& evicted)> on_sweep);
  // Stops and joins the reaper thread; a sweep in progress finishes first. Idempotent.
  void StopReaper();
  // A quarter of the idle timeout, within [50 ms, 5 s]: an idle session lives at most that much
  // beyond its timeout.
  Clock::duration ReaperPeriod() const;

  size_t size() const;
  // Open sessions of `owner`.
  size_t CountOwnedBy(std::string_view owner) const;
  const SessionStoreOptions& options() const { return options_; }

 private:
  Clock::time_point Now() const;
  // Decrements the owner's count (mu_ held).
  void Forget(const std::string& owner);

  SessionStoreOptions options_;
  mutable std::mutex mu_;
  std::unordered_map<std::string, std::shared_ptr<Session>> sessions_;
  std::unordered_map<std::string, size_t> owned_;  // Open sessions per owner.

  std::mutex reaper_mu_;
  std::condition_variable reaper_cv_;
  bool reaper_stop_ = false;
  std::thread reaper_;
};

}  // namespace stwam::server
