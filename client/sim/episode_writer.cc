#include "client/sim/episode_writer.h"

#include <cstdio>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <stdexcept>

namespace stwam::sim {

namespace fs = std::filesystem;

namespace {

static_assert(sizeof(float) == 4, "float32 expected");

bool LittleEndian() {
  const uint16_t x = 1;
  return *reinterpret_cast<const uint8_t*>(&x) == 1;
}

void WriteFloats(std::ofstream& out, const std::vector<float>& v, const std::string& what) {
  if (!LittleEndian()) throw std::runtime_error("EpisodeWriter: big-endian hosts are not supported");
  out.write(reinterpret_cast<const char*>(v.data()), static_cast<std::streamsize>(v.size() * sizeof(float)));
  if (!out) throw std::runtime_error("EpisodeWriter: write failed: " + what);
}

void WriteJsonAtomically(const std::string& path, const nlohmann::json& j) {
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp, std::ios::trunc);
    out << j.dump(2) << "\n";
    if (!out) throw std::runtime_error("EpisodeWriter: cannot write " + tmp);
  }
  fs::rename(tmp, path);
}

}  // namespace

EpisodeWriter::EpisodeWriter(std::string dir, std::vector<CameraLayout> cameras, std::string action_mode, int state_dim,
                             int action_dim, double control_hz)
    : dir_(std::move(dir)),
      cameras_(std::move(cameras)),
      action_mode_(std::move(action_mode)),
      state_dim_(state_dim),
      action_dim_(action_dim),
      control_hz_(control_hz) {
  std::error_code ec;
  fs::create_directories(dir_, ec);
  if (ec) throw std::runtime_error("EpisodeWriter: cannot create '" + dir_ + "': " + ec.message());
  const std::string ds = dir_ + "/dataset.json";
  if (fs::exists(ds)) {
    std::ifstream in(ds);
    nlohmann::json j = nlohmann::json::parse(in, nullptr, /*allow_exceptions=*/false);
    if (!j.is_object() || j.value("format", "") != "stwam-episodes-v1") {
      throw std::runtime_error("EpisodeWriter: '" + ds + "' is not a stwam-episodes-v1 dataset");
    }
    nlohmann::json cams = nlohmann::json::array();
    for (const auto& c : cameras_) cams.push_back({{"name", c.name}, {"height", c.height}, {"width", c.width}});
    if (j.value("action_mode", "") != action_mode_ || j.value("state_dim", 0) != state_dim_ ||
        j.value("action_dim", 0) != action_dim_ || j.value("cameras", nlohmann::json()) != cams) {
      throw std::runtime_error("EpisodeWriter: '" + ds +
                               "' has another layout (action mode, dims or cameras); record into a new directory");
    }
    episodes_ = j.value("episodes", 0);
  }
  WriteDataset();
}

EpisodeWriter::~EpisodeWriter() {
  // An episode left open (the run was interrupted) is not listed in dataset.json.
}

std::string EpisodeWriter::EpisodeDir(int index) const {
  char buf[32];
  std::snprintf(buf, sizeof(buf), "episode_%06d", index);
  return dir_ + "/" + buf;
}

void EpisodeWriter::WriteDataset() const {
  nlohmann::json cams = nlohmann::json::array();
  for (const auto& c : cameras_) cams.push_back({{"name", c.name}, {"height", c.height}, {"width", c.width}});
  // 20, not 20.0, when the rate is integral (as the format's example shows).
  const nlohmann::json hz = control_hz_ == static_cast<double>(static_cast<int64_t>(control_hz_))
                                ? nlohmann::json(static_cast<int64_t>(control_hz_))
                                : nlohmann::json(control_hz_);
  nlohmann::json j = {{"format", "stwam-episodes-v1"}, {"control_hz", hz},          {"action_mode", action_mode_},
                      {"state_dim", state_dim_},       {"action_dim", action_dim_}, {"cameras", cams},
                      {"episodes", episodes_}};
  WriteJsonAtomically(dir_ + "/dataset.json", j);
}

void EpisodeWriter::BeginEpisode(const EpisodeInfo& info) {
  if (open_) throw std::logic_error("EpisodeWriter: BeginEpisode while an episode is open");
  const std::string ep = EpisodeDir(episodes_);
  std::error_code ec;
  fs::create_directories(ep, ec);
  if (ec) throw std::runtime_error("EpisodeWriter: cannot create '" + ep + "': " + ec.message());
  info_ = info;
  steps_ = 0;
  states_ = std::ofstream(ep + "/states.f32", std::ios::binary | std::ios::trunc);
  actions_ = std::ofstream(ep + "/actions.f32", std::ios::binary | std::ios::trunc);
  images_.clear();
  for (const auto& c : cameras_) {
    images_.push_back(std::make_unique<std::ofstream>(ep + "/" + c.name + ".rgb", std::ios::binary | std::ios::trunc));
  }
  if (!states_ || !actions_) throw std::runtime_error("EpisodeWriter: cannot open files in '" + ep + "'");
  open_ = true;
}

void EpisodeWriter::AddStep(const std::vector<float>& state, const std::vector<float>& action,
                            const std::vector<const std::vector<uint8_t>*>& images) {
  if (!open_) throw std::logic_error("EpisodeWriter: AddStep outside an episode");
  if (static_cast<int>(state.size()) != state_dim_ || static_cast<int>(action.size()) != action_dim_) {
    throw std::invalid_argument("EpisodeWriter: state/action sizes " + std::to_string(state.size()) + "/" +
                                std::to_string(action.size()) + " do not match the dataset");
  }
  if (images.size() != cameras_.size()) throw std::invalid_argument("EpisodeWriter: wrong number of images");
  for (size_t i = 0; i < images.size(); ++i) {
    const size_t want = static_cast<size_t>(cameras_[i].width) * cameras_[i].height * 3;
    if (!images[i] || images[i]->size() != want) {
      throw std::invalid_argument("EpisodeWriter: image of camera '" + cameras_[i].name + "' has the wrong size");
    }
  }
  WriteFloats(states_, state, "states.f32");
  WriteFloats(actions_, action, "actions.f32");
  for (size_t i = 0; i < images.size(); ++i) {
    images_[i]->write(reinterpret_cast<const char*>(images[i]->data()),
                      static_cast<std::streamsize>(images[i]->size()));
    if (!*images_[i]) throw std::runtime_error("EpisodeWriter: write failed: " + cameras_[i].name + ".rgb");
  }
  ++steps_;
}

void EpisodeWriter::EndEpisode(bool success) {
  if (!open_) throw std::logic_error("EpisodeWriter: EndEpisode outside an episode");
  states_.close();
  actions_.close();
  for (auto& f : images_) f->close();
  images_.clear();
  nlohmann::json meta = {{"task", info_.task},     {"instruction", info_.instruction},
                         {"seed", info_.seed},     {"success", success},
                         {"num_steps", steps_},    {"shift", info_.shift},
                         {"labels", info_.labels}, {"first_step", info_.first_step}};
  WriteJsonAtomically(EpisodeDir(episodes_) + "/meta.json", meta);
  open_ = false;
  ++episodes_;
  WriteDataset();
}

}  // namespace stwam::sim
