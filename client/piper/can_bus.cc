#include "client/piper/can_bus.h"

#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <poll.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cerrno>
#include <condition_variable>
#include <cstring>
#include <deque>

#include "absl/strings/str_cat.h"

namespace stwam::piper {
namespace {

class SocketCanBus : public CanBus {
 public:
  explicit SocketCanBus(int fd) : fd_(fd) {}
  ~SocketCanBus() override { close(fd_); }

  absl::Status Send(const CanFrame& frame) override {
    can_frame raw{};
    raw.can_id = frame.id & CAN_SFF_MASK;
    raw.can_dlc = frame.len;
    std::memcpy(raw.data, frame.data.data(), frame.len);
    std::lock_guard<std::mutex> lock(write_mu_);
    for (int attempt = 0;; ++attempt) {
      const ssize_t n = write(fd_, &raw, sizeof(raw));
      if (n == static_cast<ssize_t>(sizeof(raw))) return absl::OkStatus();
      // ENOBUFS: the interface's TX queue is full; give the controller a moment to drain it.
      if (n < 0 && (errno == ENOBUFS || errno == EAGAIN) && attempt < 20) {
        usleep(200);
        continue;
      }
      return absl::UnavailableError(absl::StrCat("SocketCAN write of ", FrameToString(frame),
                                                 " failed: ", n < 0 ? std::strerror(errno) : "short write"));
    }
  }

  absl::StatusOr<std::optional<CanFrame>> Receive(std::chrono::microseconds timeout) override {
    std::lock_guard<std::mutex> lock(read_mu_);
    const auto deadline = std::chrono::steady_clock::now() + timeout;
    for (;;) {
      const auto left =
          std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
      pollfd p{fd_, POLLIN, 0};
      const int r = poll(&p, 1, static_cast<int>(std::max<int64_t>(0, left.count())));
      if (r < 0 && errno == EINTR) continue;
      if (r < 0) return absl::InternalError(absl::StrCat("SocketCAN poll failed: ", std::strerror(errno)));
      if (r == 0) return std::optional<CanFrame>();
      can_frame raw{};
      const ssize_t n = read(fd_, &raw, sizeof(raw));
      if (n < 0 && (errno == EINTR || errno == EAGAIN)) continue;
      if (n != static_cast<ssize_t>(sizeof(raw))) {
        return absl::UnavailableError(absl::StrCat("SocketCAN read failed: ", n < 0 ? std::strerror(errno) : "short"));
      }
      if (raw.can_id & (CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG)) continue;
      CanFrame f;
      f.id = raw.can_id & CAN_SFF_MASK;
      f.len = std::min<uint8_t>(raw.can_dlc, 8);
      std::memcpy(f.data.data(), raw.data, f.len);
      return std::optional<CanFrame>(f);
    }
  }

 private:
  int fd_;
  std::mutex write_mu_, read_mu_;
};

// Shared state of an in-process bus: queue[i] holds frames for endpoint i.
struct InProcessWire {
  std::mutex mu;
  std::condition_variable cv;
  std::deque<CanFrame> queue[2];
};

class InProcessEndpoint : public CanBus {
 public:
  InProcessEndpoint(std::shared_ptr<InProcessWire> wire, int side) : wire_(std::move(wire)), side_(side) {}

  absl::Status Send(const CanFrame& frame) override {
    {
      std::lock_guard<std::mutex> lock(wire_->mu);
      auto& q = wire_->queue[1 - side_];
      if (q.size() > 100000) q.pop_front();  // A peer that never reads must not exhaust memory.
      q.push_back(frame);
    }
    wire_->cv.notify_all();
    return absl::OkStatus();
  }

  absl::StatusOr<std::optional<CanFrame>> Receive(std::chrono::microseconds timeout) override {
    std::unique_lock<std::mutex> lock(wire_->mu);
    auto& q = wire_->queue[side_];
    if (q.empty() && timeout.count() > 0) wire_->cv.wait_for(lock, timeout, [&] { return !q.empty(); });
    if (q.empty()) return std::optional<CanFrame>();
    CanFrame f = q.front();
    q.pop_front();
    return std::optional<CanFrame>(f);
  }

 private:
  std::shared_ptr<InProcessWire> wire_;
  int side_;
};

}  // namespace

absl::StatusOr<std::unique_ptr<CanBus>> OpenSocketCan(const std::string& interface) {
  if (interface.empty() || interface.size() >= IFNAMSIZ) {
    return absl::InvalidArgumentError(absl::StrCat("CAN interface name '", interface, "' is empty or too long"));
  }
  const int fd = socket(PF_CAN, SOCK_RAW, CAN_RAW);
  if (fd < 0) return absl::InternalError(absl::StrCat("socket(PF_CAN) failed: ", std::strerror(errno)));
  ifreq ifr{};
  std::strncpy(ifr.ifr_name, interface.c_str(), IFNAMSIZ - 1);
  if (ioctl(fd, SIOCGIFINDEX, &ifr) < 0) {
    const int e = errno;
    close(fd);
    return absl::NotFoundError(absl::StrCat("CAN interface '", interface, "': ", std::strerror(e),
                                            " (is it up? ip link set ", interface, " up type can bitrate 1000000)"));
  }
  sockaddr_can addr{};
  addr.can_family = AF_CAN;
  addr.can_ifindex = ifr.ifr_ifindex;
  if (bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) < 0) {
    const int e = errno;
    close(fd);
    return absl::InternalError(absl::StrCat("bind to CAN interface '", interface, "' failed: ", std::strerror(e)));
  }
  return std::unique_ptr<CanBus>(new SocketCanBus(fd));
}

std::pair<std::unique_ptr<CanBus>, std::unique_ptr<CanBus>> MakeInProcessBus() {
  auto wire = std::make_shared<InProcessWire>();
  return {std::make_unique<InProcessEndpoint>(wire, 0), std::make_unique<InProcessEndpoint>(wire, 1)};
}

absl::Status RecordingBus::Send(const CanFrame& frame) {
  absl::Status st = inner_->Send(frame);
  if (st.ok()) {
    std::lock_guard<std::mutex> lock(mu_);
    sent_.push_back({std::chrono::steady_clock::now(), frame});
  }
  return st;
}

std::vector<RecordingBus::Sent> RecordingBus::sent() const {
  std::lock_guard<std::mutex> lock(mu_);
  return sent_;
}

}  // namespace stwam::piper
