// ClientOptions from the shared connection flags: values, the client's defaults and the errors.
#include "client/connection_flags.h"

#include <gtest/gtest.h>
#include <unistd.h>

#include <cstdio>
#include <fstream>
#include <string>

#include "absl/flags/declare.h"
#include "absl/flags/flag.h"
#include "absl/flags/reflection.h"

ABSL_DECLARE_FLAG(std::string, server);
ABSL_DECLARE_FLAG(bool, tls);
ABSL_DECLARE_FLAG(std::string, tls_root_certs);
ABSL_DECLARE_FLAG(std::string, tls_server_name);
ABSL_DECLARE_FLAG(std::string, auth_token_file);
ABSL_DECLARE_FLAG(std::string, affinity_header);
ABSL_DECLARE_FLAG(int, act_timeout_ms);
ABSL_DECLARE_FLAG(int, connect_timeout_s);

namespace stwam::client {
namespace {

using std::chrono::milliseconds;

class ConnectionFlags : public ::testing::Test {
  absl::FlagSaver saver_;  // Every test starts from the flags' defaults.
};

TEST_F(ConnectionFlags, DefaultsGiveTheClientsOwnActDeadline) {
  auto o = ClientOptionsFromFlags({"stwam-piper", milliseconds(10000)});
  ASSERT_TRUE(o.ok()) << o.status();
  EXPECT_EQ(o->target, "127.0.0.1:50051");
  EXPECT_FALSE(o->use_tls);
  EXPECT_EQ(o->act_timeout, milliseconds(10000));
  EXPECT_EQ(o->connect_timeout, milliseconds(60000));
  EXPECT_EQ(o->affinity_header, "x-stwam-session");
  EXPECT_EQ(o->client_name, "stwam-piper");
  EXPECT_EQ(o->auth_token, "");
}

TEST_F(ConnectionFlags, FlagsSetEveryField) {
  const std::string token_file = ::testing::TempDir() + "/connection_flags_token_" + std::to_string(getpid());
  std::ofstream(token_file) << "  secret\n";
  absl::SetFlag(&FLAGS_server, "robot-gw:7000");
  absl::SetFlag(&FLAGS_tls, true);
  absl::SetFlag(&FLAGS_tls_root_certs, "/etc/ca.pem");
  absl::SetFlag(&FLAGS_tls_server_name, "policy.local");
  absl::SetFlag(&FLAGS_auth_token_file, token_file);
  absl::SetFlag(&FLAGS_affinity_header, "");
  absl::SetFlag(&FLAGS_act_timeout_ms, 250);
  absl::SetFlag(&FLAGS_connect_timeout_s, 5);
  auto o = ClientOptionsFromFlags({"stwam-sim", milliseconds(60000)});
  std::remove(token_file.c_str());
  ASSERT_TRUE(o.ok()) << o.status();
  EXPECT_EQ(o->target, "robot-gw:7000");
  EXPECT_TRUE(o->use_tls);
  EXPECT_EQ(o->tls_root_certs_file, "/etc/ca.pem");
  EXPECT_EQ(o->tls_server_name, "policy.local");
  EXPECT_EQ(o->auth_token, "secret");
  EXPECT_EQ(o->affinity_header, "");
  EXPECT_EQ(o->act_timeout, milliseconds(250));
  EXPECT_EQ(o->connect_timeout, milliseconds(5000));
}

TEST_F(ConnectionFlags, BadValuesNameTheFlag) {
  absl::SetFlag(&FLAGS_act_timeout_ms, -1);
  auto o = ClientOptionsFromFlags({});
  EXPECT_EQ(o.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(o.status().message(), "--act_timeout_ms must be >= 0");

  absl::SetFlag(&FLAGS_act_timeout_ms, 0);
  absl::SetFlag(&FLAGS_tls_root_certs, "/etc/ca.pem");
  o = ClientOptionsFromFlags({});
  EXPECT_EQ(o.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(o.status().message().find("need --tls"), std::string::npos) << o.status();

  absl::SetFlag(&FLAGS_tls_root_certs, "");
  absl::SetFlag(&FLAGS_server, "");
  o = ClientOptionsFromFlags({});
  EXPECT_EQ(o.status().message(), "--server must not be empty");

  absl::SetFlag(&FLAGS_server, "127.0.0.1:1");
  absl::SetFlag(&FLAGS_auth_token_file, ::testing::TempDir() + "/no_such_token_file");
  o = ClientOptionsFromFlags({});
  EXPECT_EQ(o.status().code(), absl::StatusCode::kNotFound);
}

}  // namespace
}  // namespace stwam::client
