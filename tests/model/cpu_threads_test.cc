#include "model/cpu_threads.h"

#include <gtest/gtest.h>
#include <malloc.h>
#include <torch/torch.h>

#include <cstdlib>

namespace stwam {
namespace {

TEST(CpuThreads, CgroupQuotaInWholeCpus) {
  EXPECT_EQ(CgroupCpuLimit("max 100000\n"), 0);
  EXPECT_EQ(CgroupCpuLimit("200000 100000\n"), 2);
  EXPECT_EQ(CgroupCpuLimit("150000 100000"), 2);  // 1.5 CPUs: two threads, rounded up.
  EXPECT_EQ(CgroupCpuLimit("50000 100000"), 1);
  EXPECT_EQ(CgroupCpuLimit(""), 0);
  EXPECT_EQ(CgroupCpuLimit("12x 100000"), 0);
  EXPECT_EQ(CgroupCpuLimit("100000 0"), 0);
  EXPECT_EQ(CgroupCpuLimit("-5 100000"), 0);
}

// The rule of cpu_threads.h on whatever BLAS this test process loaded (the system's libblas.so.3).
TEST(CpuThreads, OnePoolForLibTorchAndBlas) {
  const int saved = torch::get_num_threads();
  for (int requested : {1, 2, 3}) {
    const CpuThreads t = ConfigureCpuThreads(requested);
    EXPECT_EQ(t.intra_op, requested);
    EXPECT_EQ(torch::get_num_threads(), requested);
    if (t.blas_kind == "openblas-openmp") {
      EXPECT_EQ(t.blas, requested) << "OpenMP OpenBLAS shares LibTorch's pool";
    } else {
      EXPECT_EQ(t.blas, 1) << t.blas_kind << " must not start a pool of its own";
    }
    EXPECT_FALSE(t.blas_library.empty()) << "LibTorch links libblas.so.3, so some BLAS is loaded";
    EXPECT_NE(Describe(t).find("intra-op " + std::to_string(requested) + ", BLAS " + t.blas_kind), std::string::npos)
        << Describe(t);
  }
  const CpuThreads all = ConfigureCpuThreads(0);
  EXPECT_EQ(all.intra_op, AvailableCpus());
  EXPECT_GE(all.available_cpus, 1);
  // A product computed through the BLAS after the change is still right.
  const auto a = torch::randn({64, 48}, torch::kFloat64), b = torch::randn({48, 32}, torch::kFloat64);
  EXPECT_TRUE(torch::allclose(torch::mm(a, b), (a.unsqueeze(2) * b.unsqueeze(0)).sum(1)));
  ConfigureCpuThreads(saved);
}

// After ConfigureCpuThreads a large tensor (8 MiB, the size of a batch-4 VAE activation) comes from the
// heap, which keeps freed memory for the next one, rather than from a mapping of its own, whose pages
// fault in afresh on every chunk (glibc's default for blocks above 128 KiB).
TEST(CpuThreads, LargeTensorsComeFromTheHeap) {
  if (MallocTunedByEnvironment()) GTEST_SKIP() << "the environment tunes malloc itself";
  const CpuThreads t = ConfigureCpuThreads(torch::get_num_threads());
  if (t.malloc == "unchanged (mallopt refused)") GTEST_SKIP() << "another allocator (a sanitizer's) serves malloc";
  ASSERT_EQ(t.malloc_mmap_threshold, size_t{32} << 20);
  EXPECT_NE(Describe(t).find("malloc keeps freed blocks up to 32 MiB"), std::string::npos) << Describe(t);
  const size_t mapped_before = mallinfo2().hblkhd;
  auto tensor = torch::full({(int64_t{8} << 20) / 4}, 2.0f);
  const size_t mapped_with = mallinfo2().hblkhd;
  EXPECT_DOUBLE_EQ(tensor.sum().item<double>(), 2.0 * static_cast<double>(tensor.numel()));
  EXPECT_LT(mapped_with, mapped_before + (size_t{1} << 20)) << "the 8 MiB tensor got a mapping of its own";
}

}  // namespace
}  // namespace stwam
