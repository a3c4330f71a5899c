#include "model/normalizer.h"

#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>
#include <utility>

namespace stwam {
namespace {

using Json = nlohmann::ordered_json;

// Official constants (SingleFieldLinearNormalizer): std regulariser, the range below which a
// min/max dimension is treated as constant, and the clamp applied after normalising.
constexpr double kStdReg = 1e-8;
constexpr double kRangeTol = 1e-4;
constexpr double kClamp = 5.0;

// Official names of the six global statistics, in file order, with their FieldStats members.
struct StatName {
  const char* name;
  torch::Tensor FieldStats::*member;
};
constexpr StatName kStats[] = {{"min", &FieldStats::min}, {"max", &FieldStats::max},   {"q01", &FieldStats::q01},
                               {"q99", &FieldStats::q99}, {"mean", &FieldStats::mean}, {"std", &FieldStats::std}};

std::pair<const char*, const char*> RequiredStats(NormalizationMode mode) {
  switch (mode) {
    case NormalizationMode::kMinMax:
      return {"min", "max"};
    case NormalizationMode::kZScore:
      return {"mean", "std"};
    case NormalizationMode::kQuantile:
      return {"q01", "q99"};
  }
  throw std::invalid_argument("normalizer: unknown mode");
}

bool Needed(NormalizationMode mode, const std::string& name) {
  auto [a, b] = RequiredStats(mode);
  return name == a || name == b;
}

torch::Tensor& Member(FieldStats& stats, const std::string& name) {
  for (const auto& s : kStats)
    if (name == s.name) return stats.*(s.member);
  throw std::invalid_argument("normalizer: unknown statistic " + name);
}
const torch::Tensor& Member(const FieldStats& stats, const std::string& name) {
  return Member(const_cast<FieldStats&>(stats), name);
}

// A JSON array of numbers (nested to `rank` levels, rectangular) as a float32 tensor. The
// official loader goes through float64 numpy arrays and then casts to float32; so does this.
torch::Tensor NumericArray(const Json& value, int rank, const std::string& where) {
  std::vector<double> data;
  std::vector<int64_t> shape;
  if (rank == 1) {
    if (!value.is_array()) throw std::invalid_argument(where + " must be a list of numbers");
    for (const auto& v : value) {
      if (!v.is_number()) throw std::invalid_argument(where + " must be a list of numbers");
      data.push_back(v.get<double>());
    }
    shape = {static_cast<int64_t>(data.size())};
  } else {
    if (!value.is_array()) throw std::invalid_argument(where + " must be a list of lists of numbers");
    int64_t width = -1;
    for (const auto& row : value) {
      auto r = NumericArray(row, 1, where);
      if (width >= 0 && r.size(0) != width) throw std::invalid_argument(where + " has rows of different lengths");
      width = r.size(0);
      auto acc = r.to(torch::kFloat64);
      data.insert(data.end(), acc.data_ptr<double>(), acc.data_ptr<double>() + width);
    }
    shape = {static_cast<int64_t>(value.size()), width < 0 ? 0 : width};
  }
  return torch::tensor(data, torch::kFloat64).reshape(shape).to(torch::kFloat32);
}

FieldStats ParseField(const Json& root, const std::string& field, const std::string& key, NormalizationMode mode,
                      int dim, const std::string& what) {
  const std::string base = what + ": " + field;
  if (!root.contains(field)) throw std::invalid_argument(what + ": missing key '" + field + "'");
  const Json& f = root.at(field);
  if (!f.is_object()) throw std::invalid_argument(base + " must be an object");
  if (!f.contains(key)) throw std::invalid_argument(what + ": missing key '" + field + "." + key + "'");
  const Json& entries = f.at(key);
  if (!entries.is_object()) throw std::invalid_argument(base + "." + key + " must be an object");
  FieldStats stats;
  for (const auto& s : kStats) {
    const std::string name = std::string("global_") + s.name;
    const std::string where = base + "." + key + "." + name;
    if (!entries.contains(name)) {
      if (Needed(mode, s.name)) {
        throw std::invalid_argument(what + ": missing key '" + field + "." + key + "." + name + "' (needed by mode " +
                                    NormalizationModeName(mode) + ")");
      }
      continue;
    }
    auto t = NumericArray(entries.at(name), 1, where);
    if (t.size(0) != dim) {
      throw std::invalid_argument(where + " has " + std::to_string(t.size(0)) + " values, expected " + field + "_dim " +
                                  std::to_string(dim));
    }
    stats.*(s.member) = t;
  }
  for (const auto& s : kStats) {
    const std::string name = std::string("stepwise_") + s.name;
    if (!entries.contains(name)) continue;
    auto t = NumericArray(entries.at(name), 2, base + "." + key + "." + name);
    if (t.size(1) != dim) {
      throw std::invalid_argument(base + "." + key + "." + name + " rows have " + std::to_string(t.size(1)) +
                                  " values, expected " + field + "_dim " + std::to_string(dim));
    }
    stats.stepwise[s.name] = t;
  }
  return stats;
}

Json TensorToJson(const torch::Tensor& t) {
  auto c = t.detach().to(torch::kCPU, torch::kFloat64).contiguous();
  if (c.dim() == 1) {
    const double* p = c.data_ptr<double>();
    return Json(std::vector<double>(p, p + c.numel()));
  }
  Json rows = Json::array();
  for (int64_t i = 0; i < c.size(0); ++i) rows.push_back(TensorToJson(c[i]));
  return rows;
}

Json FieldToJson(const FieldStats& stats) {
  // Official order: stepwise/global min, max, then q01, q99, then mean, std.
  Json out = Json::object();
  for (size_t pair = 0; pair < 3; ++pair) {
    for (const char* prefix : {"stepwise_", "global_"}) {
      for (size_t j = 2 * pair; j < 2 * pair + 2; ++j) {
        const std::string name = kStats[j].name;
        const torch::Tensor* t = nullptr;
        if (std::string(prefix) == "global_") {
          t = &(stats.*(kStats[j].member));
        } else if (auto it = stats.stepwise.find(name); it != stats.stepwise.end()) {
          t = &it->second;
        }
        if (t && t->defined()) out[prefix + name] = TensorToJson(*t);
      }
    }
  }
  return out;
}

int CheckedDim(const FieldStats& stats, NormalizationMode mode, const std::string& field) {
  auto [a, b] = RequiredStats(mode);
  int64_t dim = -1;
  for (const auto& s : kStats) {
    const torch::Tensor& t = stats.*(s.member);
    if (!t.defined()) {
      if (Needed(mode, s.name)) {
        throw std::invalid_argument("normalizer: " + field + " statistic '" + s.name + "' is missing (needed by mode " +
                                    NormalizationModeName(mode) + ", which uses " + a + "/" + b + ")");
      }
      continue;
    }
    if (t.dim() != 1) {
      throw std::invalid_argument("normalizer: " + field + " statistic '" + s.name + "' must be 1-D, got " +
                                  std::to_string(t.dim()) + " dims");
    }
    if (dim >= 0 && t.size(0) != dim) {
      throw std::invalid_argument("normalizer: " + field + " statistic '" + s.name + "' has " +
                                  std::to_string(t.size(0)) + " values, other statistics have " + std::to_string(dim));
    }
    dim = t.size(0);
  }
  return static_cast<int>(dim);
}

FieldStats NormalizeStatsStorage(FieldStats stats) {
  for (const auto& s : kStats) {
    auto& t = stats.*(s.member);
    if (t.defined()) t = t.detach().to(torch::kCPU, torch::kFloat32).contiguous();
  }
  for (auto& [name, t] : stats.stepwise) t = t.detach().to(torch::kCPU, torch::kFloat32).contiguous();
  return stats;
}

torch::Tensor ComputeDtype(const torch::Tensor& x) {
  return x.scalar_type() == torch::kFloat64 ? x : x.to(torch::kFloat32);
}

void CheckLastDim(const torch::Tensor& x, int dim, const char* field) {
  if (!x.defined() || x.dim() < 1 || x.size(-1) != dim) {
    std::ostringstream msg;
    msg << "normalizer: " << field << " tensor must have last dimension " << field << "_dim = " << dim
        << ", got shape ";
    if (x.defined()) {
      msg << x.sizes();
    } else {
      msg << "(undefined)";
    }
    throw std::invalid_argument(msg.str());
  }
}

// Per-episode statistics of `x` [N, steps, dim] reduced over rows.
struct EpisodeStats {
  std::vector<torch::Tensor> min, max, mean, var, q01, q99;
  void Add(const torch::Tensor& x) {
    min.push_back(x.amin(0));
    max.push_back(x.amax(0));
    mean.push_back(x.mean(0));
    var.push_back(x.var(0));
    q01.push_back(torch::quantile(x, 0.01, 0, false, "linear"));
    q99.push_back(torch::quantile(x, 0.99, 0, false, "linear"));
  }
  FieldStats Reduce() const {
    FieldStats out;
    out.stepwise["min"] = torch::stack(min).amin(0);
    out.stepwise["max"] = torch::stack(max).amax(0);
    out.stepwise["q01"] = torch::stack(q01).amin(0);
    out.stepwise["q99"] = torch::stack(q99).amax(0);
    out.min = out.stepwise["min"].amin(0);
    out.max = out.stepwise["max"].amax(0);
    out.q01 = out.stepwise["q01"].amin(0);
    out.q99 = out.stepwise["q99"].amax(0);
    // Pooled variance assuming every episode contributes equally, as the official code does.
    auto means = torch::stack(mean);
    auto vars = torch::stack(var);
    out.stepwise["mean"] = means.mean(0);
    out.stepwise["std"] = (vars + (means - out.stepwise["mean"]).pow(2)).mean(0).sqrt();
    out.mean = means.mean(std::vector<int64_t>{0, 1});
    out.std = (vars + (means - out.mean).pow(2)).mean(std::vector<int64_t>{0, 1}).sqrt();
    return out;
  }
};

}  // namespace

NormalizationMode ParseNormalizationMode(const std::string& name) {
  if (name == "min_max" || name == "min/max") return NormalizationMode::kMinMax;
  if (name == "z_score" || name == "z-score") return NormalizationMode::kZScore;
  if (name == "q01_q99" || name == "q01/q99") return NormalizationMode::kQuantile;
  throw std::invalid_argument("normalizer: unknown normalization mode '" + name +
                              "' (known: min_max, z_score, q01_q99; official spellings min/max, z-score, q01/q99)");
}

std::string NormalizationModeName(NormalizationMode mode) {
  switch (mode) {
    case NormalizationMode::kMinMax:
      return "min_max";
    case NormalizationMode::kZScore:
      return "z_score";
    case NormalizationMode::kQuantile:
      return "q01_q99";
  }
  return "unknown";
}

ActionStateNormalizer::ActionStateNormalizer(DatasetStats stats, NormalizationMode mode)
    : stats_(std::move(stats)), mode_(mode) {
  stats_.action = NormalizeStatsStorage(std::move(stats_.action));
  stats_.state = NormalizeStatsStorage(std::move(stats_.state));
  action_dim_ = CheckedDim(stats_.action, mode_, "action");
  state_dim_ = CheckedDim(stats_.state, mode_, "state");
  action_ = MakeAffine(stats_.action, mode_);
  state_ = MakeAffine(stats_.state, mode_);
}

ActionStateNormalizer::Affine ActionStateNormalizer::MakeAffine(const FieldStats& stats, NormalizationMode mode) {
  Affine a;
  if (mode == NormalizationMode::kZScore) {
    // Python's `1.0 / t` is t.reciprocal() * 1.0 and `-m / t` a tensor division: same here.
    auto denom = stats.std + kStdReg;
    a.scale = denom.reciprocal();
    a.offset = stats.mean.neg() / denom;
    return a;
  }
  auto [lo_name, hi_name] = RequiredStats(mode);
  const auto& lo = Member(stats, lo_name);
  const auto& hi = Member(stats, hi_name);
  auto range = hi - lo;
  // Near-constant dimensions (range < 1e-4, also an inverted range) get scale 1 and are only
  // shifted so that `lo` maps to 0, instead of dividing by a tiny range.
  auto ignore = range < kRangeTol;
  range = torch::where(ignore, torch::full_like(range, 2.0), range);
  a.scale = range.reciprocal() * 2.0;
  a.offset = -1.0 - a.scale * lo;
  a.offset = torch::where(ignore, 0.0 - lo, a.offset);
  return a;
}

torch::Tensor ActionStateNormalizer::Forward(const Affine& affine, const torch::Tensor& x, int dim, const char* field) {
  CheckLastDim(x, dim, field);
  auto xc = ComputeDtype(x);
  auto y = xc * affine.scale.to(xc.device()) + affine.offset.to(xc.device());
  return y.clamp(-kClamp, kClamp);
}

torch::Tensor ActionStateNormalizer::NormalizeState(const torch::Tensor& raw) const {
  return Forward(state_, raw, state_dim_, "state");
}

torch::Tensor ActionStateNormalizer::NormalizeAction(const torch::Tensor& raw) const {
  return Forward(action_, raw, action_dim_, "action");
}

torch::Tensor ActionStateNormalizer::UnnormalizeAction(const torch::Tensor& normalized) const {
  CheckLastDim(normalized, action_dim_, "action");
  auto xc = ComputeDtype(normalized);
  return (xc - action_.offset.to(xc.device())) / action_.scale.to(xc.device());
}

ActionStateNormalizer ActionStateNormalizer::To(const torch::Device& device) const {
  ActionStateNormalizer copy = *this;
  for (Affine* a : {&copy.action_, &copy.state_}) {
    a->scale = a->scale.to(device);
    a->offset = a->offset.to(device);
  }
  return copy;
}

ActionStateNormalizer ActionStateNormalizer::FromJsonText(const std::string& text, const std::string& mode,
                                                          int action_dim, int state_dim, const std::string& key,
                                                          const std::string& what) {
  const NormalizationMode m = ParseNormalizationMode(mode);
  if (action_dim <= 0 || state_dim <= 0) {
    throw std::invalid_argument(what + ": action_dim and state_dim must be positive, got " +
                                std::to_string(action_dim) + " and " + std::to_string(state_dim));
  }
  Json root;
  try {
    root = Json::parse(text);
  } catch (const Json::parse_error& e) {
    throw std::invalid_argument(what + ": not valid JSON: " + e.what());
  }
  if (!root.is_object()) throw std::invalid_argument(what + ": top level must be an object");
  DatasetStats stats;
  stats.action = ParseField(root, "action", key, m, action_dim, what);
  stats.state = ParseField(root, "state", key, m, state_dim, what);
  if (root.contains("num_episodes") && root.at("num_episodes").is_number_integer())
    stats.num_episodes = root.at("num_episodes").get<int64_t>();
  if (root.contains("num_transition") && root.at("num_transition").is_number_integer())
    stats.num_transitions = root.at("num_transition").get<int64_t>();
  return ActionStateNormalizer(std::move(stats), m);
}

ActionStateNormalizer ActionStateNormalizer::FromJsonFile(const std::string& path, const std::string& mode,
                                                          int action_dim, int state_dim, const std::string& key) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::invalid_argument("dataset stats: cannot open " + path);
  std::ostringstream text;
  text << in.rdbuf();
  return FromJsonText(text.str(), mode, action_dim, state_dim, key, "dataset stats " + path);
}

