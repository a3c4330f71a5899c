// stwam-loadgen: N concurrent robot sessions against a stwam-server. Each session pushes one frame
// per control step at the control rate and asks for an action chunk every replan step, for a fixed
// duration; prints latency percentiles, chunks/s, errors and the server-side time split.
// A client of the stwam_client library (channel, TLS, token, affinity key, image encoding), with
// its retries and session re-creation turned off: every failure the server answers is counted.
#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <map>
#include <memory>
#include <mutex>
#include <nlohmann/json.hpp>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/status/status.h"
#include "client/connection_flags.h"
#include "client/image_encoding.h"
#include "client/policy_client.h"
#include "common/flags.h"

ABSL_FLAG(int32_t, sessions, 1, "Concurrent sessions (one thread each).");
ABSL_FLAG(double, duration_s, 10.0, "Measured duration.");
ABSL_FLAG(double, warmup_s, 1.0, "Run this long before measuring.");
ABSL_FLAG(double, control_hz, 0, "Control rate; 0 = the server's PolicyInfo.control_hz.");
ABSL_FLAG(int32_t, replan_steps, 0, "Query every this many steps; 0 = the server's recommendation.");
ABSL_FLAG(bool, push_frames, true, "Push a history frame at every non-query step.");
ABSL_FLAG(std::string, encoding, "raw", "Image encoding: raw, jpeg or png.");
ABSL_FLAG(std::string, instruction, "put the red block in the bowl", "Instruction for every session.");
ABSL_FLAG(bool, json, false, "Print one JSON object instead of text.");

namespace {

using Clock = std::chrono::steady_clock;
namespace client = stwam::client;
namespace v1 = stwam::v1;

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

// Synthetic camera images, one per camera at its announced size, encoded once.
absl::StatusOr<std::vector<v1::CameraImage>> MakeImages(const v1::PolicyInfo& info, const client::EncodeOptions& encode,
                                                        uint32_t seed) {
  std::mt19937 rng(seed);
  std::vector<v1::CameraImage> out;
  for (const auto& cam : info.cameras()) {
    std::vector<uint8_t> rgb(static_cast<size_t>(cam.width()) * cam.height() * 3);
    for (int r = 0; r < cam.height(); ++r) {
      for (int c = 0; c < cam.width(); ++c) {
        uint8_t* px = &rgb[(static_cast<size_t>(r) * cam.width() + c) * 3];
        px[0] = static_cast<uint8_t>((r * 3 + rng() % 16) & 255);
        px[1] = static_cast<uint8_t>((c * 2 + rng() % 16) & 255);
        px[2] = static_cast<uint8_t>(rng() & 255);
      }
    }
    auto img = client::EncodeCameraImage(cam.name(), {rgb.data(), cam.width(), cam.height()}, cam.width(), cam.height(),
                                         encode);
    if (!img.ok()) return img.status();
    out.push_back(std::move(*img));
  }
  return out;
}

void RunSession(int index, client::PolicyClient* pc, const client::EncodeOptions& encode, double hz, int replan,
                Clock::time_point measure_from, Clock::time_point end, Shared* shared) {
  bool failed = false;
  auto record_error = [&](const absl::Status& st, const char* rpc) {
    std::lock_guard<std::mutex> lock(shared->mu);
    shared->errors[std::string(rpc) + " " + absl::StatusCodeToString(st.code()) + ": " + std::string(st.message())]++;
    if (!failed) shared->sessions_failed++;
    failed = true;
  };
  const v1::PolicyInfo& info = pc->info();
  const auto images = MakeImages(info, encode, static_cast<uint32_t>(index + 1));
  if (!images.ok()) {
    record_error(images.status(), "EncodeCameraImage");
    return;
  }
  // The session draws its affinity key before CreateSession and sends it on every call.
  auto created = pc->CreateSession(absl::GetFlag(FLAGS_instruction));
  if (!created.ok()) {
    record_error(created.status(), "CreateSession");
    return;
  }
  std::unique_ptr<client::Session> session = std::move(*created);
  {
    std::lock_guard<std::mutex> lock(shared->mu);
    shared->sessions_created++;
  }
  std::mt19937 rng(static_cast<uint32_t>(index * 7919 + 1));
  std::uniform_real_distribution<float> state_dist(-1, 1);
  const auto period = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(1.0 / hz));
  auto next = Clock::now();
  for (int64_t step = 0; Clock::now() < end; ++step) {
    std::this_thread::sleep_until(next);
    next = std::max(next + period, Clock::now());  // When behind, run as fast as the server allows.
    v1::Observation obs;
    obs.set_step(step);
    for (const auto& img : *images) *obs.add_images() = img;
    for (int i = 0; i < info.state_dim(); ++i) obs.add_state(state_dist(rng));
    const bool measured = Clock::now() >= measure_from;
    if (step % replan == 0) {
      const auto t0 = Clock::now();
      auto chunk = session->Act(obs);
      const double ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
      if (!chunk.ok()) {
        if (measured) record_error(chunk.status(), "Act");
        continue;
      }
      if (measured) {
        std::lock_guard<std::mutex> lock(shared->mu);
        shared->samples.push_back({ms, chunk->timings().server_ms(), chunk->timings().inference_ms(),
                                   chunk->timings().queue_ms(), chunk->timings().batch_size()});
        shared->steps++;
        shared->frames++;
      }
    } else if (absl::GetFlag(FLAGS_push_frames)) {
      auto pushed = session->PushFrames({obs});
      if (measured) {
        std::lock_guard<std::mutex> lock(shared->mu);
        shared->steps++;
        if (pushed.ok()) shared->frames++;
      }
      if (!pushed.ok() && measured) record_error(pushed.status(), "PushFrames");
    } else if (measured) {
      std::lock_guard<std::mutex> lock(shared->mu);
      shared->steps++;
    }
  }
  if (absl::Status st = session->Close(); !st.ok()) record_error(st, "CloseSession");
}

