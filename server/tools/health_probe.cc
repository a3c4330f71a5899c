// stwam-health: a grpc.health.v1 Check for container health checks and scripts. Torch-free and
// absl-free (gRPC + the health stub only), so it is small enough to ship in every image.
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
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>
#include <string>
#include <thread>

#include "grpc/health/v1/health.grpc.pb.h"

namespace {

struct Options {
  std::string target = "127.0.0.1:50051";
  std::string service;  // "" = the server as a whole; "stwam.v1.PolicyService" works too.
  long timeout_ms = 2000;
  double wait_s = 0;
  bool accept_not_serving = false;
  bool quiet = false;
  std::string tls_ca, tls_cert, tls_key, authority;
};

[[noreturn]] void Usage(const std::string& why) {
  std::fprintf(stderr,
               "stwam-health: %s\n"
               "usage: stwam-health [--target=HOST:PORT] [--service=NAME] [--timeout_ms=N] [--wait_s=S]\n"
               "                    [--accept_not_serving] [--tls_ca=PEM] [--tls_cert=PEM --tls_key=PEM]\n"
               "                    [--authority=NAME] [--quiet]\n"
               "exit 0 SERVING, 1 not serving, 3 health RPC failed, 2 usage\n",
               why.c_str());
  std::exit(2);
}

// Accepts --name=value and --name value; booleans take no value.
Options Parse(int argc, char** argv) {
  Options o;
  for (int i = 1; i < argc; ++i) {
    std::string arg = argv[i];
    if (arg == "-h" || arg == "--help") Usage("grpc.health.v1 check");
    if (arg.rfind("--", 0) != 0) Usage("unexpected argument '" + arg + "'");
    std::string name = arg.substr(2), value;
    const std::string bare = name.substr(0, name.find('='));
    const bool is_bool = bare == "accept_not_serving" || bare == "quiet";
    if (!is_bool && bare != "target" && bare != "service" && bare != "timeout_ms" && bare != "wait_s" &&
        bare != "tls_ca" && bare != "tls_cert" && bare != "tls_key" && bare != "authority") {
      Usage("unknown flag --" + bare);
    }
    if (const auto eq = name.find('='); eq != std::string::npos) {
      if (is_bool) Usage("--" + bare + " takes no value");
      value = name.substr(eq + 1);
      name = name.substr(0, eq);
    } else if (!is_bool) {
      if (i + 1 >= argc) Usage("--" + name + " needs a value");
      value = argv[++i];
    }
    char* end = nullptr;
    if (name == "target") {
      o.target = value;
    } else if (name == "service") {
      o.service = value;
    } else if (name == "timeout_ms") {
      o.timeout_ms = std::strtol(value.c_str(), &end, 10);
      if (*end != '\0' || o.timeout_ms <= 0) Usage("--timeout_ms must be a positive integer");
    } else if (name == "wait_s") {
      o.wait_s = std::strtod(value.c_str(), &end);
      if (*end != '\0' || o.wait_s < 0) Usage("--wait_s must be a number >= 0");
    } else if (name == "accept_not_serving") {
      o.accept_not_serving = true;
    } else if (name == "quiet") {
      o.quiet = true;
    } else if (name == "tls_ca") {
      o.tls_ca = value;
    } else if (name == "tls_cert") {
      o.tls_cert = value;
    } else if (name == "tls_key") {
      o.tls_key = value;
    } else if (name == "authority") {
      o.authority = value;
    } else {
      Usage("unknown flag --" + name);
    }
  }
  if (o.target.empty()) Usage("--target must not be empty");
  if (o.tls_cert.empty() != o.tls_key.empty()) Usage("--tls_cert and --tls_key go together");
  return o;
}

std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) {
    std::fprintf(stderr, "stwam-health: cannot read %s\n", path.c_str());
    std::exit(2);
  }
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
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
  const Options o = Parse(argc, argv);
  std::shared_ptr<grpc::ChannelCredentials> creds = grpc::InsecureChannelCredentials();
  if (!o.tls_ca.empty() || !o.tls_cert.empty()) {
    grpc::SslCredentialsOptions ssl;
    if (!o.tls_ca.empty()) ssl.pem_root_certs = ReadFile(o.tls_ca);
    if (!o.tls_cert.empty()) {
      ssl.pem_cert_chain = ReadFile(o.tls_cert);
      ssl.pem_private_key = ReadFile(o.tls_key);
    }
    creds = grpc::SslCredentials(ssl);
  }
  grpc::ChannelArguments args;
  if (!o.authority.empty()) args.SetString(GRPC_ARG_DEFAULT_AUTHORITY, o.authority);
  auto stub = grpc::health::v1::Health::NewStub(grpc::CreateCustomChannel(o.target, creds, args));

  const auto give_up = std::chrono::steady_clock::now() + std::chrono::duration<double>(o.wait_s);
  int rc = 3;
  std::string what;
  for (;;) {
    grpc::ClientContext ctx;
    // Wait for the connection within the deadline rather than failing on the first refused
    // connect, so a probe right after start-up reports the real state.
    ctx.set_wait_for_ready(o.wait_s > 0);
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::milliseconds(o.timeout_ms));
    grpc::health::v1::HealthCheckRequest req;
    req.set_service(o.service);
    grpc::health::v1::HealthCheckResponse resp;
    const grpc::Status st = stub->Check(&ctx, req, &resp);
    if (st.ok()) {
      what = StatusName(resp.status());
      rc = resp.status() == grpc::health::v1::HealthCheckResponse::SERVING || o.accept_not_serving ? 0 : 1;
    } else {
      what = "health check failed: code " + std::to_string(st.error_code()) + ": " + st.error_message();
      rc = 3;
    }
    if (rc == 0 || std::chrono::steady_clock::now() >= give_up) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(200));
  }
  if (!o.quiet) std::fprintf(rc == 0 ? stdout : stderr, "%s %s\n", o.target.c_str(), what.c_str());
  return rc;
}
