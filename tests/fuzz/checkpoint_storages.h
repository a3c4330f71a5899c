// The storage records checkpoint_fuzz packs next to a fuzzed data.pkl (shared with make_seeds, whose
// pickle seeds reference exactly these): data/<i> holds kStorageSizes[i] bytes.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>

namespace stwam::fuzz {

constexpr size_t kStorageSizes[] = {64, 256, 4, 0, 1024, 24, 8, 2};
constexpr size_t kNumStorages = sizeof(kStorageSizes) / sizeof(kStorageSizes[0]);

inline std::string StorageBytes(size_t i) {
  std::string s(kStorageSizes[i], '\0');
  for (size_t k = 0; k < s.size(); ++k) s[k] = static_cast<char>((i * 37 + k * 11) & 0xff);
  return s;
}

}  // namespace stwam::fuzz