// What the sessions measured: counts, rates, client latency percentiles, the server's own breakdown
// and the errors by kind, over `measured_s` seconds of `sessions` sessions.
nlohmann::json MeasuredJson(const Shared& shared, double measured_s, int sessions) {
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
  j["duration_s"] = measured_s;
  j["chunks"] = shared.samples.size();
  j["chunks_per_s"] = shared.samples.size() / measured_s;
  j["frames_per_s"] = shared.frames / measured_s;
  j["steps_per_s_per_session"] = shared.steps / measured_s / sessions;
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
  j["error_kinds"] = shared.errors;
  return j;
}

// The text report of the JSON summary `j`.
void PrintText(const nlohmann::json& j) {
  const double measured_s = j["duration_s"].get<double>();
  std::printf("stwam-loadgen: %d session(s), %.1f s, %.1f Hz, replan every %d, %s images, model %s on %s\n",
              j["sessions"].get<int>(), measured_s, j["control_hz"].get<double>(), j["replan_steps"].get<int>(),
              j["encoding"].get<std::string>().c_str(), j["model"].get<std::string>().c_str(),
              j["device"].get<std::string>().c_str());
  std::printf("  chunks: %zu (%.2f/s), frames %.1f/s, control steps %.1f/s per session\n", j["chunks"].get<size_t>(),
              j["chunks_per_s"].get<double>(), j["frames_per_s"].get<double>(),
              j["steps_per_s_per_session"].get<double>());
  const nlohmann::json& latency = j["latency_ms"];
  std::printf("  Act latency ms: p50 %.2f  p90 %.2f  p99 %.2f  mean %.2f\n", latency["p50"].get<double>(),
              latency["p90"].get<double>(), latency["p99"].get<double>(), latency["mean"].get<double>());
  const double server = j["server_ms_mean"].get<double>(), inference = j["inference_ms_mean"].get<double>(),
               queue = j["queue_ms_mean"].get<double>();
  std::printf("  server ms: total %.2f = inference %.2f + queue %.2f + other %.2f; mean batch %.2f\n", server,
              inference, queue, server - inference - queue, j["batch_size_mean"].get<double>());
  std::printf("  sessions: %d created, %d with errors; errors: %d\n", j["sessions_created"].get<int>(),
              j["sessions_failed"].get<int>(), j["errors"].get<int>());
  for (const auto& [k, v] : j["error_kinds"].items()) std::printf("    %dx %s\n", v.get<int>(), k.c_str());
}

[[noreturn]] void Exit(int status, const std::string& msg) {
  std::fprintf(stderr, "stwam-loadgen: %s\n", msg.c_str());
  std::exit(status);
}

struct LoadOptions {
  int sessions = 1;
  std::string encoding;  // As given: raw, jpeg or png.
  client::EncodeOptions encode;
};

