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
#include "server/policy_backend.h"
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

// The steps of Run. Each logs why it fails; a non-zero result is then the process's exit code.

// Sets up logging and picks the model: the bundled default when neither --model_dir nor --preset is
// given ($STWAM_MODEL_DIR, else the checkout's models/default).
int ConfigureLoggingAndModel() {
  if (absl::Status st = ConfigureLogging(absl::GetFlag(FLAGS_log_format), absl::GetFlag(FLAGS_log_level)); !st.ok()) {
    std::fprintf(stderr, "stwam-server: %s\n", std::string(st.message()).c_str());
    return 2;
  }
  if (!absl::GetFlag(FLAGS_model_dir).empty() && !absl::GetFlag(FLAGS_preset).empty()) {
    spdlog::error("give one of --model_dir and --preset, not both");
    return 2;
  }
  if (absl::GetFlag(FLAGS_model_dir).empty() && absl::GetFlag(FLAGS_preset).empty()) {
    const char* env = std::getenv("STWAM_MODEL_DIR");
    const std::string fallback = env && *env ? env : STWAM_DEFAULT_MODEL_DIR;
    if (!std::filesystem::exists(std::filesystem::path(fallback) / "config.json")) {
      spdlog::error("no --model_dir or --preset given and the default model {} is missing", fallback);
      return 2;
    }
    spdlog::info("serving the default model {}", fallback);
    absl::SetFlag(&FLAGS_model_dir, fallback);
  }
  return 0;
}

int CheckLimits() {
  if (absl::GetFlag(FLAGS_max_batch_size) < 1 || absl::GetFlag(FLAGS_max_message_mb) < 1 ||
      absl::GetFlag(FLAGS_max_sessions) < 1 || absl::GetFlag(FLAGS_max_frames_per_push) < 1 ||
      absl::GetFlag(FLAGS_max_threads) < 4) {
    spdlog::error(
        "--max_batch_size, --max_message_mb, --max_sessions and --max_frames_per_push must be >= 1, "
        "--max_threads >= 4");
    return 2;
  }
  if (absl::GetFlag(FLAGS_max_sessions_per_identity) < 0 || absl::GetFlag(FLAGS_debug_fail_every_n_batches) < 0) {
    spdlog::error("--max_sessions_per_identity and --debug_fail_every_n_batches must be >= 0");
    return 2;
  }
  return 0;
}

// Reads --auth_token_file into `auth`; without one, authentication stays off.
int LoadTokens(TokenAuthenticator* auth) {
  const std::string path = absl::GetFlag(FLAGS_auth_token_file);
  if (path.empty()) return 0;
  auto a = TokenAuthenticator::FromFile(path);
  if (!a.ok()) {
    spdlog::error("{}", std::string(a.status().message()));
    return 2;
  }
  *auth = std::move(*a);
  spdlog::info("bearer-token authentication on: {} identit{}", auth->size(), auth->size() == 1 ? "y" : "ies");
  for (const std::string& weak : auth->WeakIdentities(16)) {
    spdlog::warn("the token of identity '{}' is shorter than 16 characters; use a long random token", weak);
  }
  return 0;
}

// Serves `metrics` on --metrics_listen into `http`; an empty address leaves `http` null.
int StartMetrics(Metrics* metrics, std::unique_ptr<MetricsHttpServer>* http) {
  const std::string addr = absl::GetFlag(FLAGS_metrics_listen);
  if (addr.empty()) return 0;
  auto started = MetricsHttpServer::Start(addr, metrics);
  if (!started.ok()) {
    spdlog::error("cannot serve metrics: {}", std::string(started.status().message()));
    return started.status().code() == absl::StatusCode::kInvalidArgument ? 2 : 1;
  }
  *http = std::move(*started);
  return 0;
}

ServiceOptions ServiceOptionsFromFlags() {
  ServiceOptions o;
  o.device = absl::GetFlag(FLAGS_device);
  o.dtype = absl::GetFlag(FLAGS_dtype);
  o.max_batch_size = absl::GetFlag(FLAGS_max_batch_size);
  o.max_message_bytes = static_cast<int64_t>(absl::GetFlag(FLAGS_max_message_mb)) << 20;
  o.max_frames_per_push = absl::GetFlag(FLAGS_max_frames_per_push);
  return o;
}

// TLS credentials from --tls_cert and --tls_key (client certificates required with --tls_client_ca),
// else plaintext.
int MakeCredentials(std::shared_ptr<grpc::ServerCredentials>* creds) {
  const std::string cert_path = absl::GetFlag(FLAGS_tls_cert), key_path = absl::GetFlag(FLAGS_tls_key),
                    ca_path = absl::GetFlag(FLAGS_tls_client_ca);
  if (cert_path.empty() && key_path.empty() && ca_path.empty()) {
    *creds = grpc::InsecureServerCredentials();
    return 0;
  }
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
  *creds = grpc::SslServerCredentials(tls);
  return 0;
}

