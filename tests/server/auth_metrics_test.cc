#include <gtest/gtest.h>

#include <cstdio>
#include <fstream>
#include <string>
#include <vector>

#include "server/auth.h"
#include "server/logging.h"
#include "server/metrics.h"

namespace stwam::server {
namespace {

TEST(Auth, ConstantTimeEquals) {
  EXPECT_TRUE(ConstantTimeEquals("secret", "secret"));
  EXPECT_FALSE(ConstantTimeEquals("secret", "secreT"));
  EXPECT_FALSE(ConstantTimeEquals("secret", "secret2"));
  EXPECT_FALSE(ConstantTimeEquals("", "x"));
  EXPECT_TRUE(ConstantTimeEquals("", ""));
}

TEST(Auth, BearerToken) {
  TokenAuthenticator off;
  EXPECT_TRUE(off.Check(std::nullopt).ok());
  TokenAuthenticator auth("s3cret");
  EXPECT_TRUE(auth.Check("Bearer s3cret").ok());
  EXPECT_EQ(auth.Check(std::nullopt).code(), absl::StatusCode::kUnauthenticated);
  EXPECT_EQ(auth.Check("Bearer wrong").code(), absl::StatusCode::kUnauthenticated);
  EXPECT_EQ(auth.Check("Basic s3cret").code(), absl::StatusCode::kUnauthenticated);
  EXPECT_EQ(auth.Check("Bearer s3cret2").code(), absl::StatusCode::kUnauthenticated);
}

TEST(Auth, TokenFile) {
  const std::string path = ::testing::TempDir() + "/stwam_token_test";
  { std::ofstream(path) << "  tok-123 \n"; }
  auto a = TokenAuthenticator::FromFile(path);
  ASSERT_TRUE(a.ok());
  EXPECT_TRUE(a->Check("Bearer tok-123").ok());
  { std::ofstream(path) << "\n"; }
  EXPECT_EQ(TokenAuthenticator::FromFile(path).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(TokenAuthenticator::FromFile(path + ".missing").status().code(), absl::StatusCode::kNotFound);
  std::remove(path.c_str());
}

TEST(Auth, IdentitiesFromTheTokenFile) {
  const std::string path = ::testing::TempDir() + "/stwam_tokens_test";
  {
    std::ofstream(path) << "# lab tokens\n"
                           "alice  tok-alice-0123456789\n"
                           "\n"
                           "bob\ttok-bob\n"
                           "tok-anon-0123456789\n";
  }
  auto a = TokenAuthenticator::FromFile(path);
  ASSERT_TRUE(a.ok()) << a.status();
  EXPECT_EQ(a->size(), 3u);
  EXPECT_EQ(*a->Authenticate("Bearer tok-alice-0123456789"), "alice");
  EXPECT_EQ(*a->Authenticate("Bearer tok-bob"), "bob");
  EXPECT_EQ(*a->Authenticate("Bearer tok-anon-0123456789"), "token5");  // Named after its line.
  EXPECT_EQ(a->Authenticate("Bearer tok-alice").status().code(), absl::StatusCode::kUnauthenticated);
  EXPECT_EQ(a->Authenticate("Bearer ").status().code(), absl::StatusCode::kUnauthenticated);
  EXPECT_EQ(a->WeakIdentities(16), std::vector<std::string>{"bob"});
  // Malformed and ambiguous files are refused with the line or the identity.
  { std::ofstream(path) << "alice tok-1 extra\n"; }
  EXPECT_NE(TokenAuthenticator::FromFile(path).status().message().find("line 1"), std::string::npos);
  { std::ofstream(path) << "alice tok-1\nalice tok-2\n"; }
  EXPECT_NE(TokenAuthenticator::FromFile(path).status().message().find("identity 'alice' is given twice"),
            std::string::npos);
  { std::ofstream(path) << "alice tok-1\nbob tok-1\n"; }
  EXPECT_NE(TokenAuthenticator::FromFile(path).status().message().find("repeats the token"), std::string::npos);
  { std::ofstream(path) << "# only a comment\n\n"; }
  EXPECT_EQ(TokenAuthenticator::FromFile(path).status().code(), absl::StatusCode::kInvalidArgument);
  std::remove(path.c_str());
}

TEST(Auth, DisabledMeansAnonymous) {
  TokenAuthenticator off;
  EXPECT_FALSE(off.enabled());
  EXPECT_EQ(*off.Authenticate(std::nullopt), "");
  EXPECT_EQ(*TokenAuthenticator("s3cret").Authenticate("Bearer s3cret"), "default");
}

TEST(Metrics, ExposesTheDocumentedSeries) {
  Metrics m;
  m.ObserveRequest("Act", absl::StatusCode::kOk, 0.004);
  m.ObserveRequest("Act", absl::StatusCode::kInvalidArgument, 0.0005);
  m.AddFrames(3);
  m.SetSessionsActive(2);
  m.SetModelReady(true);
  m.OnQueueDepth(5);
  m.OnQueueWait(0.002);
  StageTimings t;
  t.denoise = 30;
  t.total = 42;
  m.OnBatch(4, t);
  const std::string text = m.Serialize();
  for (const char* needle : {
           "stwam_request_duration_seconds_bucket{code=\"OK\",rpc=\"Act\",le=\"0.005\"} 1",
           "stwam_requests_total{code=\"INVALID_ARGUMENT\",rpc=\"Act\"} 1",
           "stwam_queue_duration_seconds_count 1",
           "stwam_inference_duration_seconds_bucket{stage=\"total\",le=\"0.05\"} 1",
           "stwam_inference_duration_seconds_bucket{stage=\"denoise\",le=\"0.02\"} 0",
           "stwam_batch_size_bucket{le=\"4\"} 1",
           "stwam_frames_total 3",
           "stwam_sessions_active 2",
           "stwam_queue_depth 5",
           "stwam_model_ready 1",
           "stwam_request_duration_seconds_bucket{code=\"OK\",rpc=\"Act\",le=\"10\"} 1",
           "stwam_request_duration_seconds_bucket{code=\"OK\",rpc=\"Act\",le=\"0.001\"} 0",
       }) {
    EXPECT_NE(text.find(needle), std::string::npos) << "missing: " << needle << "\n" << text;
  }
}

TEST(Logging, JsonEscapeAndFormats) {
  EXPECT_EQ(JsonEscape("a\"b\\c\n\x01"), "a\\\"b\\\\c\\n\\u0001");
  EXPECT_TRUE(ConfigureLogging("json", "info").ok());
  EXPECT_TRUE(ConfigureLogging("text", "warn").ok());
  EXPECT_EQ(ConfigureLogging("xml", "info").code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(ConfigureLogging("text", "loud").code(), absl::StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace stwam::server
