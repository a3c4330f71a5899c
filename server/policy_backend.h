// The ModelBackend that wraps stwam::Policy. This header is torch-free; policy_backend.cc is the only
// server translation unit that includes LibTorch.
#pragma once

#include <cstdint>
#include <memory>
#include <string>

#include "absl/status/statusor.h"
#include "server/model_backend.h"

namespace stwam::server {

struct PolicyBackendOptions {
  std::string model_dir;  // Either a model directory (config.json, stats, weights) ...
  std::string preset;     // ... or a preset name with random weights from `seed`.
  uint64_t seed = 0;
  std::string device = "cpu";     // "cpu", "cuda", "cuda:1".
  std::string dtype = "float32";  // float32 | bfloat16 | float16 (also fp32, bf16, fp16).
};

// Loads the policy. INVALID_ARGUMENT for bad options (unknown preset/device/dtype), NOT_FOUND or
// INTERNAL when loading fails, with the loader's message.
absl::StatusOr<std::unique_ptr<ModelBackend>> CreatePolicyBackend(const PolicyBackendOptions& options);

// Applies the process's CPU thread rule (model/cpu_threads.h) for `num_threads` (0 = the CPUs the
// process may use) and returns what it set, for the log. Call once, before the first backend loads.
std::string ConfigureServingThreads(int num_threads);

}  // namespace stwam::server
