// Helpers shared by the test suites: fixture lookup and tensor comparison.
#pragma once

#include <gtest/gtest.h>
#include <torch/torch.h>

#include <filesystem>
#include <string>

#include "model/io/safetensors.h"
#include "model/policy.h"

namespace stwam::testing {

// Directory of the official parity fixtures: $STWAM_PARITY_DIR, else ../shared/fixtures/parity
// next to the repository. Empty when it does not exist.
std::string ParityDir();

// Reads `<ParityDir()>/<file>`; call only after STWAM_REQUIRE_PARITY().
SafetensorsFile LoadFixture(const std::string& file);

// Zip archives (PyTorchStreamWriter's) edited byte by byte: the `n`-byte little-endian field at `at`,
// and the offset of `name`'s central-directory header (a test failure when there is none).
uint64_t GetLE(const std::string& bytes, size_t at, int n);
void PutLE(std::string* bytes, size_t at, uint64_t value, int n);
size_t CentralHeader(const std::string& zip, const std::string& name);

// Fresh empty directory under the system temp dir, removed by the caller if wanted.
std::string MakeTempDir(const std::string& tag);

// Max |a - b| / (atol + rtol * |b|) <= 1 elementwise, with a readable failure message.
::testing::AssertionResult AllClose(const torch::Tensor& actual, const torch::Tensor& expected, double atol = 1e-4,
                                    double rtol = 1e-4);

// A random query for `policy`'s config from `seed` (image, state, DINO history; noise seed = seed) with
// the given text context.
PolicyQuery RandomQuery(const Policy& policy, const std::shared_ptr<const TextContext>& text, uint64_t seed);

}  // namespace stwam::testing

// Skips the current test with a clear message when the fixtures are absent (a fresh clone).
#define STWAM_REQUIRE_PARITY()                                                                               \
  do {                                                                                                       \
    if (::stwam::testing::ParityDir().empty())                                                               \
      GTEST_SKIP() << "parity fixtures not found (set STWAM_PARITY_DIR or place ../shared/fixtures/parity)"; \
  } while (0)

// Skips the current test when the fixture set lacks `file` (a set generated at other sizes may hold
// only some of the files).
#define STWAM_REQUIRE_FIXTURE(file)                                                               \
  do {                                                                                            \
    STWAM_REQUIRE_PARITY();                                                                       \
    if (!std::filesystem::exists(::stwam::testing::ParityDir() + "/" + (file)))                   \
      GTEST_SKIP() << "parity fixture " << (file) << " not in " << ::stwam::testing::ParityDir(); \
  } while (0)
