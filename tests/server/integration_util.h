// Shared helpers of the server integration suites: a gRPC client of the tiny preset's API,
// observations, status matchers, a server launcher, and a throw-away PKI made with openssl.
#pragma once

#include <gtest/gtest.h>

#include <chrono>
#include <cmath>
#include <cstdlib>
#include <ctime>
#include <fstream>
#include <memory>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include "server_process.h"

namespace stwam::server::testing {

namespace v1 = stwam::v1;
using std::chrono::seconds;

#define REQUIRE_SERVER_BINARY()                                                   \
  do {                                                                            \
    if (ServerBinary().empty()) GTEST_SKIP() << "this build has no stwam-server"; \
  } while (0)

constexpr int kW = 48, kH = 64;  // Tiny preset: cameras "front" and "wrist", 48x64 each.

inline std::string Pixels(int variant, int w = kW, int h = kH) {
  std::string d(static_cast<size_t>(w) * h * 3, '\0');
  for (int r = 0; r < h; ++r)
    for (int c = 0; c < w; ++c)
      for (int ch = 0; ch < 3; ++ch) {
        d[(static_cast<size_t>(r) * w + c) * 3 + ch] =
            static_cast<char>((r * 7 + c * 3 + ch * 50 + variant * 41) & 255);
      }
  return d;
}

inline v1::CameraImage Camera(const std::string& name, const std::string& data, int w = kW, int h = kH,
                              v1::ImageEncoding enc = v1::RAW_RGB8) {
  v1::CameraImage img;
  img.set_camera(name);
  img.set_encoding(enc);
  img.set_width(w);
  img.set_height(h);
  img.set_data(data);
  return img;
}

// An observation whose images and state are determined by `variant`.
inline v1::Observation Obs(int64_t step, int variant, std::optional<uint64_t> seed = std::nullopt) {
  v1::Observation o;
  o.set_step(step);
  *o.add_images() = Camera("front", Pixels(variant));
  *o.add_images() = Camera("wrist", Pixels(variant + 100));
  for (int i = 0; i < 8; ++i) o.add_state(0.1f * static_cast<float>(i) - 0.05f * static_cast<float>(variant % 7));
  if (seed) o.set_noise_seed(*seed);
  return o;
}

class Client {
 public:
  explicit Client(std::shared_ptr<grpc::Channel> channel, std::string token = "")
      : stub_(v1::PolicyService::NewStub(std::move(channel))), token_(std::move(token)) {}

  v1::PolicyService::Stub* stub() { return stub_.get(); }

  void Prepare(grpc::ClientContext* ctx) {
    ctx->set_deadline(std::chrono::system_clock::now() + seconds(60));
    if (!token_.empty()) ctx->AddMetadata("authorization", "Bearer " + token_);
  }

  grpc::Status Create(const std::string& instruction, std::string* id) {
    grpc::ClientContext ctx;
    Prepare(&ctx);
    v1::CreateSessionRequest req;
    req.set_instruction(instruction);
    req.set_client_name("test");
    v1::CreateSessionResponse resp;
    grpc::Status st = stub_->CreateSession(&ctx, req, &resp);
    *id = resp.session_id();
    return st;
  }
  std::string MustCreate(const std::string& instruction = "pick up the red block") {
    std::string id;
    grpc::Status st = Create(instruction, &id);
    EXPECT_TRUE(st.ok()) << st.error_message();
    return id;
  }

  grpc::Status Act(const std::string& id, const v1::Observation& obs, v1::ActionChunk* chunk,
                   const v1::RealTimeChunking* rtc = nullptr) {
    grpc::ClientContext ctx;
    Prepare(&ctx);
    v1::ActRequest req;
    req.set_session_id(id);
    *req.mutable_observation() = obs;
    if (rtc) *req.mutable_rtc() = *rtc;
    return stub_->Act(&ctx, req, chunk);
  }
  v1::ActionChunk MustAct(const std::string& id, const v1::Observation& obs) {
    v1::ActionChunk chunk;
    grpc::Status st = Act(id, obs, &chunk);
    EXPECT_TRUE(st.ok()) << st.error_message();
    return chunk;
  }

