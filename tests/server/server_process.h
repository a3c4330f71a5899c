// Test helpers that run a real stwam-server process on ephemeral ports and talk to it.
#pragma once

#include <grpcpp/grpcpp.h>
#include <sys/types.h>

#include <chrono>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "grpc/health/v1/health.grpc.pb.h"
#include "stwam/v1/policy.grpc.pb.h"

namespace stwam::server::testing {

// A fresh temporary directory (removed by the destructor).
class TempDir {
 public:
  TempDir();
  ~TempDir();
  const std::string& path() const { return path_; }
  std::string File(const std::string& name) const { return path_ + "/" + name; }

 private:
  std::string path_;
};

// Starts `args[0]` with `args` and stdout+stderr into the file `log`; returns its pid, -1 if fork
// failed. The argv array is built before fork (the child of a multi-threaded process may only make
// async-signal-safe calls: no malloc, another thread may hold the allocator lock).
pid_t SpawnWithLog(const std::vector<std::string>& args, const std::string& log);

// Path of the stwam-server binary, or empty when this build has none (tests skip).
std::string ServerBinary();
std::string LoadgenBinary();

class ServerProcess {
 public:
  ServerProcess() = default;
  ~ServerProcess();  // SIGKILLs a server still running.

  // Starts `stwam-server --preset tiny` on 127.0.0.1:0 (gRPC and metrics) plus `extra_args`; waits
  // until the ports are known. Returns false (with a message in `error`) on failure.
  bool Start(const std::vector<std::string>& extra_args, std::string* error);

  // Polls health until SERVING (with `creds`, default plaintext). False after the timeout.
  bool WaitServing(std::chrono::seconds timeout,
                   std::shared_ptr<grpc::ChannelCredentials> creds = grpc::InsecureChannelCredentials());

  // Sends `sig` and waits for the exit; returns the exit status (or -1 on timeout / signal death).
  int Signal(int sig, std::chrono::seconds timeout);
  bool running() const { return pid_ > 0; }
  pid_t pid() const { return pid_; }

  int grpc_port() const { return grpc_port_; }
  int metrics_port() const { return metrics_port_; }
  std::string address() const { return "127.0.0.1:" + std::to_string(grpc_port_); }
  std::string log() const;  // The server's stderr so far.

  std::shared_ptr<grpc::Channel> Channel(
      std::shared_ptr<grpc::ChannelCredentials> creds = grpc::InsecureChannelCredentials()) const;

 private:
  TempDir dir_;
  int pid_ = -1;
  int grpc_port_ = 0, metrics_port_ = 0;
};

// GET http://127.0.0.1:<port><path>; returns the body ("" on failure).
std::string HttpGet(int port, const std::string& path);

// Prometheus text exposition to {"name{labels}": value}.
std::map<std::string, double> ParsePrometheus(const std::string& text);

// Service names listed by server reflection (grpc.reflection.v1alpha), via a generic call.
std::vector<std::string> ReflectionServices(const std::shared_ptr<grpc::Channel>& channel);

}  // namespace stwam::server::testing