// --sessions and --encoding, checked; exits with status 2 on a bad value.
LoadOptions ParseLoadOptions() {
  LoadOptions l;
  l.sessions = absl::GetFlag(FLAGS_sessions);
  l.encoding = absl::GetFlag(FLAGS_encoding);
  if (l.sessions < 1 || (l.encoding != "raw" && l.encoding != "jpeg" && l.encoding != "png")) {
    Exit(2, "--sessions must be >= 1 and --encoding raw, jpeg or png");
  }
  auto enc = client::ParseEncoding(l.encoding);
  if (!enc.ok()) Exit(2, std::string(enc.status().message()));
  l.encode.encoding = *enc;
  return l;
}

// Connects with the connection flags, stored into `*options`. Exits with status 2 on a bad flag or an
// INVALID_ARGUMENT from Connect, 1 on any other failure to connect.
std::unique_ptr<client::PolicyClient> ConnectToServer(client::ClientOptions* options) {
  // No Act deadline unless --act_timeout_ms sets one.
  absl::StatusOr<client::ClientOptions> from_flags =
      client::ClientOptionsFromFlags({"stwam-loadgen", std::chrono::hours(1)});
  if (!from_flags.ok()) Exit(2, std::string(from_flags.status().message()));
  *options = *std::move(from_flags);
  // A load generator measures the server: one attempt per call, no re-created sessions.
  options->max_attempts = 1;
  options->reopen_lost_sessions = false;
  auto connected = client::PolicyClient::Connect(*options);
  if (!connected.ok()) {
    Exit(connected.status().code() == absl::StatusCode::kInvalidArgument ? 2 : 1, connected.status().ToString());
  }
  return std::move(*connected);
}

// When and how fast the sessions run: the control rate, the replan interval (the flags, else the
// server's PolicyInfo), and the start and end of the measured window after the warm-up.
struct Schedule {
  double hz = 0;
  int replan = 0;
  Clock::time_point measure_from, end;
};

Schedule MakeSchedule(const v1::PolicyInfo& info) {
  Schedule s;
  s.hz = absl::GetFlag(FLAGS_control_hz) > 0 ? absl::GetFlag(FLAGS_control_hz) : info.control_hz();
  s.replan = absl::GetFlag(FLAGS_replan_steps) > 0 ? absl::GetFlag(FLAGS_replan_steps) : info.replan_steps();
  const double duration = absl::GetFlag(FLAGS_duration_s);
  const auto start = Clock::now();
  s.measure_from =
      start + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(absl::GetFlag(FLAGS_warmup_s)));
  s.end = s.measure_from + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(duration));
  return s;
}

// Runs `sessions` sessions, one thread each, to the end of the schedule; returns the seconds measured.
double RunSessions(client::PolicyClient* pc, const LoadOptions& load, const Schedule& schedule, Shared* shared) {
  std::vector<std::thread> threads;
  for (int i = 0; i < load.sessions; ++i) {
    threads.emplace_back(RunSession, i, pc, std::cref(load.encode), schedule.hz, std::max(1, schedule.replan),
                         schedule.measure_from, schedule.end, shared);
  }
  for (auto& t : threads) t.join();
  return std::chrono::duration<double>(Clock::now() - schedule.measure_from).count();
}

}  // namespace

int main(int argc, char** argv) {
  stwam::ParseFlags(argc, argv, "Load generator for stwam-server. Example: stwam-loadgen --sessions 8 --duration_s 20");
  const LoadOptions load = ParseLoadOptions();
  client::ClientOptions o;
  std::unique_ptr<client::PolicyClient> pc = ConnectToServer(&o);
  const v1::PolicyInfo& info = pc->info();
  const Schedule schedule = MakeSchedule(info);

  Shared shared;
  const double measured_s = RunSessions(pc.get(), load, schedule, &shared);

  nlohmann::json j = MeasuredJson(shared, measured_s, load.sessions);
  j["target"] = o.target;
  j["model"] = info.model_name();
  j["device"] = info.device();
  j["sessions"] = load.sessions;
  j["control_hz"] = schedule.hz;
  j["replan_steps"] = schedule.replan;
  j["encoding"] = load.encoding;
  j["affinity_header"] = o.affinity_header;
  if (absl::GetFlag(FLAGS_json)) {
    std::printf("%s\n", j.dump().c_str());
  } else {
    PrintText(j);
  }
  return j["errors"].get<int>() == 0 ? 0 : 1;
}
