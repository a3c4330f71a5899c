// stwam-loadgen: N concurrent robot sessions against a stwam-server. Each session pushes one frame
// per control step at the control rate and asks for an action chunk every replan step, for a fixed
// duration; prints latency percentiles, chunks/s, errors and the server-side time split.
#include <grpcpp/grpcpp.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <map>
#include <mutex>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <random>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/parse.h"
#include "absl/flags/usage.h"
#include "stwam/v1/policy.grpc.pb.h"

ABSL_FLAG(std::string, target, "127.0.0.1:50051", "Server address.");
ABSL_FLAG(int32_t, sessions, 1, "Concurrent sessions (one thread each).");
ABSL_FLAG(double, duration_s, 10.0, "Measured duration.");
ABSL_FLAG(double, warmup_s, 1.0, "Run this long before measuring.");
ABSL_FLAG(double, control_hz, 0, "Control rate; 0 = the server's PolicyInfo.control_hz.");
ABSL_FLAG(int32_t, replan_steps, 0, "Query every this many steps; 0 = the server's recommendation.");
ABSL_FLAG(bool, push_frames, true, "Push a history frame at every non-query step.");
ABSL_FLAG(std::string, encoding, "raw", "Image encoding: raw, jpeg or png.");
ABSL_FLAG(std::string, instruction, "put the red block in the bowl", "Instruction for every session.");
ABSL_FLAG(double, deadline_ms, 0, "Per-Act deadline (0 = none).");
ABSL_FLAG(std::string, auth_token_file, "", "Bearer token file.");
ABSL_FLAG(std::string, tls_ca, "", "PEM CA of the server certificate (enables TLS).");
ABSL_FLAG(std::string, tls_cert, "", "PEM client certificate (mutual TLS).");
ABSL_FLAG(std::string, tls_key, "", "PEM client key (mutual TLS).");
ABSL_FLAG(bool, json, false, "Print one JSON object instead of text.");
ABSL_FLAG(std::string, affinity_header, "x-stwam-session",
          "Metadata key of the session-affinity routing key sent on CreateSession and every later call of "
          "the session (a fresh random key per session; see proto/stwam/v1/policy.proto). Empty = send none.");

namespace {

using Clock = std::chrono::steady_clock;
namespace v1 = stwam::v1;

std::string ReadFileOrDie(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) {
    std::fprintf(stderr, "stwam-loadgen: cannot read %s\n", path.c_str());
    std::exit(2);
  }
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

struct Sample {
  double client_ms, server_ms, inference_ms, queue_ms;
  int batch_size;
};

struct Shared {
  std::mutex mu;
  std::vector<Sample> samples;
  std::map<std::string, int> errors;  // "CODE: message" -> count.
  int64_t frames = 0;
  int64_t steps = 0;
  int sessions_created = 0;
  int sessions_failed = 0;  // Sessions with at least one failed call.
};

std::string CodeName(grpc::StatusCode c) {
  static const char* kNames[] = {
      "OK",        "CANCELLED",      "UNKNOWN",           "INVALID_ARGUMENT",   "DEADLINE_EXCEEDED",
      "NOT_FOUND", "ALREADY_EXISTS", "PERMISSION_DENIED", "RESOURCE_EXHAUSTED", "FAILED_PRECONDITION",
      "ABORTED",   "OUT_OF_RANGE",   "UNIMPLEMENTED",     "INTERNAL",           "UNAVAILABLE",
      "DATA_LOSS", "UNAUTHENTICATED"};
  const int i = static_cast<int>(c);
  return i >= 0 && i < 17 ? kNames[i] : "CODE_" + std::to_string(i);
}

double Percentile(std::vector<double> v, double p) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const double rank = p / 100.0 * (v.size() - 1);
  const size_t lo = static_cast<size_t>(rank);
  const size_t hi = std::min(lo + 1, v.size() - 1);
  return v[lo] + (v[hi] - v[lo]) * (rank - lo);
}

double Mean(const std::vector<double>& v) {
  double s = 0;
  for (double x : v) s += x;
  return v.empty() ? 0 : s / v.size();
}

