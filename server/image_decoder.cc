#include "server/image_decoder.h"

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <exception>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

namespace stwam::server {

namespace {

uint32_t Be32(const unsigned char* p) {
  return (uint32_t(p[0]) << 24) | (uint32_t(p[1]) << 16) | (uint32_t(p[2]) << 8) | uint32_t(p[3]);
}
uint16_t Be16(const unsigned char* p) { return static_cast<uint16_t>((p[0] << 8) | p[1]); }

const unsigned char kPngSignature[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'};

std::string CameraList(const std::vector<CameraConfig>& cams) {
  std::string s;
  for (const auto& c : cams) s += (s.empty() ? "" : ", ") + c.name;
  return s;
}

std::string Dims(int w, int h) { return std::to_string(w) + "x" + std::to_string(h); }

absl::Status Bad(const std::string& camera, const std::string& what) {
  return absl::InvalidArgumentError("camera '" + camera + "': " + what);
}

// Ends with the IEND chunk (length 0, type, CRC): a truncated PNG does not.
bool PngHasEnd(const std::string& d) {
  static const unsigned char kIend[12] = {0, 0, 0, 0, 'I', 'E', 'N', 'D', 0xAE, 0x42, 0x60, 0x82};
  return d.size() >= 12 && std::memcmp(d.data() + d.size() - 12, kIend, 12) == 0;
}

// Ends with the EOI marker: libjpeg silently pads a truncated file with gray, so check it here.
bool JpegHasEnd(const std::string& d) {
  return d.size() >= 4 && static_cast<unsigned char>(d[d.size() - 2]) == 0xFF &&
         static_cast<unsigned char>(d[d.size() - 1]) == 0xD9;
}

}  // namespace

bool PngHeaderSize(const std::string& data, int* width, int* height) {
  // Signature, then the IHDR chunk: length 13, "IHDR", width, height.
  if (data.size() < 33) return false;
  const auto* p = reinterpret_cast<const unsigned char*>(data.data());
  if (std::memcmp(p, kPngSignature, 8) != 0 || Be32(p + 8) != 13 || std::memcmp(p + 12, "IHDR", 4) != 0) return false;
  uint32_t w = Be32(p + 16), h = Be32(p + 20);
  if (w == 0 || h == 0 || w > 0x7fffffff || h > 0x7fffffff) return false;
  *width = static_cast<int>(w);
  *height = static_cast<int>(h);
  return true;
}

bool JpegHeaderSize(const std::string& data, int* width, int* height) {
  const auto* p = reinterpret_cast<const unsigned char*>(data.data());
  const size_t n = data.size();
  if (n < 4 || p[0] != 0xFF || p[1] != 0xD8) return false;
  size_t i = 2;
  while (i + 4 <= n) {
    if (p[i] != 0xFF) return false;
    unsigned char marker = p[i + 1];
    if (marker == 0xFF) {  // Fill byte.
      ++i;
      continue;
    }
    if (marker == 0xD8 || marker == 0x01 || (marker >= 0xD0 && marker <= 0xD7)) {  // No length field.
      i += 2;
      continue;
    }
    if (marker == 0xD9 || marker == 0xDA) return false;  // End or scan data before any frame header.
    const size_t len = Be16(p + i + 2);
    if (len < 2 || i + 2 + len > n) return false;
    // SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC) carry the frame size.
    if (marker >= 0xC0 && marker <= 0xCF && marker != 0xC4 && marker != 0xC8 && marker != 0xCC) {
      if (len < 7) return false;
      const int h = Be16(p + i + 5), w = Be16(p + i + 7);
      if (w == 0 || h == 0) return false;
      *width = w;
      *height = h;
      return true;
    }
    i += 2 + len;
  }
  return false;
}

ImageAssembler::ImageAssembler(const ModelConfig& config, ImageLimits limits)
    : cameras_(config.cameras), width_(config.image_width), height_(config.image_height), limits_(limits) {}

absl::Status ImageAssembler::Assemble(const google::protobuf::RepeatedPtrField<v1::CameraImage>& images,
                                      std::vector<float>* out) const {
  const size_t plane = static_cast<size_t>(width_) * height_;
  out->assign(3 * plane, -1.0f);
  std::vector<bool> seen(cameras_.size(), false);
  for (int i = 0; i < images.size(); ++i) {
    const v1::CameraImage& img = images[i];
    size_t ci = 0;
    while (ci < cameras_.size() && cameras_[ci].name != img.camera()) ++ci;
    if (ci == cameras_.size()) {
      std::string name = img.camera().size() > 64 ? img.camera().substr(0, 64) + "..." : img.camera();
      return absl::InvalidArgumentError("images[" + std::to_string(i) + "]: unknown camera '" + name +
                                        "' (this model's cameras: " + CameraList(cameras_) + ")");
    }
    const CameraConfig& cam = cameras_[ci];
    if (seen[ci]) return Bad(cam.name, "appears more than once in the observation");
    seen[ci] = true;

    if (img.width() <= 0 || img.height() <= 0 || img.width() > limits_.max_width || img.height() > limits_.max_height) {
      return Bad(cam.name, "declared size " + Dims(img.width(), img.height()) + " is outside 1x1.." +
                               Dims(limits_.max_width, limits_.max_height));
    }
    if (img.width() != cam.width || img.height() != cam.height) {
      return Bad(cam.name, "image is " + Dims(img.width(), img.height()) + " (width x height) but the model expects " +
                               Dims(cam.width, cam.height) + "; the server does not resize");
    }
    const std::string& data = img.data();
    cv::Mat decoded;  // 8-bit, 3 channels; `bgr` says the channel order.
    bool bgr = false;
    switch (img.encoding()) {
      case v1::RAW_RGB8: {
        const size_t expect = static_cast<size_t>(cam.width) * cam.height * 3;
        if (data.size() != expect) {
          return Bad(cam.name, "RAW_RGB8 data has " + std::to_string(data.size()) +
                                   " bytes, expected width*height*3 = " + std::to_string(expect));
        }
        decoded = cv::Mat(cam.height, cam.width, CV_8UC3, const_cast<char*>(data.data()));
        break;
      }
      case v1::JPEG:
      case v1::PNG: {
        const bool png = img.encoding() == v1::PNG;
        const char* kind = png ? "PNG" : "JPEG";
        int hw = 0, hh = 0;
        if (!(png ? PngHeaderSize(data, &hw, &hh) : JpegHeaderSize(data, &hw, &hh))) {
          return Bad(cam.name, std::string("corrupt ") + kind + " data (no valid header in " +
                                   std::to_string(data.size()) + " bytes)");
        }
        if (hw != cam.width || hh != cam.height) {
          return Bad(cam.name, std::string(kind) + " header says " + Dims(hw, hh) + " but the model expects " +
                                   Dims(cam.width, cam.height));
        }
        if (!(png ? PngHasEnd(data) : JpegHasEnd(data))) {
          return Bad(cam.name, std::string("corrupt ") + kind + " data (truncated: no end marker)");
        }
        try {
          cv::Mat buf(1, static_cast<int>(data.size()), CV_8UC1, const_cast<char*>(data.data()));
          decoded = cv::imdecode(buf, cv::IMREAD_COLOR);
        } catch (const std::exception&) {
          decoded.release();
        }
        if (decoded.empty() || decoded.type() != CV_8UC3) {
          return Bad(cam.name, std::string("corrupt ") + kind + " data (the decoder rejected it)");
        }
        if (decoded.cols != cam.width || decoded.rows != cam.height) {
          return Bad(cam.name, std::string(kind) + " decodes to " + Dims(decoded.cols, decoded.rows) +
                                   " but the model expects " + Dims(cam.width, cam.height));
        }
        bgr = true;
        break;
      }
      default:
        return Bad(cam.name, "encoding " + std::to_string(static_cast<int>(img.encoding())) +
                                 " is not one of RAW_RGB8, JPEG, PNG");
    }
    if (cam.x < 0 || cam.y < 0 || cam.x + cam.width > width_ || cam.y + cam.height > height_) {
      return absl::InternalError("camera '" + cam.name + "' lies outside the composite image");
    }
    // Write straight into the CHW composite; rotation by 180 degrees reverses rows and columns.
    const int r0 = cam.rotate_180 ? cam.height - 1 : 0, dr = cam.rotate_180 ? -1 : 1;
    const int c0 = cam.rotate_180 ? cam.width - 1 : 0, dc = cam.rotate_180 ? -1 : 1;
    const int ch_r = bgr ? 2 : 0, ch_b = bgr ? 0 : 2;
    float* planes[3] = {out->data(), out->data() + plane, out->data() + 2 * plane};
    for (int r = 0; r < cam.height; ++r) {
      const unsigned char* row = decoded.ptr<unsigned char>(r);
      const int y = cam.y + r0 + dr * r;
      std::ptrdiff_t dst = static_cast<std::ptrdiff_t>(y) * width_ + cam.x + c0;
      for (int c = 0; c < cam.width; ++c, dst += dc) {
        const unsigned char* px = row + 3 * c;
        planes[0][dst] = px[ch_r] / 127.5f - 1.0f;
        planes[1][dst] = px[1] / 127.5f - 1.0f;
        planes[2][dst] = px[ch_b] / 127.5f - 1.0f;
      }
    }
  }
  for (size_t ci = 0; ci < cameras_.size(); ++ci) {
    if (!seen[ci]) {
      return absl::InvalidArgumentError("missing camera '" + cameras_[ci].name +
                                        "' (this model needs exactly: " + CameraList(cameras_) + ")");
    }
  }
  return absl::OkStatus();
}

}  // namespace stwam::server
