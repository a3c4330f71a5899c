// Visual distribution shifts after the ST-WAM paper's categories. Parameters are drawn per episode
// from (shift_seed, episode seed) and scaled by strength in [0, 1]:
//   background    table / wall / floor: recoloured toward a random colour (blend = strength) and,
//                 with probability strength, given another texture (checker, gradient, speckle).
//   lighting      light intensity x U[1 - 0.7s, 1 + 0.7s], colour tint (blend 0.5s), direction tilted
//                 by up to 60 deg * s, headlight scaled likewise.
//   object_color  task objects recoloured toward a random colour (blend = strength).
//   camera        front camera moved by up to 0.12 m * s per axis, its aim point by up to 0.08 m * s,
//                 fovy x U[1 - 0.15s, 1 + 0.15s]; the wrist camera tilted by up to 6 deg * s.
//   noise         Gaussian pixel noise, sigma = 40 * s (0..255 scale), fresh per frame.
//   compound      all of the above at once.
// The colour markers (magenta on the table) are never changed.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "client/sim/scene.h"

namespace stwam::sim {

enum class ShiftType { kNone, kBackground, kLighting, kObjectColor, kCamera, kNoise, kCompound };
std::vector<std::string> ShiftNames();
std::string ShiftName(ShiftType type);
// Throws std::invalid_argument naming the known shifts.
ShiftType ParseShift(const std::string& name);

struct ShiftOptions {
  ShiftType type = ShiftType::kNone;
  double strength = 0.5;
  uint64_t seed = 0;
};

// Applies shifts to one model. Remembers the unshifted parameters at construction.
class VisualShifter {
 public:
  // `object_geoms`: the geoms the object_color shift recolours. Throws std::invalid_argument for a
  // strength outside [0, 1].
  VisualShifter(const mjModel* model, std::vector<int> object_geoms, const ShiftOptions& options);

  // Restores the unshifted model, then applies this episode's shift and recomputes kinematics
  // (camera and light poses) in `data`.
  void Apply(uint64_t episode_seed, mjModel* model, mjData* data);
  // Adds this shift's pixel noise (noise, compound) to an RGB image; deterministic per
  // (episode, step, camera).
  void ApplyImageNoise(int64_t step, int camera_index, std::vector<uint8_t>* rgb) const;

  const ShiftOptions& options() const { return options_; }

 private:
  ShiftOptions options_;
  std::vector<int> object_geoms_;
  uint64_t episode_seed_ = 0;
  // Unshifted copies.
  std::vector<float> geom_rgba_, mat_rgba_, light_diffuse_, light_ambient_;
  std::vector<mjtNum> light_dir_, cam_pos_, cam_quat_, cam_fovy_;
  std::vector<int> geom_matid_;
  float head_ambient_[3], head_diffuse_[3];
};

}  // namespace stwam::sim