// grpc.health.v1 for the whole server and for the policy service.
void SetServing(grpc::Server& server, bool serving) {
  grpc::HealthCheckServiceInterface* health = server.GetHealthCheckService();
  health->SetServingStatus(serving);
  health->SetServingStatus(kServiceName, serving);
}

// Starts the gRPC server on --listen (health NOT_SERVING) into `server`, then writes --port_file.
int StartGrpc(PolicyServiceImpl* service, const std::shared_ptr<grpc::ServerCredentials>& creds, int metrics_port,
              std::unique_ptr<grpc::Server>* server) {
  const int max_message_mb = absl::GetFlag(FLAGS_max_message_mb);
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
  builder.RegisterService(service);
  *server = builder.BuildAndStart();
  if (!*server || port == 0) {
    spdlog::error("cannot listen on {}", absl::GetFlag(FLAGS_listen));
    return 1;
  }
  SetServing(**server, false);
  spdlog::info("listening on {} (port {}, {}{}), metrics port {}", absl::GetFlag(FLAGS_listen), port,
               absl::GetFlag(FLAGS_tls_cert).empty() ? "plaintext" : "TLS",
               absl::GetFlag(FLAGS_tls_client_ca).empty() ? "" : " + client certificates", metrics_port);
  if (const std::string pf = absl::GetFlag(FLAGS_port_file); !pf.empty()) {
    const std::string tmp = pf + ".tmp";
    std::ofstream(tmp) << "{\"grpc_port\":" << port << ",\"metrics_port\":" << metrics_port << "}\n";
    std::rename(tmp.c_str(), pf.c_str());  // Readers never see a half-written file.
  }
  return 0;
}

// One backend per --device entry (`--device=cuda:0,cuda:1` loads the policy once per device; the
// batcher feeds them from one queue), each warmed up before it is added.
int LoadBackends(std::vector<std::unique_ptr<ModelBackend>>* backends) {
  if (const double d = absl::GetFlag(FLAGS_debug_delay_model_load_s); d > 0) {
    std::this_thread::sleep_for(std::chrono::duration<double>(d));
  }
  const auto load_start = std::chrono::steady_clock::now();
  spdlog::info("CPU threads: {}", ConfigureServingThreads(absl::GetFlag(FLAGS_num_threads)));
  PolicyBackendOptions options;
  options.model_dir = absl::GetFlag(FLAGS_model_dir);
  options.preset = absl::GetFlag(FLAGS_preset);
  options.seed = absl::GetFlag(FLAGS_seed);
  options.dtype = absl::GetFlag(FLAGS_dtype);
  const std::vector<std::string> devices = absl::StrSplit(absl::GetFlag(FLAGS_device), ',', absl::SkipWhitespace());
  for (const std::string& device : devices) {
    options.device = device;
    auto backend = CreatePolicyBackend(options);
    if (!backend.ok()) {
      spdlog::error("{}", std::string(backend.status().message()));
      return 1;
    }
    if (absl::Status st = WarmUp(**backend, absl::GetFlag(FLAGS_max_batch_size)); !st.ok()) {
      spdlog::error("warm-up on {} failed: {}", device, std::string(st.message()));
      return 1;
    }
    // After the warm-up, so injected faults only hit real requests.
    backends->push_back(WithInjectedFaults(std::move(*backend), absl::GetFlag(FLAGS_debug_fail_every_n_batches)));
  }
  if (backends->empty()) {
    spdlog::error("--device lists no device");
    return 1;
  }
  const ModelConfig& config = (*backends)[0]->config();
  for (const auto& b : *backends) {
    spdlog::info("model '{}' ({}) on {} {} ready", config.name, config.preset, b->device(), b->dtype());
  }
  spdlog::info("{} model backend(s) ready in {:.1f} s", backends->size(),
               std::chrono::duration<double>(std::chrono::steady_clock::now() - load_start).count());
  return 0;
}

SessionStoreOptions StoreOptionsFromFlags(const ModelConfig& config) {
  SessionStoreOptions o;
  o.max_sessions = static_cast<size_t>(absl::GetFlag(FLAGS_max_sessions));
  o.max_sessions_per_identity = static_cast<size_t>(absl::GetFlag(FLAGS_max_sessions_per_identity));
  o.idle_timeout = std::chrono::duration_cast<Clock::duration>(
      std::chrono::duration<double>(absl::GetFlag(FLAGS_session_idle_timeout_s)));
  o.history_offsets = config.history_offsets;
  return o;
}

BatchingOptions BatchingOptionsFromFlags() {
  BatchingOptions o;
  o.max_batch_size = absl::GetFlag(FLAGS_max_batch_size);
  o.max_queue_delay = std::chrono::microseconds(static_cast<int64_t>(absl::GetFlag(FLAGS_max_queue_delay_ms) * 1e3));
  return o;
}

