#include "server/metrics_http.h"

#include <gtest/gtest.h>
#include <httplib.h>

#include <string>

#include "server/metrics.h"

namespace stwam::server {
namespace {

TEST(ParseListenAddress, HostPortForms) {
  std::string host;
  int port = -1;
  ASSERT_TRUE(ParseListenAddress("127.0.0.1:9090", &host, &port).ok());
  EXPECT_EQ(host, "127.0.0.1");
  EXPECT_EQ(port, 9090);
  ASSERT_TRUE(ParseListenAddress(":0", &host, &port).ok());
  EXPECT_EQ(host, "0.0.0.0");
  EXPECT_EQ(port, 0);
  ASSERT_TRUE(ParseListenAddress("[::1]:9100", &host, &port).ok());
  EXPECT_EQ(host, "::1");
  EXPECT_EQ(port, 9100);
  ASSERT_TRUE(ParseListenAddress("localhost:65535", &host, &port).ok());
  EXPECT_EQ(host, "localhost");
}

TEST(ParseListenAddress, RejectsMalformedAddressesNamingThem) {
  std::string host;
  int port = 0;
  for (const char* bad : {"9090", "host:", "host:x1", "host:65536", "host:-1", "[::1:80", "a]b:80"}) {
    const absl::Status st = ParseListenAddress(bad, &host, &port);
    EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument) << bad;
    EXPECT_NE(st.message().find(bad), std::string::npos) << st.message();
  }
}

TEST(MetricsHttpServer, ServesTheRegistryExpositionOnlyAtMetrics) {
  Metrics metrics;
  metrics.AddFrames(7);
  metrics.SetSessionsActive(3);
  auto server = MetricsHttpServer::Start("127.0.0.1:0", &metrics, 1);
  ASSERT_TRUE(server.ok()) << server.status();
  ASSERT_GT((*server)->port(), 0);

  httplib::Client client("127.0.0.1", (*server)->port());
  auto res = client.Get("/metrics");
  ASSERT_TRUE(res) << httplib::to_string(res.error());
  EXPECT_EQ(res->status, 200);
  EXPECT_EQ(res->get_header_value("Content-Type"), "text/plain; version=0.0.4; charset=utf-8");
  EXPECT_EQ(res->body, metrics.Serialize());
  EXPECT_NE(res->body.find("stwam_frames_total 7"), std::string::npos) << res->body;
  EXPECT_NE(res->body.find("stwam_sessions_active 3"), std::string::npos) << res->body;

  // Every scrape serializes the registry anew.
  metrics.AddFrames(5);
  res = client.Get("/metrics");
  ASSERT_TRUE(res);
  EXPECT_NE(res->body.find("stwam_frames_total 12"), std::string::npos) << res->body;

  res = client.Get("/");
  ASSERT_TRUE(res);
  EXPECT_EQ(res->status, 404);
  res = client.Post("/metrics", "x", "text/plain");
  ASSERT_TRUE(res);
  EXPECT_NE(res->status, 200);
}

TEST(MetricsHttpServer, ServesConcurrentScrapersAndStopsPromptly) {
  Metrics metrics;
  auto server = MetricsHttpServer::Start("127.0.0.1:0", &metrics, 2);
  ASSERT_TRUE(server.ok()) << server.status();
  const int port = (*server)->port();
  // A kept-alive connection holds one worker; a second client is still served by the other.
  httplib::Client a("127.0.0.1", port), b("127.0.0.1", port);
  a.set_keep_alive(true);
  ASSERT_TRUE(a.Get("/metrics"));
  auto res = b.Get("/metrics");
  ASSERT_TRUE(res);
  EXPECT_EQ(res->status, 200);
  const auto t0 = std::chrono::steady_clock::now();
  server->reset();
  EXPECT_LT(std::chrono::steady_clock::now() - t0, std::chrono::seconds(10));
  EXPECT_FALSE(httplib::Client("127.0.0.1", port).Get("/metrics"));
}

TEST(MetricsHttpServer, ReportsUnusableAddresses) {
  Metrics metrics;
  auto first = MetricsHttpServer::Start("127.0.0.1:0", &metrics);
  ASSERT_TRUE(first.ok()) << first.status();
  const std::string taken = "127.0.0.1:" + std::to_string((*first)->port());
  auto second = MetricsHttpServer::Start(taken, &metrics);
  ASSERT_FALSE(second.ok());
  EXPECT_EQ(second.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_NE(second.status().message().find(taken), std::string::npos) << second.status();
  EXPECT_EQ(MetricsHttpServer::Start("nowhere", &metrics).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(MetricsHttpServer::Start("127.0.0.1:0", &metrics, 0).status().code(), absl::StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace stwam::server
