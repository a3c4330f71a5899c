#include "model/normalizer.h"

#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

#include "test_util.h"

namespace stwam {
namespace {

// Hand-made statistics: action dim 1 spans [0, 4]; state dim 1 is constant (max == min,
// std == 0).
constexpr const char* kStats = R"({
  "state": {"default": {
    "global_min": [0, 5, -2], "global_max": [10, 5, 2],
    "global_q01": [1, 5, -1], "global_q99": [9, 5, 1],
    "global_mean": [5, 5, 0], "global_std": [2, 0, 1]}},
  "action": {"default": {
    "global_min": [-1, 0], "global_max": [1, 4],
    "global_q01": [-0.5, 1], "global_q99": [0.5, 3],
    "global_mean": [0, 2], "global_std": [0.5, 1]}},
  "num_episodes": 3, "num_transition": 120
})";

ActionStateNormalizer Make(const std::string& mode, const std::string& text = kStats) {
  return ActionStateNormalizer::FromJsonText(text, mode, 2, 3);
}

std::string WriteTemp(const std::string& text) {
  auto dir = testing::MakeTempDir("norm");
  auto path = dir + "/dataset_stats.json";
  std::ofstream(path) << text;
  return path;
}

// Message of the std::invalid_argument thrown by `f`, or "" if none.
template <typename F>
std::string ErrorOf(F f) {
  try {
    f();
  } catch (const std::invalid_argument& e) {
    return e.what();
  }
  return "";
}

TEST(Normalizer, MinMaxHandValues) {
  auto n = Make("min_max");
  EXPECT_EQ(n.mode(), NormalizationMode::kMinMax);
  // action: (x - min) / (max - min) * 2 - 1.
  EXPECT_TRUE(testing::AllClose(n.NormalizeAction(torch::tensor({0.0f, 3.0f})), torch::tensor({0.0f, 0.5f}), 1e-7, 0));
  // state dim 1 is constant: scale 1, shifted so that min maps to 0 (official range_tol rule).
  EXPECT_TRUE(testing::AllClose(n.NormalizeState(torch::tensor({2.5f, 7.0f, 1.0f})), torch::tensor({-0.5f, 2.0f, 0.5f}),
                                1e-7, 0));
  EXPECT_TRUE(
      testing::AllClose(n.UnnormalizeAction(torch::tensor({1.0f, -1.0f})), torch::tensor({1.0f, 0.0f}), 1e-7, 0));
}

TEST(Normalizer, ZScoreHandValues) {
  auto n = Make("z_score");
  EXPECT_TRUE(testing::AllClose(n.NormalizeAction(torch::tensor({1.0f, 2.5f})), torch::tensor({2.0f, 0.5f}), 1e-6, 0));
  EXPECT_TRUE(testing::AllClose(n.NormalizeState(torch::tensor({9.0f, 5.0f, -0.5f})),
                                torch::tensor({2.0f, 0.0f, -0.5f}), 1e-6, 0));
  EXPECT_TRUE(
      testing::AllClose(n.UnnormalizeAction(torch::tensor({-2.0f, 1.0f})), torch::tensor({-1.0f, 3.0f}), 1e-6, 0));
}

TEST(Normalizer, QuantileModeUsesQ01Q99) {
  auto n = Make("q01/q99");
  EXPECT_EQ(n.mode(), NormalizationMode::kQuantile);
  EXPECT_TRUE(testing::AllClose(n.NormalizeAction(torch::tensor({0.5f, 2.0f})), torch::tensor({1.0f, 0.0f}), 1e-7, 0));
}

TEST(Normalizer, ConstantDimensionsStayFinite) {
  for (const char* mode : {"min_max", "z_score"}) {
    auto n = Make(mode);
    auto s = n.NormalizeState(torch::tensor({{5.0f, 5.0f, 0.0f}, {4.0f, 5.1f, 3.0f}}));
    EXPECT_TRUE(torch::isfinite(s).all().item<bool>()) << mode << " " << s;
    EXPECT_LE(s.abs().max().item<float>(), 5.0f) << mode;
  }
  // z-score with std 0: scale 1/(0 + 1e-8); the mean maps to 0, anything else saturates.
  auto z = Make("z_score").NormalizeState(torch::tensor({5.0f, 5.0f, 0.0f}));
  EXPECT_EQ(z[1].item<float>(), 0.0f);
}

