// Fuzzes the safetensors reader (model/io/safetensors.h): the input is the whole file. Malformed
// files must throw WeightError; a parsed file's tensors must be readable to their last byte (ASan
// checks) and match their declared dtype and shape, and writing them out again must give a file that
// parses to the same tensors and metadata.
#include <unistd.h>

#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <fstream>
#include <sstream>
#include <string>

#include "fuzz/fuzz_util.h"
#include "model/io/safetensors.h"

namespace {

uint64_t Checksum(const torch::Tensor& t) {
  const auto* p = static_cast<const uint8_t*>(t.data_ptr());
  uint64_t h = 1469598103934665603ull;
  for (size_t i = 0; i < t.nbytes(); ++i) h = (h ^ p[i]) * 1099511628211ull;
  return h;
}

std::string TempPath() {
  static const std::string path = "/tmp/stwam-safetensors-fuzz-" + std::to_string(getpid()) + ".safetensors";
  return path;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string bytes(reinterpret_cast<const char*>(data), size);
  stwam::SafetensorsFile file;
  try {
    file = stwam::ParseSafetensors(bytes, "fuzz.safetensors");
  } catch (const stwam::WeightError&) {
    return 0;
  }
  for (const auto& [name, t] : file.tensors) {
    FUZZ_CHECK(t.is_contiguous() && t.device().is_cpu(), "tensor '%s' layout", name.c_str());
    (void)Checksum(t);
  }
  // Round trip: what WriteSafetensors makes of the parsed tensors parses back to the same content.
  if (file.tensors.size() > 64) return 0;
  const std::string path = TempPath();
  stwam::WriteSafetensors(path, file.tensors, file.metadata);
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  std::remove(path.c_str());
  const stwam::SafetensorsFile again = stwam::ParseSafetensors(ss.str(), "rewritten");
  FUZZ_CHECK(again.metadata == file.metadata, "metadata changed in the round trip");
  FUZZ_CHECK(again.tensors.size() == file.tensors.size(), "tensor count changed");
  for (const auto& [name, t] : file.tensors) {
    auto it = again.tensors.find(name);
    FUZZ_CHECK(it != again.tensors.end(), "tensor '%s' lost", name.c_str());
    FUZZ_CHECK(it->second.scalar_type() == t.scalar_type() && it->second.sizes() == t.sizes() &&
                   Checksum(it->second) == Checksum(t),
               "tensor '%s' changed", name.c_str());
  }
  return 0;
}
