// stwam-server: the ST-WAM policy server binary. Serves stwam.v1.PolicyService, grpc.health.v1
// (NOT_SERVING until the model is loaded and warmed up) and server reflection; Prometheus metrics
// on --metrics_listen at /metrics. SIGTERM/SIGINT drain in-flight work and exit 0.
#include <grpcpp/ext/proto_server_reflection_plugin.h>
#include <grpcpp/grpcpp.h>
#include <grpcpp/health_check_service_interface.h>
#include <pthread.h>
#include <signal.h>
#include <spdlog/spdlog.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

#include "absl/flags/flag.h"
#include "absl/strings/str_split.h"
#include "common/file_util.h"
#include "common/flags.h"
#include "server/auth.h"
#include "server/dynamic_batcher.h"
#include "server/logging.h"
#include "server/metrics.h"
#include "server/metrics_http.h"
#include "server/observation.h"
#include "server/policy_runner.h"
#include "server/policy_service.h"
#include "server/session_store.h"
#include "server/shared_cache.h"

ABSL_FLAG(
    std::string, model_dir, "",
    "Model directory (config.json, dataset stats, weights). Default: $STWAM_MODEL_DIR or the bundled models/default.");
ABSL_FLAG(std::string, preset, "", "Serve a preset (tiny, demo, paper-libero, paper-robotwin) with random weights.");
ABSL_FLAG(uint64_t, seed, 0, "Weight seed for --preset.");
ABSL_FLAG(std::string, listen, "0.0.0.0:50051", "gRPC listen address (host:port; port 0 picks a free one).");
ABSL_FLAG(std::string, metrics_listen, "0.0.0.0:9090", "Prometheus /metrics address; empty disables.");
ABSL_FLAG(std::string, device, "cpu", "Torch device(s): cpu, cuda, cuda:N; a comma list runs one model worker each.");
ABSL_FLAG(std::string, dtype, "float32", "Compute dtype: float32, bfloat16, float16.");
ABSL_FLAG(int32_t, num_threads, 0,
          "LibTorch intra-op threads for all model compute; 0 = the CPUs this process may use (affinity, cgroup "
          "quota). BLAS and image decoding never add a busy pool of their own (server/README.md).");
ABSL_FLAG(int32_t, max_batch_size, 8, "Most queries per model call.");
ABSL_FLAG(double, max_queue_delay_ms, 5.0, "Longest a query waits for batch mates before a partial batch runs.");
ABSL_FLAG(int32_t, max_sessions, 256, "Open sessions allowed; CreateSession beyond is RESOURCE_EXHAUSTED.");
ABSL_FLAG(double, session_idle_timeout_s, 300.0, "Sessions unused this long are closed (0 = never).");
ABSL_FLAG(int32_t, max_sessions_per_identity, 0,
          "Open sessions one identity (bearer token or client certificate) may hold; 0 = only --max_sessions.");
ABSL_FLAG(int32_t, max_frames_per_push, 64, "Most history frames in one PushFrames request.");
ABSL_FLAG(int32_t, max_threads, 512,
          "Most gRPC handler threads (each open StreamSession holds one); calls beyond get RESOURCE_EXHAUSTED.");
ABSL_FLAG(int32_t, max_message_mb, 16, "Largest request/response message in MiB (larger: RESOURCE_EXHAUSTED).");
ABSL_FLAG(int32_t, text_cache_size, 64, "Encoded instructions kept beyond those in use.");
ABSL_FLAG(std::string, log_format, "text", "Log format: text or json.");
ABSL_FLAG(std::string, log_level, "info", "Log level: trace, debug, info, warn, error.");
ABSL_FLAG(std::string, tls_cert, "", "PEM server certificate chain (enables TLS, needs --tls_key).");
ABSL_FLAG(std::string, tls_key, "", "PEM private key of --tls_cert.");
ABSL_FLAG(std::string, tls_client_ca, "", "PEM CA bundle: require and verify client certificates (mutual TLS).");
ABSL_FLAG(std::string, auth_token_file, "",
          "Bearer tokens clients must send, one per line: 'TOKEN' or 'IDENTITY TOKEN'. Sessions belong to the "
          "identity that created them.");
ABSL_FLAG(double, drain_timeout_s, 30.0, "On SIGTERM, how long in-flight work may take before it is cancelled.");
ABSL_FLAG(std::string, port_file, "", "Write {\"grpc_port\":N,\"metrics_port\":M} here once listening.");
ABSL_FLAG(int32_t, debug_fail_every_n_batches, 0,
          "Testing (fault injection): every Nth model call throws inside the model worker (0 = never).");
ABSL_FLAG(double, debug_delay_model_load_s, 0,
          "Testing: wait this long before loading the model (health stays NOT_SERVING).");