// Synthetic camera images, one per camera, encoded once.
std::vector<v1::CameraImage> MakeImages(const v1::PolicyInfo& info, const std::string& encoding, uint32_t seed) {
  std::mt19937 rng(seed);
  std::vector<v1::CameraImage> out;
  for (const auto& cam : info.cameras()) {
    cv::Mat rgb(cam.height(), cam.width(), CV_8UC3);
    for (int r = 0; r < rgb.rows; ++r)
      for (int c = 0; c < rgb.cols; ++c)
        rgb.at<cv::Vec3b>(r, c) =
            cv::Vec3b(static_cast<uchar>((r * 3 + rng() % 16) & 255), static_cast<uchar>((c * 2 + rng() % 16) & 255),
                      static_cast<uchar>(rng() & 255));
    v1::CameraImage img;
    img.set_camera(cam.name());
    img.set_width(cam.width());
    img.set_height(cam.height());
    if (encoding == "raw") {
      img.set_encoding(v1::RAW_RGB8);
      img.set_data(reinterpret_cast<const char*>(rgb.data), rgb.total() * 3);
    } else {
      std::vector<uchar> buf;
      cv::imencode(encoding == "png" ? ".png" : ".jpg", rgb, buf);  // Channel order does not matter here.
      img.set_encoding(encoding == "png" ? v1::PNG : v1::JPEG);
      img.set_data(reinterpret_cast<const char*>(buf.data()), buf.size());
    }
    out.push_back(std::move(img));
  }
  return out;
}

void AddAuth(grpc::ClientContext* ctx, const std::string& token) {
  if (!token.empty()) ctx->AddMetadata("authorization", "Bearer " + token);
}

// A client-chosen routing key: 128 random bits as 32 lowercase hex characters. Not the session id
// (that is a secret and does not exist before CreateSession returns).
std::string NewAffinityKey() {
  std::random_device rd;
  char buf[33];
  std::snprintf(buf, sizeof(buf), "%08x%08x%08x%08x", rd(), rd(), rd(), rd());
  return buf;
}

void RunSession(int index, v1::PolicyService::Stub* stub, const v1::PolicyInfo& info, const std::string& token,
                double hz, int replan, Clock::time_point measure_from, Clock::time_point end, Shared* shared) {
  bool failed = false;
  auto record_error = [&](const grpc::Status& st, const char* rpc) {
    std::lock_guard<std::mutex> lock(shared->mu);
    shared->errors[std::string(rpc) + " " + CodeName(st.error_code()) + ": " + st.error_message()]++;
    if (!failed) shared->sessions_failed++;
    failed = true;
  };
  // Every call of this session carries the same routing key, so a proxy that hashes on it keeps
  // the whole session (CreateSession included) on one replica.
  const std::string affinity_header = absl::GetFlag(FLAGS_affinity_header);
  const std::string affinity_key = affinity_header.empty() ? "" : NewAffinityKey();
  auto prepare = [&](grpc::ClientContext* ctx) {
    AddAuth(ctx, token);
    if (!affinity_header.empty()) ctx->AddMetadata(affinity_header, affinity_key);
  };
  const auto images = MakeImages(info, absl::GetFlag(FLAGS_encoding), static_cast<uint32_t>(index + 1));
  v1::CreateSessionRequest creq;
  creq.set_instruction(absl::GetFlag(FLAGS_instruction));
  creq.set_client_name("loadgen-" + std::to_string(index));
  v1::CreateSessionResponse cresp;
  {
    grpc::ClientContext ctx;
    prepare(&ctx);
    grpc::Status st = stub->CreateSession(&ctx, creq, &cresp);
    if (!st.ok()) {
      record_error(st, "CreateSession");
      return;
    }
    std::lock_guard<std::mutex> lock(shared->mu);
    shared->sessions_created++;
  }
  const std::string sid = cresp.session_id();
  std::mt19937 rng(static_cast<uint32_t>(index * 7919 + 1));
  std::uniform_real_distribution<float> state_dist(-1, 1);
  const auto period = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(1.0 / hz));
  auto next = Clock::now();
  for (int64_t step = 0; Clock::now() < end; ++step) {
    std::this_thread::sleep_until(next);
    next = std::max(next + period, Clock::now());  // When behind, run as fast as the server allows.
    v1::Observation obs;
    obs.set_step(step);
    for (const auto& img : images) *obs.add_images() = img;
    for (int i = 0; i < info.state_dim(); ++i) obs.add_state(state_dist(rng));
    const bool measured = Clock::now() >= measure_from;
    if (step % replan == 0) {
      v1::ActRequest req;
      req.set_session_id(sid);
      *req.mutable_observation() = std::move(obs);
      v1::ActionChunk chunk;
      grpc::ClientContext ctx;
      prepare(&ctx);
      if (const double d = absl::GetFlag(FLAGS_deadline_ms); d > 0) {
        ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::microseconds(static_cast<int64_t>(d * 1e3)));
      }
      const auto t0 = Clock::now();
      grpc::Status st = stub->Act(&ctx, req, &chunk);
      const double ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
      if (!st.ok()) {
        if (measured) record_error(st, "Act");
        continue;
      }
      if (measured) {
        std::lock_guard<std::mutex> lock(shared->mu);
        shared->samples.push_back({ms, chunk.timings().server_ms(), chunk.timings().inference_ms(),
                                   chunk.timings().queue_ms(), chunk.timings().batch_size()});
        shared->steps++;
        shared->frames++;
      }
    } else if (absl::GetFlag(FLAGS_push_frames)) {
      v1::PushFramesRequest req;
      req.set_session_id(sid);
      *req.add_frames() = std::move(obs);
      v1::PushFramesResponse resp;
      grpc::ClientContext ctx;
      prepare(&ctx);
      grpc::Status st = stub->PushFrames(&ctx, req, &resp);
      if (measured) {
        std::lock_guard<std::mutex> lock(shared->mu);
        shared->steps++;
        if (st.ok()) shared->frames++;
      }
      if (!st.ok() && measured) record_error(st, "PushFrames");
    } else if (measured) {
      std::lock_guard<std::mutex> lock(shared->mu);
      shared->steps++;
    }
  }
  grpc::ClientContext ctx;
  prepare(&ctx);
  v1::CloseSessionRequest close;
  close.set_session_id(sid);
  v1::CloseSessionResponse close_resp;
  if (grpc::Status st = stub->CloseSession(&ctx, close, &close_resp); !st.ok()) record_error(st, "CloseSession");
}

}  // namespace