std::vector<ModelBackend*> Pointers(const std::vector<std::unique_ptr<ModelBackend>>& backends) {
  std::vector<ModelBackend*> out;
  for (const auto& b : backends) out.push_back(b.get());
  return out;
}

// What the service needs once the model is up. `backends` (non-empty) must outlive it; text contexts
// come from the first backend and move to each backend's device when used.
struct ServingStack {
  ServingStack(const std::vector<std::unique_ptr<ModelBackend>>& backends, Metrics* metrics)
      : config(backends[0]->config()),
        sessions(StoreOptionsFromFlags(config)),
        texts(static_cast<size_t>(std::max(1, absl::GetFlag(FLAGS_text_cache_size))),
              [b = backends[0].get()](const std::string& text) { return b->EncodeInstruction(text); }),
        decoder(config),
        batcher(Pointers(backends), BatchingOptionsFromFlags(), metrics) {}

  ServiceBackend ForService() { return ServiceBackend{&config, &sessions, &texts, &batcher, &decoder}; }

  const ModelConfig& config;
  SessionStore sessions;
  TextCache texts;
  ObservationDecoder decoder;
  DynamicBatcher batcher;
};

// Evicts idle sessions in the background and keeps the sessions gauge current.
void StartReaper(SessionStore* sessions, Metrics* metrics) {
  const double idle_s = absl::GetFlag(FLAGS_session_idle_timeout_s);
  sessions->StartReaper([sessions, metrics, idle_s](const std::vector<std::string>& evicted) {
    for (const std::string& id : evicted) spdlog::info("session {} evicted after {} s idle", id.substr(0, 8), idle_s);
    metrics->SetSessionsActive(sessions->size());
  });
}

// After SIGTERM/SIGINT: NOT_SERVING, new calls refused, in-flight work given --drain_timeout_s.
void Drain(int sig, grpc::Server* server, PolicyServiceImpl* service, ServingStack* stack, Metrics* metrics) {
  spdlog::info("signal {} received: draining (up to {} s)", sig, absl::GetFlag(FLAGS_drain_timeout_s));
  SetServing(*server, false);
  metrics->SetModelReady(false);
  service->BeginDrain();
  const auto drain_start = std::chrono::steady_clock::now();
  server->Shutdown(std::chrono::system_clock::now() +
                   std::chrono::duration_cast<std::chrono::system_clock::duration>(
                       std::chrono::duration<double>(absl::GetFlag(FLAGS_drain_timeout_s))));
  stack->batcher.Stop();
  stack->sessions.StopReaper();
  spdlog::info("drained in {:.2f} s; exiting",
               std::chrono::duration<double>(std::chrono::steady_clock::now() - drain_start).count());
  spdlog::default_logger()->flush();
}

int Run() {
  // Never destroyed: its thread may still sit in sigwait() while the process exits. The static
  // pointer keeps it reachable, so LeakSanitizer does not report it once that thread has ended.
  static SignalWaiter* const signals = new SignalWaiter();
  if (int rc = ConfigureLoggingAndModel(); rc != 0) return rc;
  if (int rc = CheckLimits(); rc != 0) return rc;
  signals->Start();

  TokenAuthenticator auth;
  if (int rc = LoadTokens(&auth); rc != 0) return rc;
  Metrics metrics;
  std::unique_ptr<MetricsHttpServer> metrics_http;
  if (int rc = StartMetrics(&metrics, &metrics_http); rc != 0) return rc;
  PolicyServiceImpl service(ServiceOptionsFromFlags(), &metrics, &auth);
  std::shared_ptr<grpc::ServerCredentials> creds;
  if (int rc = MakeCredentials(&creds); rc != 0) return rc;
  std::unique_ptr<grpc::Server> server;
  if (int rc = StartGrpc(&service, creds, metrics_http ? metrics_http->port() : 0, &server); rc != 0) return rc;

  // Load and warm up while health says NOT_SERVING.
  std::vector<std::unique_ptr<ModelBackend>> backends;
  if (int rc = LoadBackends(&backends); rc != 0) {
    server->Shutdown();
    return rc;
  }
  ServingStack stack(backends, &metrics);
  service.Activate(stack.ForService());
  metrics.SetModelReady(true);
  SetServing(*server, true);
  spdlog::info("SERVING (max_batch_size {}, max_queue_delay {} ms, max_sessions {}, idle timeout {} s)",
               absl::GetFlag(FLAGS_max_batch_size), absl::GetFlag(FLAGS_max_queue_delay_ms),
               stack.sessions.options().max_sessions, absl::GetFlag(FLAGS_session_idle_timeout_s));
  StartReaper(&stack.sessions, &metrics);

  Drain(signals->Wait(), server.get(), &service, &stack, &metrics);
  return 0;
}

}  // namespace
}  // namespace stwam::server

int main(int argc, char** argv) {
  stwam::ParseFlags(argc, argv,
                    "Serves an ST-WAM policy over gRPC. Example: stwam-server --preset tiny --listen :50051");
  return stwam::server::Run();
}
