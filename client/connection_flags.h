// The command-line flags every client of the policy server shares (stwam-sim, stwam-piper,
// stwam-loadgen), defined once here, and the ClientOptions they make:
//   --server             host:port (any gRPC target URI)
//   --tls                TLS to the server; --tls_root_certs (PEM roots; empty: the system's),
//                        --tls_client_cert and --tls_client_key (mutual TLS), --tls_server_name
//   --auth_token_file    file holding the bearer token
//   --affinity_header    metadata key of the session-affinity key (empty: none)
//   --act_timeout_ms     deadline of one Act call (0: the client's own default)
//   --connect_timeout_s  how long Connect waits for the server to become ready
// A binary has these flags when it links stwam_connection_flags; it parses them with
// stwam::ParseFlags (common/flags.h) like its own.
#pragma once

#include <chrono>
#include <string>

#include "absl/status/statusor.h"
#include "client/policy_client.h"

namespace stwam::client {

// What the clients choose differently, for flags left at their defaults.
struct ConnectionDefaults {
  std::string client_name = "stwam_client";      // ClientOptions::client_name.
  std::chrono::milliseconds act_timeout{60000};  // The Act deadline for --act_timeout_ms=0.
};

// ClientOptions from the parsed connection flags and `defaults`; reads --auth_token_file.
// INVALID_ARGUMENT naming the flag for an empty --server, a negative timeout or TLS files without
// --tls; the error of ReadTokenFile for the token file. Reads process-wide flags: call after
// ParseFlags, from one thread at a time.
absl::StatusOr<ClientOptions> ClientOptionsFromFlags(const ConnectionDefaults& defaults);

}  // namespace stwam::client
