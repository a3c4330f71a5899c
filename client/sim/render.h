// Headless offscreen rendering of MuJoCo cameras: OSMesa (software, default) or EGL with the
// Mesa surfaceless platform. One Renderer per thread; the GL context is made current on the
// constructing thread and every call must come from that thread.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "client/sim/scene.h"

namespace stwam::sim {

enum class GlBackend { kOsmesa, kEgl };
// "osmesa" / "egl"; throws std::invalid_argument for another name.
GlBackend ParseGlBackend(const std::string& name);

class Renderer {
 public:
  // Creates the GL context and MuJoCo's render context for `model` (its offscreen buffer size
  // bounds every Render). Throws std::runtime_error when the backend is unavailable.
  Renderer(const mjModel* model, GlBackend backend);
  ~Renderer();
  Renderer(const Renderer&) = delete;
  Renderer& operator=(const Renderer&) = delete;

  // Renders camera `camera_id` of the current state at width x height into `rgb` (resized to
  // width*height*3): RGB, top row first, upright. Throws std::invalid_argument when the size
  // exceeds the offscreen buffer.
  void Render(const mjModel* model, mjData* data, int camera_id, int width, int height, std::vector<uint8_t>* rgb);

  double seconds() const { return seconds_; }  // Wall time spent in Render so far.

 private:
  struct Gl;
  std::unique_ptr<Gl> gl_;
  mjvScene scene_;
  mjvOption option_;
  mjrContext context_;
  std::vector<uint8_t> flip_;
  double seconds_ = 0;
};

}  // namespace stwam::sim
