// The ST-WAM action path as one object: observation batch in, un-normalized action chunks out.
// This is the only model interface the server uses.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "model/config.h"
#include "model/rtc.h"
#include "model/stage_timings.h"

namespace stwam {

class StwamModel;

struct PolicyOptions {
  torch::Device device = torch::kCPU;
  torch::ScalarType dtype = torch::kFloat32;  // kFloat32, kBFloat16 or kFloat16.
  bool static_cache = true;  // Reuse the prefix K/V across denoising steps (exact; off only for checks).
};

// The compute dtype a flag or option names: float32 (fp32), bfloat16 (bf16) or float16 (fp16).
// Throws std::invalid_argument naming the accepted names for anything else.
torch::ScalarType ParseDtype(const std::string& name);

// An instruction encoded once and shared by every session that uses it. Immutable.
struct TextContext {
  std::string instruction;
  torch::Tensor context;  // [max_length, text_dim] on the policy's device/dtype; pads are zero rows.
};

// One independent query. Tensors may live on any device; the policy moves them.
struct PolicyQuery {
  torch::Tensor image;                      // [3, H, W] float in [-1, 1], the composite camera layout of the config.
  torch::Tensor state;                      // [state_dim] raw robot state (normalized inside with the dataset stats).
  torch::Tensor history_dino;               // [dino_dim, history_frames, h, w] DINO latents at the history offsets
                                            // (oldest first); undefined = use the current frame for every slot.
  std::shared_ptr<const TextContext> text;  // From Policy::EncodeInstruction; required.
  std::optional<uint64_t> noise_seed;       // Same seed + inputs = same chunk, batched or not.
  // Vision-language hidden states for CAIR ([L, vlm_dim] and bool [L], true = real token). When
  // undefined and CAIR is on, the policy runs its vision-language encoder.
  torch::Tensor vlm_hidden;
  torch::Tensor vlm_mask;
  // Real-time chunking: sample this chunk consistent with the one still executing (config().rtc). The
  // returned chunk's first rtc->delay actions are rtc->prefix's, exactly. Queries with and without it
  // may share a batch; each gets what it would get alone.
  std::optional<RtcRequest> rtc;
};

struct PolicyOutput {
  torch::Tensor actions;       // [B, action_horizon, action_dim] float32 on CPU, un-normalized.
  torch::Tensor current_dino;  // [B, dino_dim, h, w] float32 on CPU: the current frames' DINO latents,
                               // so callers can keep them as history without re-encoding.
  StageTimings timings;
};

class Policy {
 public:
  virtual ~Policy() = default;

  // Loads config.json, the dataset stats and weights from `model_dir`. Throws std::runtime_error
  // (WeightError for weight files) with the path and the problem.
  static std::unique_ptr<Policy> Load(const std::string& model_dir, const PolicyOptions& options = {});

  // A model with deterministic random weights (from `seed`), identity normalization and a
  // character-level tokenizer, for tests, benchmarks and serving before training. Throws
  // std::invalid_argument for an invalid config.
  static std::unique_ptr<Policy> Random(const ModelConfig& config, uint64_t seed, const PolicyOptions& options = {});

  // Serves an already built model (e.g. one the trainer just optimised); takes ownership and moves
  // it to options.device/dtype. Throws std::invalid_argument for a null model.
  static std::unique_ptr<Policy> FromModel(std::unique_ptr<StwamModel> model, const PolicyOptions& options = {});

  // Writes a model directory that Load reads back: config.json, dataset stats, the checkpoint
  // (official payload naming) and the frozen encoders' files. Throws std::runtime_error on I/O errors.
  virtual void Save(const std::string& model_dir) const = 0;

  virtual const ModelConfig& config() const = 0;
  virtual const PolicyOptions& options() const = 0;

  // Encodes the prompt template around `instruction` with the text encoder. Thread-safe. Throws
  // std::runtime_error if the model directory has no text encoder (contexts precomputed offline).
  virtual std::shared_ptr<const TextContext> EncodeInstruction(const std::string& instruction) = 0;

  // DINO latents of `images` ([N, 3, H, W] in [-1, 1]) -> [N, dino_dim, h, w] float32 on CPU, for the
  // history buffer. Thread-safe.
  virtual torch::Tensor EncodeHistoryFrames(const torch::Tensor& images) = 0;

  // Runs the batch through the action path. Queries are independent: a query's result does not
  // depend on what else is in the batch (up to float rounding). Throws std::invalid_argument naming
  // the query and the field for malformed inputs. Not thread-safe: one caller at a time per policy.
  virtual PolicyOutput Act(const std::vector<PolicyQuery>& batch) = 0;
};

}  // namespace stwam
