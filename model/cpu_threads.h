// The one CPU thread rule of every stwam binary (stwam-server, stwam-bench, stwam-train):
//   - N = the requested count, or (0) the CPUs this process may use: its affinity mask, capped by a
//     cgroup v2 CPU quota (a container's --cpus);
//   - LibTorch's intra-op pool gets N threads and runs all model compute;
//   - BLAS calls never start a second busy pool on the same cores: OpenBLAS built for OpenMP shares
//     LibTorch's OpenMP pool (N threads, and single-threaded inside LibTorch's parallel regions);
//     OpenBLAS built on pthreads keeps a pool of its own, which is limited to 1 thread, because two
//     spinning pools on the same cores were measured several times slower; the reference BLAS is
//     single-threaded anyway.
// The server's gRPC, image-decoding and /metrics threads do I/O and decoding only (server/README.md).
// The same call sets glibc's allocator to keep freed memory: by default every tensor above its mmap
// threshold (128 KiB, growing with use) is a fresh mapping whose pages fault in on first touch, which
// cost the VAE more than its convolutions (a batch-4 VAE pass 46-69 ms against 20-21 ms with it).
#pragma once

#include <cstddef>
#include <string>

namespace stwam {

// What ConfigureCpuThreads applied, and the BLAS library the process has loaded.
struct CpuThreads {
  int available_cpus = 1;    // AvailableCpus() when it ran.
  int intra_op = 1;          // LibTorch intra-op threads.
  int blas = 1;              // Threads one BLAS call may use (OpenBLAS's own setting; 1 for the reference BLAS).
  std::string blas_library;  // Real path of the loaded BLAS, e.g. ".../openblas-openmp/libopenblasp-r0.3.21.so".
  std::string blas_kind;     // "openblas-openmp", "openblas-pthread", "openblas-sequential" or "reference".
  // Blocks up to this size come from (and return to) the heap instead of their own mapping; 0 when
  // the allocator was left as it was: the environment tunes glibc's malloc, or mallopt refused (as a
  // sanitizer's allocator does).
  size_t malloc_mmap_threshold = 0;
  std::string malloc;  // What was done, for Describe: "keeps freed blocks up to 32 MiB", ...
};

// CPUs this process may run on: the affinity mask, capped by /sys/fs/cgroup/cpu.max when that sets a
// quota. Never less than 1.
int AvailableCpus();

// The quota of a cgroup v2 `cpu.max` text ("max 100000" or "QUOTA PERIOD") in CPUs, rounded up; 0 for
// no quota or unparsable text. Exposed for tests.
int CgroupCpuLimit(const std::string& cpu_max);

// Applies the rule above for `requested` threads (0 = AvailableCpus(); < 0 is treated as 0) and
// the allocator setting (unless MallocTunedByEnvironment()), and returns what it set. Process-wide; call it before the
// first model call, from any one thread; it may be called again between model calls to change the count
// (stwam-train encodes on every CPU, then trains on --threads).
CpuThreads ConfigureCpuThreads(int requested);

// Whether MALLOC_MMAP_THRESHOLD_, MALLOC_TRIM_THRESHOLD_ or a glibc.malloc tunable in GLIBC_TUNABLES is set:
// then ConfigureCpuThreads leaves malloc alone.
bool MallocTunedByEnvironment();

// One line for logs and benchmark headers: "intra-op 2, BLAS openblas-openmp 2 (.../libopenblasp-r0.3.21.so), 2 CPUs,
// malloc keeps freed blocks up to 32 MiB".
std::string Describe(const CpuThreads& threads);

}  // namespace stwam