ActionStateNormalizer ActionStateNormalizer::FromStats(DatasetStats stats, const std::string& mode) {
  return ActionStateNormalizer(std::move(stats), ParseNormalizationMode(mode));
}

ActionStateNormalizer ActionStateNormalizer::Identity(int action_dim, int state_dim, const std::string& mode) {
  if (action_dim <= 0 || state_dim <= 0) {
    throw std::invalid_argument("normalizer: action_dim and state_dim must be positive, got " +
                                std::to_string(action_dim) + " and " + std::to_string(state_dim));
  }
  auto field = [](int dim) {
    FieldStats f;
    f.min = f.q01 = torch::full({dim}, -1.0f);
    f.max = f.q99 = torch::full({dim}, 1.0f);
    f.mean = torch::zeros({dim});
    f.std = torch::ones({dim});
    return f;
  };
  DatasetStats stats;
  stats.action = field(action_dim);
  stats.state = field(state_dim);
  return ActionStateNormalizer(std::move(stats), ParseNormalizationMode(mode));
}

DatasetStats ActionStateNormalizer::ComputeStats(const std::vector<torch::Tensor>& episode_actions,
                                                 const std::vector<torch::Tensor>& episode_states,
                                                 int64_t action_horizon) {
  if (episode_actions.empty()) throw std::invalid_argument("ComputeStats: no episodes");
  if (episode_actions.size() != episode_states.size()) {
    throw std::invalid_argument("ComputeStats: " + std::to_string(episode_actions.size()) + " action episodes but " +
                                std::to_string(episode_states.size()) + " state episodes");
  }
  if (action_horizon <= 0) {
    throw std::invalid_argument("ComputeStats: action_horizon must be positive, got " + std::to_string(action_horizon));
  }
  EpisodeStats actions, states;
  int64_t action_dim = -1, state_dim = -1, transitions = 0;
  for (size_t e = 0; e < episode_actions.size(); ++e) {
    const auto& a = episode_actions[e];
    const auto& s = episode_states[e];
    const std::string ep = "ComputeStats: episode " + std::to_string(e);
    if (!a.defined() || a.dim() != 2) throw std::invalid_argument(ep + ": actions must be [N, action_dim]");
    if (!s.defined() || s.dim() != 2) throw std::invalid_argument(ep + ": states must be [N, state_dim]");
    if (action_dim >= 0 && (a.size(1) != action_dim || s.size(1) != state_dim)) {
      throw std::invalid_argument(ep + ": width differs from episode 0");
    }
    action_dim = a.size(1);
    state_dim = s.size(1);
    if (a.size(0) < 2 || s.size(0) < 2) throw std::invalid_argument(ep + ": needs at least 2 rows");
    transitions += s.size(0);
    auto af = a.detach().to(torch::kCPU, torch::kFloat32);
    const int64_t n = af.size(0);
    // Windows of `action_horizon` consecutive actions starting at every row, the last row
    // repeated past the end (official sliding_window_with_replication).
    auto idx = (torch::arange(n).unsqueeze(1) + torch::arange(action_horizon).unsqueeze(0)).clamp(0, n - 1);
    actions.Add(af.index({idx}));
    states.Add(s.detach().to(torch::kCPU, torch::kFloat32).unsqueeze(1));
  }
  DatasetStats out;
  out.action = actions.Reduce();
  out.state = states.Reduce();
  out.num_episodes = static_cast<int64_t>(episode_actions.size());
  out.num_transitions = transitions;
  return out;
}

DatasetStats ActionStateNormalizer::ComputeStats(const torch::Tensor& actions, const torch::Tensor& states) {
  return ComputeStats(std::vector<torch::Tensor>{actions}, std::vector<torch::Tensor>{states}, 1);
}

std::string ActionStateNormalizer::ToJson(const std::string& key) const {
  Json root = Json::object();
  root["state"] = Json::object({{key, FieldToJson(stats_.state)}});
  root["action"] = Json::object({{key, FieldToJson(stats_.action)}});
  if (stats_.num_episodes) root["num_episodes"] = *stats_.num_episodes;
  if (stats_.num_transitions) root["num_transition"] = *stats_.num_transitions;
  return root.dump(2);
}

}  // namespace stwam
