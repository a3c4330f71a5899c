// Reading and writing the safetensors format (8-byte little-endian header length, JSON header,
// raw little-endian data), as used by Hugging Face and by the parity fixtures.
#pragma once

#include <map>
#include <string>

#include "model/io/tensor_map.h"

namespace stwam {

struct SafetensorsFile {
  TensorMap tensors;                            // Zero-copy views into a read-only memory map.
  std::map<std::string, std::string> metadata;  // The header's "__metadata__" entries.
};

// Memory-maps `path` and returns its tensors. Every offset, dtype and shape is validated against
// the file size before any tensor is created, so a truncated or corrupt file throws WeightError
// naming the file and the problem; it never reads out of bounds. Supported dtypes: F64, F32, F16,
// BF16, I64, I32, I16, I8, U8, BOOL. Thread-safe (no shared state).
SafetensorsFile ReadSafetensors(const std::string& path);

// Parses safetensors bytes already in memory (copied into owned tensors). Same checks as above;
// `what` names the source in errors.
SafetensorsFile ParseSafetensors(const std::string& bytes, const std::string& what);

// Writes `tensors` (moved to CPU, made contiguous) with optional metadata to `path`, atomically
// (temporary file then rename). Throws WeightError on I/O failure or an unsupported dtype.
void WriteSafetensors(const std::string& path, const TensorMap& tensors,
                      const std::map<std::string, std::string>& metadata = {});

}  // namespace stwam
