// The camera layouts the observation fuzzers decode against, and their input format (shared by
// observation_fuzz, policy_service_fuzz and make_seeds).
//
// Input: one selector byte, then a serialized stwam.v1.PushFramesRequest. Bit 0 of the selector
// picks the layout: 0 = preset "tiny" (two 48x64 cameras side by side in 96x64), 1 = a small
// layout with three cameras of different sizes at offsets, two of them rotated by 180 degrees, so
// every placement and rotation path is reached with a few hundred bytes of RAW data. The frames are
// history frames except the last, which is the query (its state is required).
#pragma once

#include <cstddef>
#include <cstdint>

#include "model/config.h"

namespace stwam::fuzz {

inline ModelConfig ObservationLayout(int variant) {
  ModelConfig c = PresetConfig("tiny");
  if (variant == 1) {
    c.image_width = 40;
    c.image_height = 24;
    c.cameras = {{"front", 16, 12, 0, 0, false}, {"wrist", 16, 12, 18, 4, true}, {"side", 6, 8, 34, 16, true}};
  }
  return c;
}

inline int LayoutOf(const uint8_t* data, size_t size) { return size > 0 ? (data[0] & 1) : 0; }

}  // namespace stwam::fuzz
