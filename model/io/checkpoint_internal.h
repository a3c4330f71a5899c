// Facts of the torch.save format and message helpers shared by the checkpoint units of model/io
// (unpickler, pickler, zip guard, checkpoint.cc). Not an interface for other code. All functions are
// pure and thread-safe.
#pragma once

#include <torch/torch.h>

#include <cstddef>
#include <string>

namespace stwam {

// A torch.*Storage class and the dtype of its elements.
struct StorageType {
  const char* name;  // As in `GLOBAL 'torch <name>'`.
  torch::ScalarType dtype;
};

// The storage type named `name` (e.g. "FloatStorage"), or of `dtype`; nullptr when there is none.
const StorageType* FindStorageType(const std::string& name);
const StorageType* FindStorageType(torch::ScalarType dtype);

// Strict UTF-8 (no surrogates, no overlong forms), as JSON and Python's decoder of pickled str need.
bool IsValidUtf8(const std::string& s);

// Printable rendering of untrusted names for error messages: bytes outside ASCII 0x20..0x7e become
// \xNN, and more than `max_len` bytes are cut and marked "...".
std::string Printable(const std::string& s, size_t max_len = 80);

// The first line of a (LibTorch) message, without its newline.
std::string FirstLine(const std::string& s);

}  // namespace stwam