  grpc::Status Push(const std::string& id, const std::vector<v1::Observation>& frames,
                    v1::PushFramesResponse* resp = nullptr) {
    grpc::ClientContext ctx;
    Prepare(&ctx);
    v1::PushFramesRequest req;
    req.set_session_id(id);
    for (const auto& f : frames) *req.add_frames() = f;
    v1::PushFramesResponse local;
    return stub_->PushFrames(&ctx, req, resp ? resp : &local);
  }

  grpc::Status Reset(const std::string& id, std::optional<std::string> instruction, uint64_t* episode = nullptr) {
    grpc::ClientContext ctx;
    Prepare(&ctx);
    v1::ResetSessionRequest req;
    req.set_session_id(id);
    if (instruction) req.set_instruction(*instruction);
    v1::ResetSessionResponse resp;
    grpc::Status st = stub_->ResetSession(&ctx, req, &resp);
    if (episode) *episode = resp.episode();
    return st;
  }

  grpc::Status Close(const std::string& id) {
    grpc::ClientContext ctx;
    Prepare(&ctx);
    v1::CloseSessionRequest req;
    req.set_session_id(id);
    v1::CloseSessionResponse resp;
    return stub_->CloseSession(&ctx, req, &resp);
  }

  grpc::Status Info(v1::PolicyInfo* info) {
    grpc::ClientContext ctx;
    Prepare(&ctx);
    return stub_->GetPolicyInfo(&ctx, v1::GetPolicyInfoRequest(), info);
  }

