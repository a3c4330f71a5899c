// Camera images for the wire: resized client-side to the sizes the server announces in
// PolicyInfo (the server never resizes) and encoded as raw RGB, JPEG or PNG.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "stwam/v1/policy.pb.h"

namespace stwam::client {

namespace v1 = ::stwam::v1;

struct EncodeOptions {
  v1::ImageEncoding encoding = v1::RAW_RGB8;
  int jpeg_quality = 90;  // 1..100
};

// "raw" / "jpeg" / "png" -> encoding; INVALID_ARGUMENT otherwise.
absl::StatusOr<v1::ImageEncoding> ParseEncoding(const std::string& name);

// A rendered image as the camera produced it: RGB, top row first, width*height*3 bytes. Not owned.
struct RgbView {
  const uint8_t* data = nullptr;
  int width = 0;
  int height = 0;
};

// Resizes to width x height (area averaging when shrinking, bilinear when enlarging; a copy when the
// size already matches).
std::vector<uint8_t> ResizeRgb(const RgbView& image, int width, int height);

// One CameraImage of `camera` at the requested size. INVALID_ARGUMENT for a bad view, size or
// options; INTERNAL if OpenCV fails to encode.
absl::StatusOr<v1::CameraImage> EncodeCameraImage(const std::string& camera, const RgbView& image, int width,
                                                  int height, const EncodeOptions& options);

// Decodes a CameraImage back to RGB (top row first); for tests and tools.
absl::StatusOr<std::vector<uint8_t>> DecodeCameraImage(const v1::CameraImage& image);

// An Observation for `info`: one image per camera in info.cameras order (images[i] is the camera
// info.cameras(i)), each resized to that camera's width x height; `state` must have
// info.state_dim() finite values. INVALID_ARGUMENT when the counts disagree or the server does not
// list the encoding in info.encodings.
absl::StatusOr<v1::Observation> BuildObservation(const v1::PolicyInfo& info, int64_t step,
                                                 const std::vector<RgbView>& images, const std::vector<float>& state,
                                                 const EncodeOptions& options,
                                                 std::optional<uint64_t> noise_seed = std::nullopt);

}  // namespace stwam::client
