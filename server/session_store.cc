#include "server/session_store.h"

#include <sys/random.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <stdexcept>

namespace stwam::server {

std::string NewSessionId() {
  unsigned char bytes[16];
  size_t got = 0;
  while (got < sizeof(bytes)) {
    ssize_t n = getrandom(bytes + got, sizeof(bytes) - got, 0);
    if (n < 0) {
      if (errno == EINTR) continue;
      throw std::runtime_error(std::string("getrandom failed: ") + std::strerror(errno));
    }
    got += static_cast<size_t>(n);
  }
  static const char kHex[] = "0123456789abcdef";
  std::string id(32, '0');
  for (size_t i = 0; i < sizeof(bytes); ++i) {
    id[2 * i] = kHex[bytes[i] >> 4];
    id[2 * i + 1] = kHex[bytes[i] & 15];
  }
  return id;
}

namespace {

// Ids come from clients; keep error messages short whatever they sent.
std::string Quote(std::string_view id) {
  if (id.size() > 64) return "'" + std::string(id.substr(0, 64)) + "...'";
  return "'" + std::string(id) + "'";
}

}  // namespace

Session::Session(std::string id, std::string owner, std::string client_name, Instruction instruction,
                 std::vector<int> history_offsets, Clock::time_point now)
    : id_(std::move(id)),
      owner_(std::move(owner)),
      client_name_(std::move(client_name)),
      instruction_(std::move(instruction)),
      history_(std::move(history_offsets)),
      last_used_(now) {}

std::string Session::instruction() const {
  std::lock_guard<std::mutex> lock(mu_);
  return instruction_.text;
}

uint64_t Session::episode() const {
  std::lock_guard<std::mutex> lock(mu_);
  return episode_;
}

std::optional<int64_t> Session::latest_step() const {
  std::lock_guard<std::mutex> lock(mu_);
  return history_.latest_step();
}

size_t Session::history_size() const {
  std::lock_guard<std::mutex> lock(mu_);
  return history_.size();
}

uint64_t Session::Reset(std::optional<Instruction> instruction) {
  std::lock_guard<std::mutex> lock(mu_);
  history_.Clear();
  if (instruction) instruction_ = std::move(*instruction);
  return ++episode_;
}

absl::StatusOr<int64_t> Session::AddFrames(
    const std::vector<int64_t>& steps,
    const std::function<absl::Status(std::vector<std::shared_ptr<FrameSlot>>)>& enqueue) {
  std::lock_guard<std::mutex> lock(mu_);
  if (steps.empty()) return history_.latest_step().value_or(-1);
  if (auto st = history_.CheckStep(steps[0]); !st.ok())
    return absl::Status(st.code(), "frames[0]: " + std::string(st.message()));
  for (size_t i = 1; i < steps.size(); ++i) {
    if (steps[i] <= steps[i - 1]) {
      return absl::InvalidArgumentError("frames[" + std::to_string(i) + "]: step " + std::to_string(steps[i]) +
                                        " does not follow step " + std::to_string(steps[i - 1]) +
                                        "; frames in one request must have strictly increasing steps");
    }
  }
  // A frame at the step of an Act in flight replaces the Act's frame (the same-step rule); the Act
  // still completes and fills its own, now detached, slot.
  std::vector<std::shared_ptr<FrameSlot>> slots;
  slots.reserve(steps.size());
  for (int64_t s : steps) {
    slots.push_back(std::make_shared<FrameSlot>(s));
    (void)history_.Add(slots.back());  // Cannot fail: steps were checked above.
  }
  if (auto st = enqueue(slots); !st.ok()) {
    for (auto& s : slots) s->SetFailed();
    return st;
  }
  return *history_.latest_step();
}

absl::StatusOr<ActTicket> Session::BeginAct(int64_t step) {
  std::lock_guard<std::mutex> lock(mu_);
  if (auto st = history_.CheckStep(step); !st.ok())
    return absl::Status(st.code(), "observation: " + std::string(st.message()));
  if (act_in_flight_) {
    return absl::FailedPreconditionError("session already has an Act in flight (step " + std::to_string(act_step_) +
                                         "); send one query at a time per session");
  }
  ActTicket t;
  t.step = step;
  t.episode = episode_;
  t.history = history_.Select(step);
  t.current = std::make_shared<FrameSlot>(step);
  t.text = instruction_.context;
  (void)history_.Add(t.current);  // Cannot fail: CheckStep passed under the same lock.
  act_in_flight_ = true;
  act_step_ = step;
  return t;
}

void Session::EndAct() {
  std::lock_guard<std::mutex> lock(mu_);
  act_in_flight_ = false;
}

void Session::Touch(Clock::time_point now) {
  std::lock_guard<std::mutex> lock(mu_);
  if (now > last_used_) last_used_ = now;
}

bool Session::IdleSince(Clock::time_point now, Clock::duration timeout) const {
  std::lock_guard<std::mutex> lock(mu_);
  return !act_in_flight_ && now - last_used_ > timeout;
}

SessionStore::SessionStore(SessionStoreOptions options) : options_(std::move(options)) {}

SessionStore::~SessionStore() { StopReaper(); }

Clock::time_point SessionStore::Now() const { return options_.clock ? options_.clock() : Clock::now(); }

absl::StatusOr<std::shared_ptr<Session>> SessionStore::Create(Instruction instruction, std::string client_name,
                                                              std::string owner) {
  std::lock_guard<std::mutex> lock(mu_);
  if (sessions_.size() >= options_.max_sessions) {
    return absl::ResourceExhaustedError("session limit of " + std::to_string(options_.max_sessions) +
                                        " reached (--max_sessions); close idle sessions first");
  }
  size_t& owned = owned_[owner];
  if (options_.max_sessions_per_identity > 0 && owned >= options_.max_sessions_per_identity) {
    return absl::ResourceExhaustedError("identity '" + owner + "' has " + std::to_string(owned) +
                                        " open sessions, the limit is " +
                                        std::to_string(options_.max_sessions_per_identity) +
                                        " (--max_sessions_per_identity); close idle sessions first");
  }
  std::string id;
  do {
    id = NewSessionId();
  } while (sessions_.count(id));  // 2^-128 per try; the loop is for form's sake.
  auto session = std::make_shared<Session>(id, std::move(owner), std::move(client_name), std::move(instruction),
                                           options_.history_offsets, Now());
  sessions_.emplace(id, session);
  ++owned;
  return session;
}

namespace {

absl::Status UnknownSession(std::string_view id) {
  return absl::NotFoundError("unknown session id " + Quote(id) +
                             " (never created, closed, or evicted after the idle timeout)");
}

}  // namespace

absl::StatusOr<std::shared_ptr<Session>> SessionStore::Get(std::string_view id, std::string_view owner) {
  std::shared_ptr<Session> s;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = sessions_.find(std::string(id));
    // Someone else's session looks exactly like an unknown one.
    if (it == sessions_.end() || it->second->owner() != owner) return UnknownSession(id);
    s = it->second;
  }
  s->Touch(Now());
  return s;
}

