// The HTTP endpoint that serves GET /metrics: the Prometheus text exposition of a Metrics registry.
// It runs on cpp-httplib with std::thread workers, which get the process's normal stack size. The
// civetweb server inside prometheus-cpp's Exposer starts its workers with a small fixed stack,
// which glibc refuses once the static TLS of the loaded libraries outgrows it (OpenBLAS alone
// brings 60 KiB), so /metrics could not start with an optimized BLAS loaded.
#pragma once

#include <memory>
#include <string>

#include "absl/status/statusor.h"

namespace stwam::server {

class Metrics;

// Owns its listening socket and threads; stopped and joined by the destructor. Thread-safe.
class MetricsHttpServer {
 public:
  // Listens on `address` ("host:port", "[v6]:port" or ":port" for every interface; port 0 picks a free
  // one) and serves `metrics` (not owned; must outlive the server) from `threads` worker threads (>= 1).
  // INVALID_ARGUMENT for a malformed address, UNAVAILABLE when the address cannot be bound.
  static absl::StatusOr<std::unique_ptr<MetricsHttpServer>> Start(const std::string& address, const Metrics* metrics,
                                                                  int threads = 2);
  ~MetricsHttpServer();

  MetricsHttpServer(const MetricsHttpServer&) = delete;
  MetricsHttpServer& operator=(const MetricsHttpServer&) = delete;

  // The bound port (the chosen one when the address asked for port 0).
  int port() const;

 private:
  struct State;
  explicit MetricsHttpServer(std::unique_ptr<State> state);
  std::unique_ptr<State> state_;
};

// Splits "host:port", "[v6]:port" or ":port" (host "0.0.0.0"). INVALID_ARGUMENT names the address
// and what is wrong with it. Exposed for tests.
absl::Status ParseListenAddress(const std::string& address, std::string* host, int* port);

}  // namespace stwam::server