 private:
  std::unique_ptr<v1::PolicyService::Stub> stub_;
  std::string token_;
};

inline double MaxAbsDiff(const v1::ActionChunk& a, const v1::ActionChunk& b) {
  if (a.actions_size() != b.actions_size()) return INFINITY;
  double m = 0;
  for (int i = 0; i < a.actions_size(); ++i) m = std::max(m, std::abs(double(a.actions(i)) - b.actions(i)));
  return m;
}

// Same chunk up to float rounding (batched kernels may sum in another order).
constexpr double kTol = 1e-4;

inline ::testing::AssertionResult StatusIs(const grpc::Status& st, grpc::StatusCode code, const std::string& needle) {
  if (st.error_code() != code) {
    return ::testing::AssertionFailure() << "code " << st.error_code() << " (" << st.error_message() << "), wanted "
                                         << code;
  }
  if (st.error_message().find(needle) == std::string::npos) {
    return ::testing::AssertionFailure() << "message '" << st.error_message() << "' lacks '" << needle << "'";
  }
  return ::testing::AssertionSuccess();
}

inline std::unique_ptr<ServerProcess> StartServer(
    const std::vector<std::string>& args,
    std::shared_ptr<grpc::ChannelCredentials> creds = grpc::InsecureChannelCredentials()) {
  auto server = std::make_unique<ServerProcess>();
  std::string error;
  if (!server->Start(args, &error)) {
    ADD_FAILURE() << error;
    return nullptr;
  }
  if (!server->WaitServing(seconds(120), creds)) {
    ADD_FAILURE() << "server never became SERVING:\n" << server->log();
    return nullptr;
  }
  return server;
}

// ---------------------------------------------------------------------------------------------
// TLS: certificates made with the openssl command line for each run.

struct Pki {
  TempDir dir;
  bool ok = false;
  std::string File(const std::string& n) const { return dir.File(n); }
  std::string Read(const std::string& n) const {
    std::ifstream in(File(n));
    std::ostringstream ss;
    ss << in.rdbuf();
    return ss.str();
  }
};

inline bool Run(const std::string& cmd) { return std::system((cmd + " >/dev/null 2>&1").c_str()) == 0; }

// The UTC time `days` days ago in OpenSSL's YYYYMMDDHHMMSSZ form.
inline std::string UtcDaysAgo(int days) {
  const std::time_t t = std::time(nullptr) - static_cast<std::time_t>(days) * 86400;
  std::tm tm{};
  gmtime_r(&t, &tm);
  char buf[32];
  std::strftime(buf, sizeof(buf), "%Y%m%d%H%M%SZ", &tm);
  return buf;
}

inline std::unique_ptr<Pki> MakePki() {
  auto pki = std::make_unique<Pki>();
  const std::string d = pki->dir.path();
  auto ca = [&](const std::string& name) {
    return Run("openssl req -x509 -newkey rsa:2048 -nodes -days 2 -subj /CN=" + name + " -keyout " + d + "/" + name +
               ".key -out " + d + "/" + name + ".pem");
  };
  auto leaf = [&](const std::string& name, const std::string& ca_name, const std::string& ext) {
    std::ofstream(d + "/" + name + ".ext") << ext << "\n";
    return Run("openssl req -newkey rsa:2048 -nodes -subj /CN=" + name + " -keyout " + d + "/" + name + ".key -out " +
               d + "/" + name + ".csr") &&
           Run("openssl x509 -req -days 2 -in " + d + "/" + name + ".csr -CA " + d + "/" + ca_name + ".pem -CAkey " +
               d + "/" + ca_name + ".key -CAcreateserial -extfile " + d + "/" + name + ".ext -out " + d + "/" + name +
               ".pem");
  };
  auto expired = [&](const std::string& name, const std::string& ca_name, const std::string& ext) {
    // Valid for a day that ended yesterday. OpenSSL >= 3.4 takes explicit dates (and refuses a
    // negative -days); older ones only -days -1.
    std::ofstream(d + "/" + name + ".ext") << ext << "\n";
    const std::string sign = "openssl x509 -req -in " + d + "/" + name + ".csr -CA " + d + "/" + ca_name +
                             ".pem -CAkey " + d + "/" + ca_name + ".key -CAcreateserial -extfile " + d + "/" + name +
                             ".ext -out " + d + "/" + name + ".pem";
    return Run("openssl req -newkey rsa:2048 -nodes -subj /CN=" + name + " -keyout " + d + "/" + name + ".key -out " +
               d + "/" + name + ".csr") &&
           (Run(sign + " -not_before " + UtcDaysAgo(2) + " -not_after " + UtcDaysAgo(1)) || Run(sign + " -days -1"));
  };
  pki->ok = ca("ca") && ca("other_ca") && leaf("server", "ca", "subjectAltName=IP:127.0.0.1,DNS:localhost") &&
            leaf("client", "ca", "extendedKeyUsage=clientAuth") &&
            leaf("rogue", "other_ca", "extendedKeyUsage=clientAuth") &&
            leaf("client2", "ca", "extendedKeyUsage=clientAuth") &&
            expired("expired_client", "ca", "extendedKeyUsage=clientAuth") &&
            expired("expired_server", "ca", "subjectAltName=IP:127.0.0.1,DNS:localhost");
  return pki;
}

inline std::shared_ptr<grpc::ChannelCredentials> Tls(const Pki& pki, const std::string& ca,
                                                     const std::string& client = "") {
  grpc::SslCredentialsOptions o;
  o.pem_root_certs = pki.Read(ca + ".pem");
  if (!client.empty()) {
    o.pem_cert_chain = pki.Read(client + ".pem");
    o.pem_private_key = pki.Read(client + ".key");
  }
  return grpc::SslCredentials(o);
}

inline bool InfoOk(const ServerProcess& server, std::shared_ptr<grpc::ChannelCredentials> creds) {
  Client c(server.Channel(std::move(creds)));
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + seconds(5));
  v1::PolicyInfo info;
  return c.stub()->GetPolicyInfo(&ctx, v1::GetPolicyInfoRequest(), &info).ok();
}

}  // namespace stwam::server::testing
