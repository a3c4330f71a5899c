#include "model/training/episode_dataset.h"

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>

namespace stwam {

namespace {

namespace fs = std::filesystem;

nlohmann::json ReadJson(const fs::path& path) {
  std::ifstream in(path);
  if (!in) throw std::runtime_error("cannot open " + path.string());
  try {
    return nlohmann::json::parse(in);
  } catch (const std::exception& e) {
    throw std::runtime_error(path.string() + ": invalid JSON: " + e.what());
  }
}

template <typename T>
T Field(const nlohmann::json& j, const char* key, const fs::path& file) {
  if (!j.contains(key)) throw std::runtime_error(file.string() + ": missing field '" + key + "'");
  try {
    return j.at(key).get<T>();
  } catch (const std::exception& e) {
    throw std::runtime_error(file.string() + ": field '" + key + "' has the wrong type");
  }
}

// Reads a raw little-endian array file holding exactly `shape` elements of `dtype`.
torch::Tensor ReadRaw(const fs::path& path, std::vector<int64_t> shape, torch::ScalarType dtype) {
  std::ifstream in(path, std::ios::binary | std::ios::ate);
  if (!in) throw std::runtime_error("cannot open " + path.string());
  int64_t numel = 1;
  for (auto d : shape) numel *= d;
  const int64_t expected = numel * static_cast<int64_t>(c10::elementSize(dtype));
  const int64_t size = static_cast<int64_t>(in.tellg());
  if (size != expected) {
    throw std::runtime_error(path.string() + ": " + std::to_string(size) + " bytes, expected " +
                             std::to_string(expected) + " for shape " + c10::str(c10::IntArrayRef(shape)));
  }
  auto t = torch::empty(shape, torch::TensorOptions().dtype(dtype));
  in.seekg(0);
  in.read(static_cast<char*>(t.data_ptr()), expected);
  if (!in) throw std::runtime_error("short read from " + path.string());
  return t;
}

}  // namespace

EpisodeDataset EpisodeDataset::Load(const std::string& dir, const EpisodeDatasetOptions& options) {
  const fs::path root(dir);
  const auto meta_path = root / "dataset.json";
  const auto meta = ReadJson(meta_path);
  if (Field<std::string>(meta, "format", meta_path) != "stwam-episodes-v1") {
    throw std::runtime_error(meta_path.string() + ": format is not stwam-episodes-v1");
  }
  EpisodeDataset ds;
  ds.state_dim_ = Field<int>(meta, "state_dim", meta_path);
  ds.action_dim_ = Field<int>(meta, "action_dim", meta_path);
  ds.control_hz_ = Field<double>(meta, "control_hz", meta_path);
  for (const auto& cam : Field<nlohmann::json>(meta, "cameras", meta_path)) {
    ds.cameras_.push_back({Field<std::string>(cam, "name", meta_path), Field<int>(cam, "height", meta_path),
                           Field<int>(cam, "width", meta_path)});
  }
  if (ds.state_dim_ <= 0 || ds.action_dim_ <= 0 || ds.cameras_.empty()) {
    throw std::runtime_error(meta_path.string() + ": state_dim/action_dim must be positive and cameras non-empty");
  }
  std::vector<fs::path> dirs;
  for (const auto& entry : fs::directory_iterator(root)) {
    if (entry.is_directory() && entry.path().filename().string().rfind("episode_", 0) == 0)
      dirs.push_back(entry.path());
  }
  std::sort(dirs.begin(), dirs.end());
  for (const auto& ep_dir : dirs) {
    const auto ep_meta_path = ep_dir / "meta.json";
    if (!fs::exists(ep_meta_path)) {
      std::cerr << "warning: skipping " << ep_dir.string() << " (no meta.json: interrupted recording?)\n";
      continue;
    }
    const auto ep_meta = ReadJson(ep_meta_path);
    RecordedEpisode ep;
    ep.dir = ep_dir.string();
    ep.task = Field<std::string>(ep_meta, "task", ep_meta_path);
    ep.instruction = Field<std::string>(ep_meta, "instruction", ep_meta_path);
    ep.success = Field<bool>(ep_meta, "success", ep_meta_path);
    ep.seed = ep_meta.value("seed", int64_t{0});
    ep.shift = ep_meta.value("shift", std::string("none"));
    const int64_t steps = Field<int64_t>(ep_meta, "num_steps", ep_meta_path);
    if (options.successful_only && !ep.success) {
      ++ds.skipped_;
      continue;
    }
    if (steps < 1) throw std::runtime_error(ep_meta_path.string() + ": num_steps must be >= 1");
    ep.states = ReadRaw(ep_dir / "states.f32", {steps, ds.state_dim_}, torch::kFloat32);
    ep.actions = ReadRaw(ep_dir / "actions.f32", {steps, ds.action_dim_}, torch::kFloat32);
    for (const auto& cam : ds.cameras_) {
      ep.frames[cam.name] = ReadRaw(ep_dir / (cam.name + ".rgb"), {steps, cam.height, cam.width, 3}, torch::kUInt8);
    }
    if (!torch::isfinite(ep.states).all().item<bool>() || !torch::isfinite(ep.actions).all().item<bool>()) {
      throw std::runtime_error(ep.dir + ": states or actions contain NaN/inf");
    }
    ds.episodes_.push_back(std::move(ep));
    if (options.max_episodes > 0 && static_cast<int>(ds.episodes_.size()) >= options.max_episodes) break;
  }
  if (ds.episodes_.empty()) throw std::runtime_error(dir + ": no usable episodes");
  return ds;
}

int64_t EpisodeDataset::total_steps() const {
  int64_t n = 0;
  for (const auto& ep : episodes_) n += ep.steps();
  return n;
}

torch::Tensor ComposeModelImages(const ModelConfig& config, const RecordedEpisode& episode,
                                 const std::vector<int64_t>& steps) {
  const int64_t n = static_cast<int64_t>(steps.size());
  auto out = torch::full({n, 3, config.image_height, config.image_width}, -1.0f);
  auto index = torch::tensor(steps, torch::kLong);
  for (const auto& cam : config.cameras) {
    auto found = episode.frames.find(cam.name);
    if (found == episode.frames.end()) {
      throw std::invalid_argument(episode.dir + ": no frames for camera '" + cam.name + "' the model needs");
    }
    auto img = found->second.index_select(0, index).permute({0, 3, 1, 2}).to(torch::kFloat32);  // [N, 3, h, w]
    if (img.size(2) != cam.height || img.size(3) != cam.width) {
      img = torch::nn::functional::interpolate(img, torch::nn::functional::InterpolateFuncOptions()
                                                        .size(std::vector<int64_t>{cam.height, cam.width})
                                                        .mode(torch::kArea));
    }
    img = img.div(127.5).sub(1.0);
    if (cam.rotate_180) img = img.flip({2, 3});
    out.slice(2, cam.y, cam.y + cam.height).slice(3, cam.x, cam.x + cam.width).copy_(img);
  }
  return out;
}

}  // namespace stwam
