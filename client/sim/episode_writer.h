// Writes recorded episodes in the stwam-episodes-v1 format (read by the trainer):
//
//   DIR/dataset.json   {"format":"stwam-episodes-v1","control_hz":20,"action_mode":"eef_delta",
//                       "state_dim":8,"action_dim":7,
//                       "cameras":[{"name":"front","height":H,"width":W},...],"episodes":N}
//   DIR/episode_000000/meta.json    {"task":..,"instruction":..,"seed":S,"success":b,"num_steps":T,"shift":..,
//                                   "labels":"executed"|"expert","first_step":K}
//   DIR/episode_000000/states.f32   T*8 float32 little-endian (state observed at step t)
//   DIR/episode_000000/actions.f32  T*7 float32 (action applied after observing step t)
//   DIR/episode_000000/<camera>.rgb T*H*W*3 uint8, RGB, top row first, upright (as sent to a server)
//
// dataset.json is rewritten (atomically, via rename) after every episode, so an interrupted
// recording stays readable; failed episodes are written too (success false). Recording into a
// directory that already holds a dataset appends after its episodes when the layout matches.
#pragma once

#include <array>
#include <cstdint>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

namespace stwam::sim {

struct CameraLayout {
  std::string name;
  int width = 0;
  int height = 0;
};

struct EpisodeInfo {
  std::string task;
  std::string instruction;
  uint64_t seed = 0;
  std::string shift = "none";
  std::string labels = "executed";  // Whose actions are recorded: executed, or expert (DAgger relabelling).
  int64_t first_step = 0;           // The scene's control step of the first recorded step (an expert takeover).
};

class EpisodeWriter {
 public:
  // Creates `dir` (with parents). Throws std::runtime_error on I/O errors or when `dir` holds a
  // dataset with another layout.
  EpisodeWriter(std::string dir, std::vector<CameraLayout> cameras, std::string action_mode, int state_dim,
                int action_dim, double control_hz);
  ~EpisodeWriter();

  void BeginEpisode(const EpisodeInfo& info);
  // One step: `images[i]` is cameras[i] (width*height*3 bytes each). Throws std::invalid_argument on
  // size mismatches, std::runtime_error on write errors.
  void AddStep(const std::vector<float>& state, const std::vector<float>& action,
               const std::vector<const std::vector<uint8_t>*>& images);
  // Closes the episode's files and writes meta.json and dataset.json.
  void EndEpisode(bool success);

  int episodes() const { return episodes_; }
  const std::string& dir() const { return dir_; }
  // Directory of episode `index`.
  std::string EpisodeDir(int index) const;

 private:
  void WriteDataset() const;

  std::string dir_;
  std::vector<CameraLayout> cameras_;
  std::string action_mode_;
  int state_dim_, action_dim_;
  double control_hz_;
  int episodes_ = 0;
  bool open_ = false;
  EpisodeInfo info_;
  int64_t steps_ = 0;
  std::ofstream states_, actions_;
  std::vector<std::unique_ptr<std::ofstream>> images_;
};

}  // namespace stwam::sim