namespace stwam::server {
namespace {

constexpr char kServiceName[] = "stwam.v1.PolicyService";

// Waits for SIGTERM/SIGINT on a dedicated thread (the signals are blocked everywhere else).
class SignalWaiter {
 public:
  SignalWaiter() {
    sigemptyset(&set_);
    sigaddset(&set_, SIGTERM);
    sigaddset(&set_, SIGINT);
    pthread_sigmask(SIG_BLOCK, &set_, nullptr);  // Before any thread exists: all inherit it.
  }
  void Start() {
    std::thread([this] {
      int sig = 0;
      sigwait(&set_, &sig);
      {
        std::lock_guard<std::mutex> lock(mu_);
        signal_ = sig;
      }
      cv_.notify_all();
    }).detach();
  }
  int Wait() {
    std::unique_lock<std::mutex> lock(mu_);
    cv_.wait(lock, [&] { return signal_ != 0; });
    return signal_;
  }

 private:
  sigset_t set_;
  std::mutex mu_;
  std::condition_variable cv_;
  int signal_ = 0;
};

int Run() {
  // Never destroyed: its thread may still sit in sigwait() while the process exits. The static
  // pointer keeps it reachable, so LeakSanitizer does not report it once that thread has ended.
  static SignalWaiter* const signal_waiter = new SignalWaiter();
  SignalWaiter& signals = *signal_waiter;
  if (absl::Status st = ConfigureLogging(absl::GetFlag(FLAGS_log_format), absl::GetFlag(FLAGS_log_level)); !st.ok()) {
    std::fprintf(stderr, "stwam-server: %s\n", std::string(st.message()).c_str());
    return 2;
  }
  if (!absl::GetFlag(FLAGS_model_dir).empty() && !absl::GetFlag(FLAGS_preset).empty()) {
    spdlog::error("give one of --model_dir and --preset, not both");
    return 2;
  }
  if (absl::GetFlag(FLAGS_model_dir).empty() && absl::GetFlag(FLAGS_preset).empty()) {
    // Neither given: the bundled default model ($STWAM_MODEL_DIR, else the checkout's models/default).
    const char* env = std::getenv("STWAM_MODEL_DIR");
    const std::string fallback = env && *env ? env : STWAM_DEFAULT_MODEL_DIR;
    if (!std::filesystem::exists(std::filesystem::path(fallback) / "config.json")) {
      spdlog::error("no --model_dir or --preset given and the default model {} is missing", fallback);
      return 2;
    }
    spdlog::info("serving the default model {}", fallback);
    absl::SetFlag(&FLAGS_model_dir, fallback);
  }
  const int max_batch = absl::GetFlag(FLAGS_max_batch_size);
  const int max_message_mb = absl::GetFlag(FLAGS_max_message_mb);
  if (max_batch < 1 || max_message_mb < 1 || absl::GetFlag(FLAGS_max_sessions) < 1 ||
      absl::GetFlag(FLAGS_max_frames_per_push) < 1 || absl::GetFlag(FLAGS_max_threads) < 4) {
    spdlog::error(
        "--max_batch_size, --max_message_mb, --max_sessions and --max_frames_per_push must be >= 1, "
        "--max_threads >= 4");
    return 2;
  }
  if (absl::GetFlag(FLAGS_max_sessions_per_identity) < 0 || absl::GetFlag(FLAGS_debug_fail_every_n_batches) < 0) {
    spdlog::error("--max_sessions_per_identity and --debug_fail_every_n_batches must be >= 0");
    return 2;
  }
  signals.Start();

  TokenAuthenticator auth;
  if (const std::string path = absl::GetFlag(FLAGS_auth_token_file); !path.empty()) {
    auto a = TokenAuthenticator::FromFile(path);
    if (!a.ok()) {
      spdlog::error("{}", std::string(a.status().message()));
      return 2;
    }
    auth = std::move(*a);
    spdlog::info("bearer-token authentication on: {} identit{}", auth.size(), auth.size() == 1 ? "y" : "ies");
    for (const std::string& weak : auth.WeakIdentities(16)) {
      spdlog::warn("the token of identity '{}' is shorter than 16 characters; use a long random token", weak);
    }
  }

  Metrics metrics;
  std::unique_ptr<MetricsHttpServer> metrics_http;
  int metrics_port = 0;
  if (const std::string addr = absl::GetFlag(FLAGS_metrics_listen); !addr.empty()) {
    auto http = MetricsHttpServer::Start(addr, &metrics);
    if (!http.ok()) {
      spdlog::error("cannot serve metrics: {}", std::string(http.status().message()));
      return http.status().code() == absl::StatusCode::kInvalidArgument ? 2 : 1;
    }
    metrics_http = std::move(*http);
    metrics_port = metrics_http->port();
  }

  ServiceOptions sopts;
  sopts.device = absl::GetFlag(FLAGS_device);
  sopts.dtype = absl::GetFlag(FLAGS_dtype);
  sopts.max_batch_size = max_batch;
  sopts.max_message_bytes = static_cast<int64_t>(max_message_mb) << 20;
  sopts.max_frames_per_push = absl::GetFlag(FLAGS_max_frames_per_push);
  PolicyServiceImpl service(sopts, &metrics, &auth);

  std::shared_ptr<grpc::ServerCredentials> creds;
  const std::string cert_path = absl::GetFlag(FLAGS_tls_cert), key_path = absl::GetFlag(FLAGS_tls_key),
                    ca_path = absl::GetFlag(FLAGS_tls_client_ca);
  if (!cert_path.empty() || !key_path.empty() || !ca_path.empty()) {
    grpc::SslServerCredentialsOptions::PemKeyCertPair pair;
    if (cert_path.empty() || key_path.empty() || !ReadFile(cert_path, &pair.cert_chain) ||
        !ReadFile(key_path, &pair.private_key)) {
      spdlog::error("TLS needs readable --tls_cert and --tls_key files");
      return 2;
    }
    grpc::SslServerCredentialsOptions tls(GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE);
    if (!ca_path.empty()) {
      if (!ReadFile(ca_path, &tls.pem_root_certs)) {
        spdlog::error("cannot read --tls_client_ca {}", ca_path);
        return 2;
      }
      tls.client_certificate_request = GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY;
    }
    tls.pem_key_cert_pairs.push_back(pair);
    creds = grpc::SslServerCredentials(tls);
  } else {
    creds = grpc::InsecureServerCredentials();
  }

  grpc::EnableDefaultHealthCheckService(true);
  grpc::reflection::InitProtoReflectionServerBuilderPlugin();
  grpc::ServerBuilder builder;
  int port = 0;
  builder.AddListeningPort(absl::GetFlag(FLAGS_listen), creds, &port);
  builder.SetMaxReceiveMessageSize(max_message_mb << 20);
  builder.SetMaxSendMessageSize(max_message_mb << 20);
  // Bounds the threads a flood of calls or open streams can take; the excess is refused.
  grpc::ResourceQuota quota("stwam-server");
  quota.SetMaxThreads(absl::GetFlag(FLAGS_max_threads));
  builder.SetResourceQuota(quota);
  builder.RegisterService(&service);
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  if (!server || port == 0) {
    spdlog::error("cannot listen on {}", absl::GetFlag(FLAGS_listen));
    return 1;
  }
  grpc::HealthCheckServiceInterface* health = server->GetHealthCheckService();
  health->SetServingStatus(false);
  health->SetServingStatus(kServiceName, false);
  spdlog::info("listening on {} (port {}, {}{}), metrics port {}", absl::GetFlag(FLAGS_listen), port,
               cert_path.empty() ? "plaintext" : "TLS", ca_path.empty() ? "" : " + client certificates", metrics_port);
  if (const std::string pf = absl::GetFlag(FLAGS_port_file); !pf.empty()) {
    const std::string tmp = pf + ".tmp";
    std::ofstream(tmp) << "{\"grpc_port\":" << port << ",\"metrics_port\":" << metrics_port << "}\n";
    std::rename(tmp.c_str(), pf.c_str());  // Readers never see a half-written file.
  }

  // Load and warm up while health says NOT_SERVING.
  if (const double d = absl::GetFlag(FLAGS_debug_delay_model_load_s); d > 0) {
    std::this_thread::sleep_for(std::chrono::duration<double>(d));
  }
  const auto load_start = std::chrono::steady_clock::now();
  spdlog::info("CPU threads: {}", ConfigureServingThreads(absl::GetFlag(FLAGS_num_threads)));
  PolicyRunnerOptions ropts;
  ropts.model_dir = absl::GetFlag(FLAGS_model_dir);
  ropts.preset = absl::GetFlag(FLAGS_preset);
  ropts.seed = absl::GetFlag(FLAGS_seed);
  ropts.device = sopts.device;
  ropts.dtype = sopts.dtype;
  // One model worker per device: `--device=cuda:0,cuda:1` loads the policy once per device and
  // the batcher feeds them from one queue.
  std::vector<std::unique_ptr<ModelWorker>> workers;
  const std::vector<std::string> devices = absl::StrSplit(sopts.device, ',', absl::SkipWhitespace());
  for (const std::string& device : devices) {
    ropts.device = device;
    auto worker_or = CreatePolicyWorker(ropts);
    if (!worker_or.ok()) {
      spdlog::error("{}", std::string(worker_or.status().message()));
      server->Shutdown();
      return 1;
    }
    if (absl::Status st = WarmUp(**worker_or, max_batch); !st.ok()) {
      spdlog::error("warm-up on {} failed: {}", device, std::string(st.message()));
      server->Shutdown();
      return 1;
    }
    // After the warm-up, so injected faults only hit real requests.
    workers.push_back(WithInjectedFaults(std::move(*worker_or), absl::GetFlag(FLAGS_debug_fail_every_n_batches)));
  }
  if (workers.empty()) {
    spdlog::error("--device lists no device");
    server->Shutdown();
    return 1;
  }
  const ModelConfig& config = workers[0]->config();
  for (const auto& w : workers) {
    spdlog::info("model '{}' ({}) on {} {} ready", config.name, config.preset, w->device(), w->dtype());
  }
  spdlog::info("{} model worker(s) ready in {:.1f} s", workers.size(),
               std::chrono::duration<double>(std::chrono::steady_clock::now() - load_start).count());

  SessionStoreOptions store_opts;
  store_opts.max_sessions = static_cast<size_t>(absl::GetFlag(FLAGS_max_sessions));
  store_opts.max_sessions_per_identity = static_cast<size_t>(absl::GetFlag(FLAGS_max_sessions_per_identity));
  store_opts.idle_timeout = std::chrono::duration_cast<Clock::duration>(
      std::chrono::duration<double>(absl::GetFlag(FLAGS_session_idle_timeout_s)));
  store_opts.history_offsets = config.history_offsets;
  SessionStore sessions(store_opts);
  ModelWorker* w = workers[0].get();  // Text contexts move to each worker's device when used.
  TextCache texts(static_cast<size_t>(std::max(1, absl::GetFlag(FLAGS_text_cache_size))),
                  [w](const std::string& text) { return w->EncodeInstruction(text); });
  ObservationDecoder decoder(config);
  BatchingOptions bopts;
  bopts.max_batch_size = max_batch;
  bopts.max_queue_delay =
      std::chrono::microseconds(static_cast<int64_t>(absl::GetFlag(FLAGS_max_queue_delay_ms) * 1e3));
  std::vector<ModelWorker*> worker_ptrs;
  for (const auto& wk : workers) worker_ptrs.push_back(wk.get());
  DynamicBatcher batcher(worker_ptrs, bopts, &metrics);

  service.Activate(ServiceBackend{&config, &sessions, &texts, &batcher, &decoder});
  metrics.SetModelReady(true);
  health->SetServingStatus(true);
  health->SetServingStatus(kServiceName, true);
  spdlog::info("SERVING (max_batch_size {}, max_queue_delay {} ms, max_sessions {}, idle timeout {} s)", max_batch,
               absl::GetFlag(FLAGS_max_queue_delay_ms), store_opts.max_sessions,
               absl::GetFlag(FLAGS_session_idle_timeout_s));

  // Idle eviction.
  std::mutex reaper_mu;
  std::condition_variable reaper_cv;
  bool reaper_stop = false;
  const double idle_s = absl::GetFlag(FLAGS_session_idle_timeout_s);
  const auto period =
      std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(std::clamp(idle_s / 4, 0.05, 5.0)));
  std::thread reaper([&] {
    std::unique_lock<std::mutex> lock(reaper_mu);
    while (!reaper_cv.wait_for(lock, period, [&] { return reaper_stop; })) {
      for (const std::string& id : sessions.EvictIdle()) {
        spdlog::info("session {} evicted after {} s idle", id.substr(0, 8), idle_s);
      }
      metrics.SetSessionsActive(sessions.size());
    }
  });

