// Per-dimension linear normalisation of robot actions and states with dataset statistics, as
// the official LinearNormalizer / SingleFieldLinearNormalizer does it, and the statistics file
// (dataset_stats.json) it reads: {"action": {"default": {"global_min": [...], "global_max",
// "global_q01", "global_q99", "global_mean", "global_std"}}, "state": {...}}.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "model/io/tensor_map.h"

namespace stwam {

enum class NormalizationMode {
  kMinMax,    // [min, max] -> [-1, 1] (LIBERO).
  kZScore,    // (x - mean) / (std + 1e-8) (RoboTwin).
  kQuantile,  // [q01, q99] -> [-1, 1].
};

// Accepts the ModelConfig names "min_max", "z_score", "q01_q99" and the official spellings
// "min/max", "z-score", "q01/q99". Throws std::invalid_argument listing them otherwise.
NormalizationMode ParseNormalizationMode(const std::string& name);
std::string NormalizationModeName(NormalizationMode mode);  // "min_max", "z_score", "q01_q99".

// Statistics of one field. Global entries are float32 CPU tensors of shape [dim]; an undefined
// tensor means the file did not have it. `stepwise` holds the official per-action-step entries
// (file keys "stepwise_<name>", shape [steps, dim]) keyed by <name>; it is carried through
// ToJson but never used for normalisation (the released configs use global statistics).
struct FieldStats {
  torch::Tensor min, max, q01, q99, mean, std;
  TensorMap stepwise;
};

struct DatasetStats {
  FieldStats action;
  FieldStats state;
  std::optional<int64_t> num_episodes;
  std::optional<int64_t> num_transitions;  // File key "num_transition".
};

// Immutable after construction; all methods are const and thread-safe. Inputs may be on any
// device and of any floating dtype: they are computed in float32 (float64 stays float64), as the
// official code does, and the result is float32 (or float64) on the input's device.
class ActionStateNormalizer {
 public:
  // Reads `path` and builds a normaliser for `mode` (see ParseNormalizationMode) from the
  // "global_*" entries under action.<key> and state.<key>. Throws std::invalid_argument naming
  // the file and the missing key, non-numeric entry or wrong length (action_dim / state_dim);
  // entries the mode does not use may be absent. Unknown keys are ignored.
  static ActionStateNormalizer FromJsonFile(const std::string& path, const std::string& mode, int action_dim,
                                            int state_dim, const std::string& key = "default");
  // Same from JSON text; `what` names the source in errors.
  static ActionStateNormalizer FromJsonText(const std::string& text, const std::string& mode, int action_dim,
                                            int state_dim, const std::string& key = "default",
                                            const std::string& what = "dataset stats");
  // From statistics in memory (e.g. ComputeStats). Throws std::invalid_argument if an entry the
  // mode needs is undefined or not 1-D.
  static ActionStateNormalizer FromStats(DatasetStats stats, const std::string& mode);
  // Statistics min = q01 = -1, max = q99 = 1, mean = 0, std = 1: the identity map (up to the
  // +-5 clamp of the Normalize* methods), for untrained or randomly initialised models.
  static ActionStateNormalizer Identity(int action_dim, int state_dim, const std::string& mode);

  // Official dataset statistics from per-episode data: each episode's actions [N_e, A] are
  // expanded into windows of `action_horizon` steps (index clamped to the last row), states
  // [N_e, S] are one step. Per episode and step: min, max, mean, unbiased variance, and linear
  // 1%/99% quantiles over the episode's rows; then global min/max = extreme over episodes and
  // steps, q01/q99 = min/max of the per-episode quantiles (not a pooled quantile), mean = mean
  // of the per-episode means (episodes weigh equally), std = sqrt(mean(var + (mean_e - mean)^2)).
  // Stepwise entries are filled too. Throws std::invalid_argument for no episodes, mismatched
  // counts or widths, or an episode with fewer than 2 rows (its variance would be NaN).
  static DatasetStats ComputeStats(const std::vector<torch::Tensor>& episode_actions,
                                   const std::vector<torch::Tensor>& episode_states, int64_t action_horizon);
  // One episode with action_horizon 1: plain per-dimension statistics over the N rows.
  static DatasetStats ComputeStats(const torch::Tensor& actions, const torch::Tensor& states);

  // x * scale + offset, clamped to [-5, 5]. Throws std::invalid_argument if the last dimension
  // is not state_dim / action_dim.
  torch::Tensor NormalizeState(const torch::Tensor& raw) const;
  torch::Tensor NormalizeAction(const torch::Tensor& raw) const;
  // (x - offset) / scale, not clamped (the official backward pass has no clamp).
  torch::Tensor UnnormalizeAction(const torch::Tensor& normalized) const;

  // A copy whose constants live on `device`, so calls with inputs there copy nothing.
  ActionStateNormalizer To(const torch::Device& device) const;

  // The statistics in the official file layout (2-space indent, keys in the official order,
  // field key `key`), readable by the official load_dataset_stats_from_json.
  std::string ToJson(const std::string& key = "default") const;

  NormalizationMode mode() const { return mode_; }
  int action_dim() const { return action_dim_; }
  int state_dim() const { return state_dim_; }
  const DatasetStats& stats() const { return stats_; }

 private:
  struct Affine {
    torch::Tensor scale, offset;  // [dim] float32.
  };
  ActionStateNormalizer(DatasetStats stats, NormalizationMode mode);
  static Affine MakeAffine(const FieldStats& stats, NormalizationMode mode);
  static torch::Tensor Forward(const Affine& affine, const torch::Tensor& x, int dim, const char* field);

  DatasetStats stats_;
  NormalizationMode mode_;
  int action_dim_ = 0;
  int state_dim_ = 0;
  Affine action_, state_;
};

}  // namespace stwam