TEST(Normalizer, ClampsNormalizedValuesOnly) {
  auto n = Make("min_max");
  auto s = n.NormalizeState(torch::tensor({100.0f, 105.0f, -100.0f}));
  EXPECT_TRUE(torch::equal(s, torch::tensor({5.0f, 5.0f, -5.0f})));
  auto a = n.NormalizeAction(torch::tensor({-7.0f, 40.0f}));
  EXPECT_TRUE(torch::equal(a, torch::tensor({-5.0f, 5.0f})));
  // Unnormalising is not clamped: 9 in normalised space is far outside [min, max].
  EXPECT_TRUE(
      testing::AllClose(n.UnnormalizeAction(torch::tensor({9.0f, 9.0f})), torch::tensor({9.0f, 20.0f}), 1e-6, 0));
}

TEST(Normalizer, RoundTripsBothModes) {
  torch::manual_seed(0);
  for (const char* mode : {"min_max", "z_score"}) {
    auto n = Make(mode);
    auto raw = torch::rand({4, 32, 2}) * torch::tensor({2.0f, 4.0f}) + torch::tensor({-1.0f, 0.0f});
    EXPECT_TRUE(testing::AllClose(n.UnnormalizeAction(n.NormalizeAction(raw)), raw, 1e-6, 1e-6)) << mode;
    auto norm = torch::rand({4, 32, 2}) * 2 - 1;
    EXPECT_TRUE(testing::AllClose(n.NormalizeAction(n.UnnormalizeAction(norm)), norm, 1e-6, 1e-6)) << mode;
  }
}

TEST(Normalizer, DtypesAndShapes) {
  auto n = Make("min_max");
  auto bf = n.UnnormalizeAction(torch::zeros({1, 16, 2}, torch::kBFloat16));
  EXPECT_EQ(bf.scalar_type(), torch::kFloat32);
  EXPECT_EQ(bf.sizes(), torch::IntArrayRef({1, 16, 2}));
  auto f64 = n.NormalizeState(torch::zeros({3}, torch::kFloat64));
  EXPECT_EQ(f64.scalar_type(), torch::kFloat64);
  auto moved = n.To(torch::kCPU);
  EXPECT_TRUE(torch::equal(moved.NormalizeAction(torch::ones({2})), n.NormalizeAction(torch::ones({2}))));
  EXPECT_NE(ErrorOf([&] { n.NormalizeState(torch::zeros({2})); }).find("state_dim = 3"), std::string::npos);
  EXPECT_NE(ErrorOf([&] { n.UnnormalizeAction(torch::zeros({3, 7})); }).find("action_dim = 2"), std::string::npos);
}

TEST(Normalizer, IdentityIsIdentity) {
  for (const char* mode : {"min_max", "z_score", "q01_q99"}) {
    auto n = ActionStateNormalizer::Identity(7, 8, mode);
    auto a = torch::randn({32, 7});
    EXPECT_TRUE(torch::equal(n.UnnormalizeAction(a), a)) << mode;
    auto s = torch::randn({8}).clamp(-4, 4);
    EXPECT_TRUE(torch::equal(n.NormalizeState(s), s)) << mode;
  }
}

TEST(Normalizer, FileErrorsNameTheProblem) {
  auto path = WriteTemp(kStats);
  EXPECT_EQ(ActionStateNormalizer::FromJsonFile(path, "min_max", 2, 3).action_dim(), 2);
  auto e = ErrorOf([&] { ActionStateNormalizer::FromJsonFile(path, "min_max", 7, 3); });
  EXPECT_NE(e.find("action.default.global_min has 2 values, expected action_dim 7"), std::string::npos) << e;
  EXPECT_NE(e.find(path), std::string::npos) << e;
  e = ErrorOf([&] { ActionStateNormalizer::FromJsonFile(path, "min_max", 2, 3, "arm"); });
  EXPECT_NE(e.find("missing key 'action.arm'"), std::string::npos) << e;
  e = ErrorOf([&] { ActionStateNormalizer::FromJsonFile(path + ".nope", "min_max", 2, 3); });
  EXPECT_NE(e.find("cannot open"), std::string::npos) << e;
  std::filesystem::remove_all(std::filesystem::path(path).parent_path());
}

