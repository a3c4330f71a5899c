#include "server/metrics_http.h"

#include <httplib.h>

#include <atomic>
#include <chrono>
#include <thread>
#include <utility>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "server/metrics.h"

namespace stwam::server {

namespace {

// The Prometheus text format the registry's TextSerializer writes.
constexpr char kExpositionContentType[] = "text/plain; version=0.0.4; charset=utf-8";

}  // namespace

absl::Status ParseListenAddress(const std::string& address, std::string* host, int* port) {
  const size_t colon = address.rfind(':');
  if (colon == std::string::npos) {
    return absl::InvalidArgumentError(absl::StrCat("metrics address '", address, "' has no ':port'"));
  }
  std::string h = address.substr(0, colon);
  if (h.size() >= 2 && h.front() == '[' && h.back() == ']') h = h.substr(1, h.size() - 2);
  if (h.find_first_of("[]") != std::string::npos) {
    return absl::InvalidArgumentError(absl::StrCat("metrics address '", address, "' has a malformed [IPv6] host"));
  }
  int p = -1;
  if (!absl::SimpleAtoi(address.substr(colon + 1), &p) || p < 0 || p > 65535) {
    return absl::InvalidArgumentError(
        absl::StrCat("metrics address '", address, "': the port must be a number in [0, 65535]"));
  }
  *host = h.empty() ? "0.0.0.0" : h;
  *port = p;
  return absl::OkStatus();
}

struct MetricsHttpServer::State {
  httplib::Server http;
  std::thread listener;
  std::atomic<bool> listener_done{false};
  int port = 0;
};

absl::StatusOr<std::unique_ptr<MetricsHttpServer>> MetricsHttpServer::Start(const std::string& address,
                                                                            const Metrics* metrics, int threads) {
  if (threads < 1) return absl::InvalidArgumentError("the metrics server needs at least one thread");
  std::string host;
  int port = 0;
  if (absl::Status st = ParseListenAddress(address, &host, &port); !st.ok()) return st;

  auto state = std::make_unique<State>();
  httplib::Server& http = state->http;
  const size_t pool = static_cast<size_t>(threads);
  http.new_task_queue = [pool] { return new httplib::ThreadPool(pool); };
  // A scrape is a small GET; bounded waits keep slow or idle clients from holding the few workers.
  // An idle kept-alive connection holds a worker until its timeout, and shutting down waits for it;
  // scrapes come seconds apart, so a longer keep-alive saves nothing.
  http.set_read_timeout(5, 0);
  http.set_write_timeout(5, 0);
  http.set_keep_alive_timeout(1);
  http.set_payload_max_length(64 << 10);
  http.Get("/metrics", [metrics](const httplib::Request&, httplib::Response& res) {
    res.set_content(metrics->Serialize(), kExpositionContentType);
  });
  // SO_REUSEADDR only: cpp-httplib's default adds SO_REUSEPORT, with which a second server would
  // silently share the port and Prometheus would scrape either process at random.
  http.set_socket_options([](socket_t sock) {
    int yes = 1;
    setsockopt(sock, SOL_SOCKET, SO_REUSEADDR, &yes, sizeof(yes));
  });
  if (host.find(':') != std::string::npos) http.set_address_family(AF_INET6);
  if (port == 0) {
    port = http.bind_to_any_port(host);
    if (port < 0) return absl::UnavailableError(absl::StrCat("cannot bind the metrics address ", address));
  } else if (!http.bind_to_port(host, port)) {
    return absl::UnavailableError(absl::StrCat("cannot bind the metrics address ", address));
  }
  state->port = port;
  state->listener = std::thread([s = state.get()] {
    s->http.listen_after_bind();
    s->listener_done = true;
  });
  // stop() is a no-op until the listener runs, so the destructor could otherwise miss it and hang.
  while (!http.is_running() && !state->listener_done) std::this_thread::sleep_for(std::chrono::milliseconds(1));
  if (state->listener_done) {
    state->listener.join();
    return absl::UnavailableError(absl::StrCat("the metrics server on ", address, " stopped at start"));
  }
  return std::unique_ptr<MetricsHttpServer>(new MetricsHttpServer(std::move(state)));
}

MetricsHttpServer::MetricsHttpServer(std::unique_ptr<State> state) : state_(std::move(state)) {}

MetricsHttpServer::~MetricsHttpServer() {
  state_->http.stop();
  if (state_->listener.joinable()) state_->listener.join();
}

int MetricsHttpServer::port() const { return state_->port; }

}  // namespace stwam::server
