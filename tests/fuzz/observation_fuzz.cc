// Fuzzes observation validation and image decoding (server/observation.h, server/image_decoder.h):
// every frame of a PushFramesRequest (format: observation_config.h) goes through
// ObservationDecoder::Decode, the last one as a query that needs its state. Errors must be
// INVALID_ARGUMENT; a decoded frame must have the composite's size with every value in [-1, 1], and
// for RAW_RGB8 cameras the composite must hold exactly the sent pixels at the camera's placement and
// rotation (checked by an independent reimplementation here).
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <string>
#include <vector>

#include "fuzz/fuzz_util.h"
#include "fuzz/observation_config.h"
#include "server/observation.h"

namespace stwam::fuzz {
namespace {

struct Layout {
  ModelConfig config;
  server::ObservationDecoder decoder;
  explicit Layout(int variant) : config(ObservationLayout(variant)), decoder(config) {}
};

const Layout& GetLayout(int variant) {
  static const Layout* layouts[2] = {new Layout(0), new Layout(1)};
  return *layouts[variant];
}

// The composite pixel the RAW camera image `img` puts at channel `ch` of (cam.x + c', cam.y + r').
void CheckRawPlacement(const ModelConfig& config, const v1::CameraImage& img, const std::vector<float>& out) {
  const CameraConfig* cam = nullptr;
  for (const auto& c : config.cameras)
    if (c.name == img.camera()) cam = &c;
  FUZZ_CHECK(cam != nullptr, "accepted unknown camera");
  const size_t plane = static_cast<size_t>(config.image_width) * config.image_height;
  const auto* px = reinterpret_cast<const unsigned char*>(img.data().data());
  for (int r = 0; r < cam->height; ++r) {
    for (int c = 0; c < cam->width; ++c) {
      const int y = cam->y + (cam->rotate_180 ? cam->height - 1 - r : r);
      const int x = cam->x + (cam->rotate_180 ? cam->width - 1 - c : c);
      for (int ch = 0; ch < 3; ++ch) {
        const float want = px[(static_cast<size_t>(r) * cam->width + c) * 3 + ch] / 127.5f - 1.0f;
        const float got = out[ch * plane + static_cast<size_t>(y) * config.image_width + x];
        FUZZ_CHECK(got == want, "camera %s pixel (%d, %d) channel %d: %f, sent %f", cam->name.c_str(), r, c, ch, got,
                   want);
      }
    }
  }
}

}  // namespace
}  // namespace stwam::fuzz

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace stwam;
  if (size < 1) return 0;
  const fuzz::Layout& layout = fuzz::GetLayout(fuzz::LayoutOf(data, size));
  v1::PushFramesRequest req;
  if (!req.ParseFromArray(data + 1, static_cast<int>(size - 1))) return 0;
  const ModelConfig& config = layout.config;
  for (int i = 0; i < req.frames_size(); ++i) {
    const v1::Observation& obs = req.frames(i);
    const bool query = i == req.frames_size() - 1;
    server::DecodedObservation out;
    const absl::Status st = layout.decoder.Decode(obs, query, "frames[" + std::to_string(i) + "]", &out);
    if (fuzz::Verbose())
      std::fprintf(stderr, "layout %d frames[%d]: %s\n", fuzz::LayoutOf(data, size), i, st.ToString().c_str());
    if (!st.ok()) {
      FUZZ_CHECK(st.code() == absl::StatusCode::kInvalidArgument, "unexpected status %s", st.ToString().c_str());
      FUZZ_CHECK(st.message().rfind("frames[", 0) == 0, "message does not start with the location: %s",
                 std::string(st.message()).c_str());
      continue;
    }
    FUZZ_CHECK(out.image.size() == 3 * static_cast<size_t>(config.image_width) * config.image_height,
               "composite has %zu values", out.image.size());
    for (float v : out.image) FUZZ_CHECK(v >= -1.0f && v <= 1.0f, "composite value %f outside [-1, 1]", v);
    FUZZ_CHECK(out.step == obs.step() && out.step >= 0, "step %lld", static_cast<long long>(out.step));
    if (query || obs.state_size() > 0) {
      FUZZ_CHECK(out.state.size() == static_cast<size_t>(config.state_dim), "state has %zu values", out.state.size());
      for (float v : out.state) FUZZ_CHECK(std::isfinite(v), "non-finite state accepted");
    }
    FUZZ_CHECK(obs.images_size() == static_cast<int>(config.cameras.size()), "accepted %d images", obs.images_size());
    for (const auto& img : obs.images())
      if (img.encoding() == v1::RAW_RGB8) fuzz::CheckRawPlacement(config, img, out.image);
  }
  return 0;
}