TEST(Normalizer, MalformedJson) {
  EXPECT_NE(ErrorOf([] { Make("min_max", "{\"action\": "); }).find("not valid JSON"), std::string::npos);
  EXPECT_NE(ErrorOf([] { Make("min_max", "[1, 2]"); }).find("top level"), std::string::npos);
  EXPECT_NE(ErrorOf([] { Make("min_max", "{\"state\": {}}"); }).find("missing key 'action'"), std::string::npos);

  auto j = nlohmann::json::parse(kStats);
  j["state"]["default"].erase("global_max");
  auto text = j.dump();
  auto e = ErrorOf([&] { Make("min_max", text); });
  EXPECT_NE(e.find("missing key 'state.default.global_max'"), std::string::npos) << e;
  EXPECT_EQ(Make("z_score", text).state_dim(), 3);  // z-score does not need max.

  j = nlohmann::json::parse(kStats);
  j["action"]["default"]["global_std"] = {1.0, "x"};
  e = ErrorOf([&] { Make("min_max", j.dump()); });
  EXPECT_NE(e.find("action.default.global_std must be a list of numbers"), std::string::npos) << e;

  j = nlohmann::json::parse(kStats);
  j["action"]["default"]["global_mean"] = 3;
  e = ErrorOf([&] { Make("z_score", j.dump()); });
  EXPECT_NE(e.find("global_mean must be a list"), std::string::npos) << e;

  EXPECT_NE(ErrorOf([] { Make("minmax"); }).find("unknown normalization mode 'minmax'"), std::string::npos);
}

TEST(Normalizer, JsonRoundTripKeepsOfficialLayout) {
  auto n = Make("min_max");
  auto text = n.ToJson();
  auto j = nlohmann::ordered_json::parse(text);
  std::vector<std::string> top;
  for (auto it = j.begin(); it != j.end(); ++it) top.push_back(it.key());
  EXPECT_EQ(top, (std::vector<std::string>{"state", "action", "num_episodes", "num_transition"}));
  std::vector<std::string> keys;
  for (auto it = j["action"]["default"].begin(); it != j["action"]["default"].end(); ++it) keys.push_back(it.key());
  EXPECT_EQ(keys, (std::vector<std::string>{"global_min", "global_max", "global_q01", "global_q99", "global_mean",
                                            "global_std"}));
  EXPECT_EQ(j["action"]["default"]["global_max"][1].get<double>(), 4.0);
  auto back = ActionStateNormalizer::FromJsonText(text, "z_score", 2, 3);
  for (torch::Tensor FieldStats::*f :
       {&FieldStats::min, &FieldStats::max, &FieldStats::q01, &FieldStats::q99, &FieldStats::mean, &FieldStats::std}) {
    EXPECT_TRUE(torch::equal(back.stats().action.*f, n.stats().action.*f));
    EXPECT_TRUE(torch::equal(back.stats().state.*f, n.stats().state.*f));
  }
  EXPECT_EQ(back.stats().num_episodes, 3);
  EXPECT_EQ(back.stats().num_transitions, 120);
}

TEST(Normalizer, ComputeStatsSingleEpisodeByHand) {
  auto actions = torch::tensor({0.0f, 1.0f, 2.0f, 3.0f}).unsqueeze(1);
  auto states = torch::tensor({{1.0f, 7.0f}, {3.0f, 7.0f}, {5.0f, 7.0f}, {7.0f, 7.0f}});
  auto s = ActionStateNormalizer::ComputeStats(actions, states);
  EXPECT_NEAR(s.action.min.item<float>(), 0.0f, 0);
  EXPECT_NEAR(s.action.max.item<float>(), 3.0f, 0);
  EXPECT_NEAR(s.action.mean.item<float>(), 1.5f, 1e-7);
  EXPECT_NEAR(s.action.std.item<float>(), std::sqrt(5.0 / 3.0), 1e-6);  // unbiased variance
  EXPECT_NEAR(s.action.q01.item<float>(), 0.03f, 1e-6);                 // linear: 0.01 * (4 - 1)
  EXPECT_NEAR(s.action.q99.item<float>(), 2.97f, 1e-6);
  EXPECT_TRUE(testing::AllClose(s.state.mean, torch::tensor({4.0f, 7.0f}), 1e-7, 0));
  EXPECT_TRUE(
      testing::AllClose(s.state.std, torch::tensor({static_cast<float>(std::sqrt(20.0 / 3.0)), 0.0f}), 1e-6, 0));
  EXPECT_EQ(s.num_episodes, 1);
  EXPECT_EQ(s.num_transitions, 4);
  // The constant state dimension normalises without dividing by zero.
  auto n = ActionStateNormalizer::FromStats(s, "z_score");
  EXPECT_TRUE(torch::isfinite(n.NormalizeState(states)).all().item<bool>());
}

