// stwam-health: a grpc.health.v1 Check for container health checks and scripts. Torch-free and
// small (gRPC, the health stub and abseil's flags, which gRPC's own abseil brings along), so it
// ships in every image.
//
//   stwam-health [--target=127.0.0.1:50051] [--service=] [--timeout_ms=2000] [--wait_s=0]
//                [--accept_not_serving] [--tls_ca=PEM] [--tls_cert=PEM --tls_key=PEM]
//                [--authority=NAME] [--quiet]
//
// Exit status: 0 = SERVING (or, with --accept_not_serving, any answer from the health service);
// 1 = NOT_SERVING / UNKNOWN / SERVICE_UNKNOWN; 3 = the health RPC failed (unreachable, deadline,
// TLS); 2 = bad usage. --wait_s keeps checking until it succeeds or the time is up.
//
// --accept_not_serving is for liveness checks: stwam-server answers NOT_SERVING while it loads the
// model and while it drains, which is no reason to restart it; only a server that does not answer
// at all is dead. Readiness checks use the default (SERVING only).
#include <grpcpp/grpcpp.h>

#include <chrono>
#include <cstdint>
#include <cstdio>
#include <string>
#include <thread>

#include "absl/flags/flag.h"
#include "common/file_util.h"
#include "common/flags.h"
#include "grpc/health/v1/health.grpc.pb.h"

ABSL_FLAG(std::string, target, "127.0.0.1:50051", "server address host:port");
ABSL_FLAG(std::string, service, "", "service to check (empty: the server as a whole; or stwam.v1.PolicyService)");
ABSL_FLAG(int64_t, timeout_ms, 2000, "deadline of one check (>= 1)");
ABSL_FLAG(double, wait_s, 0, "keep checking until SERVING or this many seconds have passed (>= 0)");
ABSL_FLAG(bool, accept_not_serving, false, "exit 0 for any answer of the health service (liveness checks)");
ABSL_FLAG(bool, quiet, false, "print nothing");
ABSL_FLAG(std::string, tls_ca, "", "PEM CA of the server certificate (enables TLS)");
ABSL_FLAG(std::string, tls_cert, "", "PEM client certificate (mutual TLS; enables TLS, needs --tls_key)");
ABSL_FLAG(std::string, tls_key, "", "PEM client private key of --tls_cert");
ABSL_FLAG(std::string, authority, "", "override of the :authority (and TLS server name) sent");

namespace {

// The file's bytes; exits 2 when it cannot be read.
std::string ReadFlagFile(const std::string& path) {
  std::string bytes;
  if (!stwam::ReadFile(path, &bytes)) stwam::FlagError("cannot read " + path);
  return bytes;
}

// The channel to --target with the TLS flags' credentials and --authority; exits 2 for bad flags or
// unreadable PEM files.
std::shared_ptr<grpc::Channel> ChannelFromFlags() {
  const std::string target = absl::GetFlag(FLAGS_target);
  const std::string ca = absl::GetFlag(FLAGS_tls_ca), cert = absl::GetFlag(FLAGS_tls_cert),
                    key = absl::GetFlag(FLAGS_tls_key);
  if (target.empty()) stwam::FlagError("--target must not be empty");
  if (cert.empty() != key.empty()) stwam::FlagError("--tls_cert and --tls_key go together");
  std::shared_ptr<grpc::ChannelCredentials> creds = grpc::InsecureChannelCredentials();
  if (!ca.empty() || !cert.empty()) {
    grpc::SslCredentialsOptions ssl;
    if (!ca.empty()) ssl.pem_root_certs = ReadFlagFile(ca);
    if (!cert.empty()) {
      ssl.pem_cert_chain = ReadFlagFile(cert);
      ssl.pem_private_key = ReadFlagFile(key);
    }
    creds = grpc::SslCredentials(ssl);
  }
  grpc::ChannelArguments args;
  if (const std::string authority = absl::GetFlag(FLAGS_authority); !authority.empty()) {
    args.SetString(GRPC_ARG_DEFAULT_AUTHORITY, authority);
  }
  return grpc::CreateCustomChannel(target, creds, args);
}

const char* StatusName(grpc::health::v1::HealthCheckResponse::ServingStatus s) {
  switch (s) {
    case grpc::health::v1::HealthCheckResponse::SERVING:
      return "SERVING";
    case grpc::health::v1::HealthCheckResponse::NOT_SERVING:
      return "NOT_SERVING";
    case grpc::health::v1::HealthCheckResponse::SERVICE_UNKNOWN:
      return "SERVICE_UNKNOWN";
    default:
      return "UNKNOWN";
  }
}

}  // namespace

int main(int argc, char** argv) {
  stwam::ParseFlags(argc, argv,
                    "grpc.health.v1 check of a stwam-server; exit 0 SERVING, 1 not serving, 3 health RPC failed, "
                    "2 usage");
  const int64_t timeout_ms = stwam::GetFlagAtLeast<int64_t>(FLAGS_timeout_ms, 1);
  const double wait_s = stwam::GetFlagAtLeast(FLAGS_wait_s, 0.0);
  auto stub = grpc::health::v1::Health::NewStub(ChannelFromFlags());

  const auto give_up = std::chrono::steady_clock::now() + std::chrono::duration<double>(wait_s);
  int rc = 3;
  std::string what;
  for (;;) {
    grpc::ClientContext ctx;
    // Wait for the connection within the deadline rather than failing on the first refused
    // connect, so a probe right after start-up reports the real state.
    ctx.set_wait_for_ready(wait_s > 0);
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::milliseconds(timeout_ms));
    grpc::health::v1::HealthCheckRequest req;
    req.set_service(absl::GetFlag(FLAGS_service));
    grpc::health::v1::HealthCheckResponse resp;
    const grpc::Status st = stub->Check(&ctx, req, &resp);
    if (st.ok()) {
      what = StatusName(resp.status());
      rc = resp.status() == grpc::health::v1::HealthCheckResponse::SERVING || absl::GetFlag(FLAGS_accept_not_serving)
               ? 0
               : 1;
    } else {
      what = "health check failed: code " + std::to_string(st.error_code()) + ": " + st.error_message();
      rc = 3;
    }
    if (rc == 0 || std::chrono::steady_clock::now() >= give_up) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(200));
  }
  if (!absl::GetFlag(FLAGS_quiet)) {
    std::fprintf(rc == 0 ? stdout : stderr, "%s %s\n", absl::GetFlag(FLAGS_target).c_str(), what.c_str());
  }
  return rc;
}