absl::Status SessionStore::Close(std::string_view id, std::string_view owner) {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = sessions_.find(std::string(id));
  if (it == sessions_.end() || it->second->owner() != owner) return UnknownSession(id);
  Forget(it->second->owner());
  sessions_.erase(it);
  return absl::OkStatus();
}

std::vector<std::string> SessionStore::EvictIdle() {
  std::vector<std::string> evicted;
  if (options_.idle_timeout <= Clock::duration::zero()) return evicted;
  const auto now = Now();
  std::lock_guard<std::mutex> lock(mu_);
  for (auto it = sessions_.begin(); it != sessions_.end();) {
    if (it->second->IdleSince(now, options_.idle_timeout)) {
      evicted.push_back(it->first);
      Forget(it->second->owner());
      it = sessions_.erase(it);
    } else {
      ++it;
    }
  }
  return evicted;
}

Clock::duration SessionStore::ReaperPeriod() const {
  return std::clamp<Clock::duration>(options_.idle_timeout / 4, std::chrono::milliseconds(50), std::chrono::seconds(5));
}

void SessionStore::StartReaper(std::function<void(const std::vector<std::string>& evicted)> on_sweep) {
  const Clock::duration period = ReaperPeriod();
  reaper_ = std::thread([this, period, on_sweep = std::move(on_sweep)] {
    std::unique_lock<std::mutex> lock(reaper_mu_);
    while (!reaper_cv_.wait_for(lock, period, [&] { return reaper_stop_; })) on_sweep(EvictIdle());
  });
}

void SessionStore::StopReaper() {
  {
    std::lock_guard<std::mutex> lock(reaper_mu_);
    reaper_stop_ = true;
  }
  reaper_cv_.notify_all();
  if (reaper_.joinable()) reaper_.join();
}

void SessionStore::Forget(const std::string& owner) {
  auto it = owned_.find(owner);
  if (it != owned_.end() && --it->second == 0) owned_.erase(it);
}

size_t SessionStore::CountOwnedBy(std::string_view owner) const {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = owned_.find(std::string(owner));
  return it == owned_.end() ? 0 : it->second;
}

size_t SessionStore::size() const {
  std::lock_guard<std::mutex> lock(mu_);
  return sessions_.size();
}

}  // namespace stwam::server
