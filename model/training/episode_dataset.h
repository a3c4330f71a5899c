// Recorded episodes in the `stwam-episodes-v1` layout that `stwam-sim --record=DIR` writes:
//
//   DIR/dataset.json              {"format":"stwam-episodes-v1","control_hz":20,"state_dim":8,"action_dim":7,
//                                  "cameras":[{"name":"front","height":H,"width":W},...],"episodes":N}
//   DIR/episode_000000/meta.json  {"task":..,"instruction":..,"seed":..,"success":true,"num_steps":T,"shift":..}
//   DIR/episode_000000/states.f32  T x state_dim float32 little-endian (observed at step t)
//   DIR/episode_000000/actions.f32 T x action_dim float32 (applied after observing step t)
//   DIR/episode_000000/<camera>.rgb T x H x W x 3 uint8 RGB, top row first, upright
#pragma once

#include <torch/torch.h>

#include <map>
#include <string>
#include <vector>

#include "model/config.h"

namespace stwam {

struct RecordedCamera {
  std::string name;
  int height = 0, width = 0;
};

struct RecordedEpisode {
  std::string dir, task, instruction, shift;
  bool success = false;
  int64_t seed = 0;
  torch::Tensor states;                         // [T, state_dim] float32.
  torch::Tensor actions;                        // [T, action_dim] float32.
  std::map<std::string, torch::Tensor> frames;  // camera name -> [T, H, W, 3] uint8.
  int64_t steps() const { return states.size(0); }
};

struct EpisodeDatasetOptions {
  bool successful_only = true;  // Skip episodes whose meta says success = false.
  int max_episodes = 0;         // 0 = all.
};

// Immutable after Load; read it from any number of threads.
class EpisodeDataset {
 public:
  // Reads every episode listed under `dir`. Throws std::runtime_error naming the file and the problem
  // (missing file, wrong size, bad JSON, inconsistent dims); an episode directory without meta.json
  // (an interrupted recording) is skipped with a warning on stderr.
  static EpisodeDataset Load(const std::string& dir, const EpisodeDatasetOptions& options = {});

  const std::vector<RecordedEpisode>& episodes() const { return episodes_; }
  const std::vector<RecordedCamera>& cameras() const { return cameras_; }
  int state_dim() const { return state_dim_; }
  int action_dim() const { return action_dim_; }
  double control_hz() const { return control_hz_; }
  int64_t total_steps() const;
  // Episodes skipped by the options (failed ones).
  int skipped() const { return skipped_; }

 private:
  std::vector<RecordedEpisode> episodes_;
  std::vector<RecordedCamera> cameras_;
  int state_dim_ = 0, action_dim_ = 0, skipped_ = 0;
  double control_hz_ = 0;
};

// The model's composite input for steps `steps` of `episode`: [N, 3, H, W] float32 in [-1, 1], each
// camera resized (area) to the config's camera size when the recording differs, rotated if the
// config says so and placed at its offset; the rest is -1 (what the server does). Throws
// std::invalid_argument if the episode lacks one of the config's cameras.
torch::Tensor ComposeModelImages(const ModelConfig& config, const RecordedEpisode& episode,
                                 const std::vector<int64_t>& steps);

}  // namespace stwam
