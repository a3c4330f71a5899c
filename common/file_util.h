// Whole-file reading for every part of the project (model, server, clients, tools). Depends on the
// C++ standard library only, so LibTorch-only and gRPC-only targets alike can link it.
#pragma once

#include <string>

namespace stwam {

// Reads the file at `path` as bytes into `*out`. Returns false when it cannot be opened or read;
// `*out` is then left as it was. Thread-safe.
bool ReadFile(const std::string& path, std::string* out);

}  // namespace stwam
