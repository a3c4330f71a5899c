// Camera sources for stwam-piper: V4L2 devices and video files through OpenCV VideoCapture, and
// a synthetic pattern for tests and dry runs. Images are returned at their native size as RGB;
// the client resizes them to the server's camera sizes (client/image_encoding.h).
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "absl/status/statusor.h"

namespace stwam::piper {

struct RgbImage {
  std::vector<uint8_t> data;  // width * height * 3, RGB, top row first.
  int width = 0;
  int height = 0;
};

// One camera. Read is called by one thread at a time.
class Camera {
 public:
  virtual ~Camera() = default;
  // The newest frame. Devices: the latest frame a background grabber has read (never a stale
  // buffered one); files: the next frame, rewinding at the end; synthetic: a moving pattern.
  // UNAVAILABLE when a device delivers no frame.
  virtual absl::StatusOr<RgbImage> Read() = 0;
};

// `spec`: "synthetic" or "synthetic:WxH" (default 128x96), a device path ("/dev/video0") or index
// ("0"), or a video file path. NOT_FOUND / INVALID_ARGUMENT when it cannot be opened.
absl::StatusOr<std::unique_ptr<Camera>> OpenCamera(const std::string& spec);

// "front=/dev/video0,wrist=/dev/video2" -> {{"front", "/dev/video0"}, {"wrist", "/dev/video2"}};
// INVALID_ARGUMENT for an entry without '=', an empty name or spec, or a repeated name.
absl::StatusOr<std::vector<std::pair<std::string, std::string>>> ParseCameraSpecs(const std::string& flag);

}  // namespace stwam::piper
