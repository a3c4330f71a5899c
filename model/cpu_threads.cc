#include "model/cpu_threads.h"

#include <dlfcn.h>
#include <link.h>
#include <malloc.h>
#include <sched.h>
#include <torch/torch.h>

#include <algorithm>
#include <climits>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iterator>
#include <sstream>
#include <thread>

namespace stwam {

namespace {

// OpenBLAS's C API, resolved at run time: the process links libblas.so.3, whichever package
// provides it, and only OpenBLAS has these functions.
using GetIntFn = int (*)();
using SetIntFn = void (*)(int);

template <typename Fn>
Fn FindSymbol(const char* name) {
  return reinterpret_cast<Fn>(dlsym(RTLD_DEFAULT, name));
}

// The first loaded shared object whose file name contains "blas" (libopenblas*.so or libblas.so.3).
std::string LoadedBlasPath() {
  std::string found;
  dl_iterate_phdr(
      [](dl_phdr_info* info, size_t, void* data) -> int {
        const std::string name = info->dlpi_name ? info->dlpi_name : "";
        const std::string base = name.substr(name.find_last_of('/') + 1);
        if (base.find("blas") == std::string::npos) return 0;
        auto* out = static_cast<std::string*>(data);
        // OpenBLAS's own library outranks the libblas.so.3 wrapper that loads it.
        if (out->empty() || base.find("openblas") != std::string::npos) *out = name;
        return base.find("openblas") != std::string::npos ? 1 : 0;
      },
      &found);
  if (found.empty()) return "";
  char resolved[PATH_MAX];
  return realpath(found.c_str(), resolved) ? std::string(resolved) : found;
}

}  // namespace

int CgroupCpuLimit(const std::string& cpu_max) {
  std::istringstream in(cpu_max);
  std::string quota;
  long long period = 0;
  if (!(in >> quota >> period) || quota == "max" || period <= 0) return 0;
  long long q = 0;
  try {
    size_t used = 0;
    q = std::stoll(quota, &used);
    if (used != quota.size()) return 0;
  } catch (const std::exception&) {
    return 0;
  }
  if (q <= 0) return 0;
  return static_cast<int>((q + period - 1) / period);
}

int AvailableCpus() {
  int cpus = 0;
  cpu_set_t set;
  CPU_ZERO(&set);
  if (sched_getaffinity(0, sizeof(set), &set) == 0) cpus = CPU_COUNT(&set);
  if (cpus <= 0) cpus = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  std::ifstream cgroup("/sys/fs/cgroup/cpu.max");
  std::string text((std::istreambuf_iterator<char>(cgroup)), std::istreambuf_iterator<char>());
  if (const int limit = CgroupCpuLimit(text); limit > 0) cpus = std::min(cpus, limit);
  return std::max(1, cpus);
}

namespace {

// glibc's largest mmap threshold on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX); larger blocks are mapped anyway.
constexpr size_t kMmapThreshold = size_t{32} << 20;

// Keeps freed blocks in the heap (see the header) and says what it did.
std::string KeepFreedMemory(size_t* threshold) {
  *threshold = 0;
  if (MallocTunedByEnvironment()) return "as the environment set it";
  // Setting the thresholds also turns off glibc's dynamic adjustment of them. The trim threshold keeps
  // the heap's free top (a chunk's activations) for the next chunk instead of returning it.
  if (mallopt(M_MMAP_THRESHOLD, static_cast<int>(kMmapThreshold)) != 1) return "unchanged (mallopt refused)";
  mallopt(M_TRIM_THRESHOLD, 1 << 30);
  *threshold = kMmapThreshold;
  return "keeps freed blocks up to " + std::to_string(kMmapThreshold >> 20) + " MiB";
}

}  // namespace

bool MallocTunedByEnvironment() {
  const char* tunables = std::getenv("GLIBC_TUNABLES");
  return std::getenv("MALLOC_MMAP_THRESHOLD_") || std::getenv("MALLOC_TRIM_THRESHOLD_") ||
         (tunables && std::strstr(tunables, "glibc.malloc."));
}

CpuThreads ConfigureCpuThreads(int requested) {
  CpuThreads t;
  t.available_cpus = AvailableCpus();
  t.intra_op = requested > 0 ? requested : t.available_cpus;
  t.blas_library = LoadedBlasPath();
  const auto get_parallel = FindSymbol<GetIntFn>("openblas_get_parallel");
  const auto set_threads = FindSymbol<SetIntFn>("openblas_set_num_threads");
  const auto get_threads = FindSymbol<GetIntFn>("openblas_get_num_threads");
  if (get_parallel && set_threads && get_threads) {
    const int parallel = get_parallel();  // 0 sequential, 1 pthreads, 2 OpenMP.
    t.blas_kind = parallel == 2 ? "openblas-openmp" : parallel == 1 ? "openblas-pthread" : "openblas-sequential";
    // OpenMP OpenBLAS sets the calling thread's OpenMP team size too, so it goes first and LibTorch
    // sets its own count after it.
    set_threads(parallel == 2 ? t.intra_op : 1);
    t.blas = get_threads();
  } else {
    t.blas_kind = "reference";
    t.blas = 1;
  }
  torch::set_num_threads(t.intra_op);
  t.malloc = KeepFreedMemory(&t.malloc_mmap_threshold);
  return t;
}

std::string Describe(const CpuThreads& t) {
  std::ostringstream out;
  out << "intra-op " << t.intra_op << ", BLAS " << t.blas_kind << " " << t.blas;
  if (!t.blas_library.empty()) out << " (" << t.blas_library << ")";
  out << ", " << t.available_cpus << " CPU" << (t.available_cpus == 1 ? "" : "s");
  if (!t.malloc.empty()) out << ", malloc " << t.malloc;
  return out.str();
}

}  // namespace stwam
