// Camera images to the model's composite input: decoding (RAW_RGB8, JPEG, PNG with OpenCV), strict
// validation against the model's camera layout, rotation and placement. Torch-free.
#pragma once

#include <string>
#include <vector>

#include "absl/status/status.h"
#include "model/config.h"
#include "stwam/v1/policy.pb.h"

namespace stwam::server {

struct ImageLimits {
  int max_width = 8192;  // Any declared size above these is refused before decoding.
  int max_height = 8192;
};

// Thread-safe (immutable after construction).
class ImageAssembler {
 public:
  // Copies the camera layout of `config` (config.cameras inside image_width x image_height).
  explicit ImageAssembler(const ModelConfig& config, ImageLimits limits = {});

  // Decodes `images` (exactly one per configured camera, any order), rotates the cameras marked
  // rotate_180, places each at its (x, y), and writes the composite as [3, H, W] row-major floats
  // in [-1, 1] (pixel / 127.5 - 1; uncovered pixels are -1) to `out`. INVALID_ARGUMENT names the
  // camera and the violated limit: unknown, missing or duplicate camera, unset encoding, size other
  // than the configured one (the server never resizes), RAW byte count, corrupt or truncated data.
  absl::Status Assemble(const google::protobuf::RepeatedPtrField<v1::CameraImage>& images,
                        std::vector<float>* out) const;

  int width() const { return width_; }
  int height() const { return height_; }

 private:
  std::vector<CameraConfig> cameras_;
  int width_, height_;
  ImageLimits limits_;
};

// Header-only size probes (no pixel decoding), exposed for tests. Return false if the header is
// malformed.
bool PngHeaderSize(const std::string& data, int* width, int* height);
bool JpegHeaderSize(const std::string& data, int* width, int* height);

}  // namespace stwam::server