int main(int argc, char** argv) {
  absl::SetProgramUsageMessage("Load generator for stwam-server. Example: stwam-loadgen --sessions 8 --duration_s 20");
  absl::ParseCommandLine(argc, argv);
  const int n = absl::GetFlag(FLAGS_sessions);
  const std::string encoding = absl::GetFlag(FLAGS_encoding);
  if (n < 1 || (encoding != "raw" && encoding != "jpeg" && encoding != "png")) {
    std::fprintf(stderr, "stwam-loadgen: --sessions must be >= 1 and --encoding raw, jpeg or png\n");
    return 2;
  }
  std::string token;
  if (const auto path = absl::GetFlag(FLAGS_auth_token_file); !path.empty()) {
    token = ReadFileOrDie(path);
    token.erase(token.find_last_not_of(" \t\r\n") + 1);
  }
  std::shared_ptr<grpc::ChannelCredentials> creds = grpc::InsecureChannelCredentials();
  if (const auto ca = absl::GetFlag(FLAGS_tls_ca); !ca.empty()) {
    grpc::SslCredentialsOptions o;
    o.pem_root_certs = ReadFileOrDie(ca);
    if (!absl::GetFlag(FLAGS_tls_cert).empty()) {
      o.pem_cert_chain = ReadFileOrDie(absl::GetFlag(FLAGS_tls_cert));
      o.pem_private_key = ReadFileOrDie(absl::GetFlag(FLAGS_tls_key));
    }
    creds = grpc::SslCredentials(o);
  }
  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(64 << 20);
  args.SetMaxSendMessageSize(64 << 20);
  auto channel = grpc::CreateCustomChannel(absl::GetFlag(FLAGS_target), creds, args);
  auto stub = v1::PolicyService::NewStub(channel);

  v1::PolicyInfo info;
  {
    grpc::ClientContext ctx;
    AddAuth(&ctx, token);
    ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(30));
    grpc::Status st = stub->GetPolicyInfo(&ctx, v1::GetPolicyInfoRequest(), &info);
    if (!st.ok()) {
      std::fprintf(stderr, "stwam-loadgen: GetPolicyInfo failed: %s %s\n", CodeName(st.error_code()).c_str(),
                   st.error_message().c_str());
      return 1;
    }
  }
  const double hz = absl::GetFlag(FLAGS_control_hz) > 0 ? absl::GetFlag(FLAGS_control_hz) : info.control_hz();
  const int replan = absl::GetFlag(FLAGS_replan_steps) > 0 ? absl::GetFlag(FLAGS_replan_steps) : info.replan_steps();
  const double duration = absl::GetFlag(FLAGS_duration_s);
  const auto start = Clock::now();
  const auto measure_from =
      start + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(absl::GetFlag(FLAGS_warmup_s)));
  const auto end = measure_from + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(duration));

  Shared shared;
  std::vector<std::thread> threads;
  for (int i = 0; i < n; ++i) {
    threads.emplace_back(RunSession, i, stub.get(), std::cref(info), std::cref(token), hz, std::max(1, replan),
                         measure_from, end, &shared);
  }
  for (auto& t : threads) t.join();
  const double measured_s = std::chrono::duration<double>(Clock::now() - measure_from).count();

  std::vector<double> client, server, inference, queue, batch;
  for (const auto& s : shared.samples) {
    client.push_back(s.client_ms);
    server.push_back(s.server_ms);
    inference.push_back(s.inference_ms);
    queue.push_back(s.queue_ms);
    batch.push_back(s.batch_size);
  }
  int errors = 0;
  for (const auto& [k, v] : shared.errors) errors += v;
  nlohmann::json j;
  j["target"] = absl::GetFlag(FLAGS_target);
  j["model"] = info.model_name();
  j["device"] = info.device();
  j["sessions"] = n;
  j["duration_s"] = measured_s;
  j["control_hz"] = hz;
  j["replan_steps"] = replan;
  j["encoding"] = encoding;
  j["chunks"] = shared.samples.size();
  j["chunks_per_s"] = shared.samples.size() / measured_s;
  j["frames_per_s"] = shared.frames / measured_s;
  j["steps_per_s_per_session"] = shared.steps / measured_s / n;
  j["latency_ms"] = {{"p50", Percentile(client, 50)},
                     {"p90", Percentile(client, 90)},
                     {"p99", Percentile(client, 99)},
                     {"mean", Mean(client)},
                     {"max", client.empty() ? 0.0 : *std::max_element(client.begin(), client.end())}};
  j["server_ms_mean"] = Mean(server);
  j["inference_ms_mean"] = Mean(inference);
  j["queue_ms_mean"] = Mean(queue);
  j["batch_size_mean"] = Mean(batch);
  // What the server adds over the bare model call, and what the network/client adds on top.
  j["server_overhead_ms_mean"] = Mean(server) - Mean(inference);
  j["client_overhead_ms_mean"] = Mean(client) - Mean(server);
  j["errors"] = errors;
  j["sessions_created"] = shared.sessions_created;
  j["sessions_failed"] = shared.sessions_failed;
  j["affinity_header"] = absl::GetFlag(FLAGS_affinity_header);
  j["error_kinds"] = shared.errors;
  if (absl::GetFlag(FLAGS_json)) {
    std::printf("%s\n", j.dump().c_str());
  } else {
    std::printf("stwam-loadgen: %d session(s), %.1f s, %.1f Hz, replan every %d, %s images, model %s on %s\n", n,
                measured_s, hz, replan, encoding.c_str(), info.model_name().c_str(), info.device().c_str());
    std::printf("  chunks: %zu (%.2f/s), frames %.1f/s, control steps %.1f/s per session\n", shared.samples.size(),
                shared.samples.size() / measured_s, shared.frames / measured_s, shared.steps / measured_s / n);
    std::printf("  Act latency ms: p50 %.2f  p90 %.2f  p99 %.2f  mean %.2f\n", Percentile(client, 50),
                Percentile(client, 90), Percentile(client, 99), Mean(client));
    std::printf("  server ms: total %.2f = inference %.2f + queue %.2f + other %.2f; mean batch %.2f\n", Mean(server),
                Mean(inference), Mean(queue), Mean(server) - Mean(inference) - Mean(queue), Mean(batch));
    std::printf("  sessions: %d created, %d with errors; errors: %d\n", shared.sessions_created, shared.sessions_failed,
                errors);
    for (const auto& [k, v] : shared.errors) std::printf("    %dx %s\n", v, k.c_str());
  }
  return errors == 0 ? 0 : 1;
}