TEST(Normalizer, ComputeStatsEpisodesWindowsAndEqualWeighting) {
  auto ep1 = torch::tensor({0.0f, 1.0f, 2.0f, 3.0f}).unsqueeze(1);
  auto ep2 = torch::tensor({10.0f, 20.0f}).unsqueeze(1);
  // Horizon 2 on episode 1 alone: windows [0,1] [1,2] [2,3] [3,3].
  auto w = ActionStateNormalizer::ComputeStats({ep1}, {ep1}, 2);
  EXPECT_TRUE(testing::AllClose(w.action.stepwise.at("mean"), torch::tensor({{1.5f}, {2.25f}}), 1e-6, 0));
  EXPECT_NEAR(w.action.mean.item<float>(), 1.875f, 1e-6);
  const double var0 = 5.0 / 3.0, var1 = 2.75 / 3.0;
  EXPECT_NEAR(w.action.std.item<float>(), std::sqrt((var0 + 0.375 * 0.375 + var1 + 0.375 * 0.375) / 2), 1e-6);
  EXPECT_NEAR(w.action.q01.item<float>(), 0.03f, 1e-6);  // min over steps of per-step quantiles
  EXPECT_NEAR(w.action.q99.item<float>(), 3.0f, 1e-6);   // step 1: 1, 2, 3, 3 -> 3
  EXPECT_EQ(w.state.stepwise.at("mean").sizes(), torch::IntArrayRef({1, 1}));
  // Two episodes weigh equally in the mean, whatever their lengths.
  auto two = ActionStateNormalizer::ComputeStats({ep1, ep2}, {ep1, ep2}, 1);
  EXPECT_NEAR(two.action.mean.item<float>(), 8.25f, 1e-5);
  EXPECT_NEAR(two.action.std.item<float>(), std::sqrt((var0 + 6.75 * 6.75 + 50.0 + 6.75 * 6.75) / 2), 1e-5);
  EXPECT_EQ(two.action.min.item<float>(), 0.0f);
  EXPECT_EQ(two.action.max.item<float>(), 20.0f);
  EXPECT_EQ(two.num_transitions, 6);
  // Written and read back through the official layout, stepwise entries included.
  auto n = ActionStateNormalizer::FromStats(two, "min_max");
  auto j = nlohmann::json::parse(n.ToJson());
  EXPECT_TRUE(j["action"]["default"].contains("stepwise_q01"));
  auto back = ActionStateNormalizer::FromJsonText(n.ToJson(), "min_max", 1, 1);
  EXPECT_TRUE(torch::equal(back.stats().action.std, two.action.std));
  EXPECT_TRUE(torch::equal(back.stats().action.stepwise.at("q99"), two.action.stepwise.at("q99")));
}

TEST(Normalizer, ComputeStatsRejectsBadInput) {
  auto a = torch::zeros({4, 2});
  EXPECT_THROW(ActionStateNormalizer::ComputeStats({}, {}, 1), std::invalid_argument);
  EXPECT_THROW(ActionStateNormalizer::ComputeStats({a}, {a, a}, 1), std::invalid_argument);
  EXPECT_THROW(ActionStateNormalizer::ComputeStats({a, torch::zeros({4, 3})}, {a, a}, 1), std::invalid_argument);
  EXPECT_THROW(ActionStateNormalizer::ComputeStats(torch::zeros({1, 2}), torch::zeros({1, 2})), std::invalid_argument);
  EXPECT_THROW(ActionStateNormalizer::ComputeStats({a}, {a}, 0), std::invalid_argument);
}

}  // namespace
}  // namespace stwam
