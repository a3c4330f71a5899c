#include "client/connection_flags.h"

#include "absl/flags/flag.h"

ABSL_FLAG(std::string, server, "127.0.0.1:50051", "policy server address host:port");
ABSL_FLAG(bool, tls, false, "use TLS to the server");
ABSL_FLAG(std::string, tls_root_certs, "", "with --tls: PEM file of root certificates (empty: system roots)");
ABSL_FLAG(std::string, tls_client_cert, "", "with --tls: PEM client certificate (mutual TLS)");
ABSL_FLAG(std::string, tls_client_key, "", "with --tls: PEM client private key (mutual TLS)");
ABSL_FLAG(std::string, tls_server_name, "", "with --tls: override of the server name checked against its certificate");
ABSL_FLAG(std::string, auth_token_file, "", "file holding the bearer token");
ABSL_FLAG(std::string, affinity_header, "x-stwam-session",
          "metadata key of the session-affinity routing key sent on every call of a session (empty: none)");
ABSL_FLAG(int, act_timeout_ms, 0,
          "deadline of one Act call in ms; 0: the client's default (stwam-sim 60000, stwam-piper 10000, "
          "stwam-loadgen none)");
ABSL_FLAG(int, connect_timeout_s, 60, "how long to wait for the server to become ready");

namespace stwam::client {

absl::StatusOr<ClientOptions> ClientOptionsFromFlags(const ConnectionDefaults& defaults) {
  ClientOptions o;
  o.target = absl::GetFlag(FLAGS_server);
  if (o.target.empty()) return absl::InvalidArgumentError("--server must not be empty");
  o.use_tls = absl::GetFlag(FLAGS_tls);
  o.tls_root_certs_file = absl::GetFlag(FLAGS_tls_root_certs);
  o.tls_client_cert_file = absl::GetFlag(FLAGS_tls_client_cert);
  o.tls_client_key_file = absl::GetFlag(FLAGS_tls_client_key);
  o.tls_server_name = absl::GetFlag(FLAGS_tls_server_name);
  const bool tls_settings = !o.tls_root_certs_file.empty() || !o.tls_client_cert_file.empty() ||
                            !o.tls_client_key_file.empty() || !o.tls_server_name.empty();
  if (tls_settings && !o.use_tls) {
    return absl::InvalidArgumentError(
        "--tls_root_certs, --tls_client_cert, --tls_client_key and --tls_server_name need --tls");
  }
  const int act_timeout_ms = absl::GetFlag(FLAGS_act_timeout_ms);
  const int connect_timeout_s = absl::GetFlag(FLAGS_connect_timeout_s);
  if (act_timeout_ms < 0) return absl::InvalidArgumentError("--act_timeout_ms must be >= 0");
  if (connect_timeout_s < 0) return absl::InvalidArgumentError("--connect_timeout_s must be >= 0");
  o.act_timeout = act_timeout_ms > 0 ? std::chrono::milliseconds(act_timeout_ms) : defaults.act_timeout;
  o.connect_timeout = std::chrono::seconds(connect_timeout_s);
  o.affinity_header = absl::GetFlag(FLAGS_affinity_header);
  o.client_name = defaults.client_name;
  if (const std::string path = absl::GetFlag(FLAGS_auth_token_file); !path.empty()) {
    absl::StatusOr<std::string> token = ReadTokenFile(path);
    if (!token.ok()) return token.status();
    o.auth_token = *std::move(token);
  }
  return o;
}

}  // namespace stwam::client
