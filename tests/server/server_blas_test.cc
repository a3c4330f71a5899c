// /metrics in the process layout the server really has: the stwam-server binary, with LibTorch and
// the system's BLAS (OpenBLAS, as scripts/setup-debian.sh installs it) loaded at start-up. With
// prometheus-cpp's civetweb exposer this layout could not start /metrics at all.
#include <gtest/gtest.h>

#include <fstream>
#include <set>
#include <string>

#include "integration_util.h"
#include "server_process.h"

namespace stwam::server::testing {
namespace {

// The shared objects mapped into process `pid` whose file name contains `part`.
std::set<std::string> MappedLibraries(pid_t pid, const std::string& part) {
  std::set<std::string> out;
  std::ifstream maps("/proc/" + std::to_string(pid) + "/maps");
  for (std::string line; std::getline(maps, line);) {
    const size_t slash = line.find('/');
    if (slash == std::string::npos) continue;
    const std::string path = line.substr(slash);
    if (path.substr(path.find_last_of('/') + 1).find(part) != std::string::npos) out.insert(path);
  }
  return out;
}

TEST(ServerIntegrationBlas, MetricsServeWithTheShippedOpenBlasLoaded) {
  REQUIRE_SERVER_BINARY();
  auto server = StartServer({"--num_threads=2"});  // Overrides the helper's --num_threads=1.
  ASSERT_NE(server, nullptr);

  const std::set<std::string> openblas = MappedLibraries(server->pid(), "libopenblas");
  ASSERT_FALSE(openblas.empty()) << "stwam-server does not load OpenBLAS; scripts/setup-debian.sh installs it as the "
                                    "system libblas.so.3. Mapped BLAS libraries: "
                                 << ::testing::PrintToString(MappedLibraries(server->pid(), "blas"));

  const auto m = ParsePrometheus(HttpGet(server->metrics_port(), "/metrics"));
  ASSERT_FALSE(m.empty()) << "no /metrics with OpenBLAS loaded:\n" << server->log();
  EXPECT_EQ(m.at("stwam_model_ready"), 1);
  EXPECT_TRUE(m.count("stwam_inference_duration_seconds_count{stage=\"denoise\"}")) << "series missing";

  // The thread rule (model/cpu_threads.h), as the server applied it: 2 intra-op threads, and an
  // OpenBLAS that never runs a second busy pool (OpenMP: LibTorch's pool; pthreads: 1 thread).
  const std::string log = server->log();
  const bool openmp = log.find("CPU threads: intra-op 2, BLAS openblas-openmp 2 (") != std::string::npos;
  const bool pthread = log.find("CPU threads: intra-op 2, BLAS openblas-pthread 1 (") != std::string::npos;
  EXPECT_TRUE(openmp || pthread) << log;
}

}  // namespace
}  // namespace stwam::server::testing
