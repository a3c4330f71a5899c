#include "client/image_encoding.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace stwam::client {

absl::StatusOr<v1::ImageEncoding> ParseEncoding(const std::string& name) {
  if (name == "raw") return v1::RAW_RGB8;
  if (name == "jpeg") return v1::JPEG;
  if (name == "png") return v1::PNG;
  return absl::InvalidArgumentError("unknown image encoding '" + name + "' (known: raw, jpeg, png)");
}

std::vector<uint8_t> ResizeRgb(const RgbView& image, int width, int height) {
  const size_t bytes = static_cast<size_t>(width) * height * 3;
  if (image.width == width && image.height == height) return std::vector<uint8_t>(image.data, image.data + bytes);
  cv::Mat src(image.height, image.width, CV_8UC3, const_cast<uint8_t*>(image.data));
  std::vector<uint8_t> out(bytes);
  cv::Mat dst(height, width, CV_8UC3, out.data());
  const bool shrink = width <= image.width && height <= image.height;
  cv::resize(src, dst, cv::Size(width, height), 0, 0, shrink ? cv::INTER_AREA : cv::INTER_LINEAR);
  return out;
}

absl::StatusOr<v1::CameraImage> EncodeCameraImage(const std::string& camera, const RgbView& image, int width,
                                                  int height, const EncodeOptions& options) {
  if (!image.data || image.width <= 0 || image.height <= 0) {
    return absl::InvalidArgumentError("camera '" + camera + "': empty image");
  }
  if (width <= 0 || height <= 0) {
    return absl::InvalidArgumentError("camera '" + camera + "': target size " + std::to_string(width) + "x" +
                                      std::to_string(height) + " must be positive");
  }
  v1::CameraImage out;
  out.set_camera(camera);
  out.set_width(width);
  out.set_height(height);
  out.set_encoding(options.encoding);
  std::vector<uint8_t> rgb = ResizeRgb(image, width, height);
  if (options.encoding == v1::RAW_RGB8) {
    out.set_data(rgb.data(), rgb.size());
    return out;
  }
  if (options.encoding != v1::JPEG && options.encoding != v1::PNG) {
    return absl::InvalidArgumentError("camera '" + camera + "': unsupported encoding " +
                                      std::to_string(static_cast<int>(options.encoding)));
  }
  if (options.encoding == v1::JPEG && (options.jpeg_quality < 1 || options.jpeg_quality > 100)) {
    return absl::InvalidArgumentError("jpeg_quality " + std::to_string(options.jpeg_quality) + " is not in 1..100");
  }
  cv::Mat src(height, width, CV_8UC3, rgb.data()), bgr;
  cv::cvtColor(src, bgr, cv::COLOR_RGB2BGR);  // OpenCV codecs take BGR.
  std::vector<uchar> buf;
  std::vector<int> params;
  if (options.encoding == v1::JPEG) params = {cv::IMWRITE_JPEG_QUALITY, options.jpeg_quality};
  if (!cv::imencode(options.encoding == v1::JPEG ? ".jpg" : ".png", bgr, buf, params)) {
    return absl::InternalError("camera '" + camera + "': OpenCV failed to encode");
  }
  out.set_data(buf.data(), buf.size());
  return out;
}

absl::StatusOr<std::vector<uint8_t>> DecodeCameraImage(const v1::CameraImage& image) {
  const size_t bytes = static_cast<size_t>(image.width()) * image.height() * 3;
  if (image.encoding() == v1::RAW_RGB8) {
    if (image.data().size() != bytes) return absl::InvalidArgumentError("raw image has the wrong byte count");
    return std::vector<uint8_t>(image.data().begin(), image.data().end());
  }
  std::vector<uchar> buf(image.data().begin(), image.data().end());
  cv::Mat bgr = cv::imdecode(buf, cv::IMREAD_COLOR);
  if (bgr.empty() || bgr.cols != image.width() || bgr.rows != image.height()) {
    return absl::InvalidArgumentError("camera '" + image.camera() + "': cannot decode or size mismatch");
  }
  std::vector<uint8_t> out(bytes);
  cv::Mat rgb(image.height(), image.width(), CV_8UC3, out.data());
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  return out;
}

absl::StatusOr<v1::Observation> BuildObservation(const v1::PolicyInfo& info, int64_t step,
                                                 const std::vector<RgbView>& images, const std::vector<float>& state,
                                                 const EncodeOptions& options, std::optional<uint64_t> noise_seed) {
  if (static_cast<int>(images.size()) != info.cameras_size()) {
    return absl::InvalidArgumentError("BuildObservation: " + std::to_string(images.size()) +
                                      " images for a server with " + std::to_string(info.cameras_size()) + " cameras");
  }
  if (static_cast<int>(state.size()) != info.state_dim()) {
    return absl::InvalidArgumentError("BuildObservation: state has " + std::to_string(state.size()) +
                                      " values, the server wants state_dim " + std::to_string(info.state_dim()));
  }
  for (float v : state) {
    if (!std::isfinite(v)) return absl::InvalidArgumentError("BuildObservation: state is not finite");
  }
  if (info.encodings_size() > 0 &&
      std::find(info.encodings().begin(), info.encodings().end(), options.encoding) == info.encodings().end()) {
    return absl::InvalidArgumentError("BuildObservation: the server does not accept encoding " +
                                      v1::ImageEncoding_Name(options.encoding));
  }
  v1::Observation obs;
  obs.set_step(step);
  for (int i = 0; i < info.cameras_size(); ++i) {
    const auto& cam = info.cameras(i);
    auto img = EncodeCameraImage(cam.name(), images[static_cast<size_t>(i)], cam.width(), cam.height(), options);
    if (!img.ok()) return img.status();
    *obs.add_images() = std::move(*img);
  }
  obs.mutable_state()->Add(state.begin(), state.end());
  if (noise_seed) obs.set_noise_seed(*noise_seed);
  return obs;
}

}  // namespace stwam::client
