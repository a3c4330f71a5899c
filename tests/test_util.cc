#include "test_util.h"

#include <cstdlib>
#include <filesystem>
#include <random>
#include <sstream>

namespace stwam::testing {

std::string ParityDir() {
  const char* env = std::getenv("STWAM_PARITY_DIR");
  std::string dir = env && *env ? env : STWAM_DEFAULT_PARITY_DIR;
  std::error_code ec;
  return std::filesystem::is_directory(dir, ec) ? dir : std::string();
}

SafetensorsFile LoadFixture(const std::string& file) { return ReadSafetensors(ParityDir() + "/" + file); }

std::string MakeTempDir(const std::string& tag) {
  std::random_device rd;
  auto dir = std::filesystem::temp_directory_path() / ("stwam-" + tag + "-" + std::to_string(rd()));
  std::filesystem::create_directories(dir);
  return dir.string();
}

::testing::AssertionResult AllClose(const torch::Tensor& actual, const torch::Tensor& expected, double atol,
                                    double rtol) {
  if (actual.sizes() != expected.sizes()) {
    std::ostringstream out;
    out << "shape " << actual.sizes() << " != expected " << expected.sizes();
    return ::testing::AssertionFailure() << out.str();
  }
  auto a = actual.detach().to(torch::kCPU, torch::kFloat64);
  auto b = expected.detach().to(torch::kCPU, torch::kFloat64);
  if (a.numel() == 0) return ::testing::AssertionSuccess();
  auto diff = (a - b).abs();
  if (!torch::isfinite(a).all().item<bool>()) return ::testing::AssertionFailure() << "actual has non-finite values";
  auto excess = diff - (atol + rtol * b.abs());  // > 0 where the tolerance is exceeded.
  if (excess.max().item<double>() <= 0.0) return ::testing::AssertionSuccess();
  int64_t idx = excess.flatten().argmax().item<int64_t>();
  std::ostringstream out;
  out << "max abs diff " << diff.max().item<double>() << " (atol " << atol << ", rtol " << rtol
      << "); worst at flat index " << idx << ": actual " << a.flatten()[idx].item<double>() << " expected "
      << b.flatten()[idx].item<double>();
  return ::testing::AssertionFailure() << out.str();
}

PolicyQuery RandomQuery(const Policy& policy, const std::shared_ptr<const TextContext>& text, uint64_t seed) {
  const auto& c = policy.config();
  torch::manual_seed(seed);
  PolicyQuery q;
  q.image = torch::rand({3, c.image_height, c.image_width}) * 2 - 1;
  q.state = torch::randn({c.state_dim});
  q.history_dino = torch::randn({c.dino.embed_dim, c.HistoryFrames(), c.DinoGridHeight(), c.DinoGridWidth()});
  q.text = text;
  q.noise_seed = seed;
  return q;
}

uint64_t GetLE(const std::string& b, size_t at, int n) {
  uint64_t v = 0;
  for (int i = n; i-- > 0;) v = (v << 8) | static_cast<uint8_t>(b[at + static_cast<size_t>(i)]);
  return v;
}

void PutLE(std::string* b, size_t at, uint64_t v, int n) {
  for (int i = 0; i < n; ++i) (*b)[at + static_cast<size_t>(i)] = static_cast<char>((v >> (8 * i)) & 0xff);
}

size_t CentralHeader(const std::string& zip, const std::string& name) {
  const size_t eocd = zip.rfind(std::string("PK\x05\x06", 4));
  size_t p = GetLE(zip, eocd + 16, 4);
  while (zip.compare(p, 4, std::string("PK\x01\x02", 4)) == 0) {
    const size_t name_len = GetLE(zip, p + 28, 2);
    if (zip.compare(p + 46, name_len, name) == 0) return p;
    p += 46 + name_len + GetLE(zip, p + 30, 2) + GetLE(zip, p + 32, 2);
  }
  ADD_FAILURE() << "no central directory entry " << name;
  return 0;
}

}  // namespace stwam::testing