  const int sig = signals.Wait();
  spdlog::info("signal {} received: draining (up to {} s)", sig, absl::GetFlag(FLAGS_drain_timeout_s));
  health->SetServingStatus(false);
  health->SetServingStatus(kServiceName, false);
  metrics.SetModelReady(false);
  service.BeginDrain();
  const auto drain_start = std::chrono::steady_clock::now();
  server->Shutdown(std::chrono::system_clock::now() +
                   std::chrono::duration_cast<std::chrono::system_clock::duration>(
                       std::chrono::duration<double>(absl::GetFlag(FLAGS_drain_timeout_s))));
  batcher.Stop();
  {
    std::lock_guard<std::mutex> lock(reaper_mu);
    reaper_stop = true;
  }
  reaper_cv.notify_all();
  reaper.join();
  spdlog::info("drained in {:.2f} s; exiting",
               std::chrono::duration<double>(std::chrono::steady_clock::now() - drain_start).count());
  spdlog::default_logger()->flush();
  return 0;
}

}  // namespace
}  // namespace stwam::server

int main(int argc, char** argv) {
  stwam::ParseFlags(argc, argv,
                    "Serves an ST-WAM policy over gRPC. Example: stwam-server --preset tiny --listen :50051");
  return stwam::server::Run();
}
