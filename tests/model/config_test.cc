#include "model/config.h"

#include <gtest/gtest.h>

namespace stwam {
namespace {

TEST(ModelConfig, EveryPresetValidatesAndRoundTrips) {
  for (const auto& name : PresetNames()) {
    ModelConfig c = PresetConfig(name);
    EXPECT_NO_THROW(c.Validate()) << name;
    ModelConfig back = ConfigFromJson(ConfigToJson(c));
    EXPECT_EQ(ConfigToJson(back), ConfigToJson(c)) << name;
  }
}

TEST(ModelConfig, PaperSizesAreTheReferenceOnes) {
  ModelConfig libero = PresetConfig("paper-libero");
  EXPECT_EQ(libero.VaeTokens(), 98);
  EXPECT_EQ(libero.DinoTokens(), 392);
  ModelConfig robotwin = PresetConfig("paper-robotwin");
  EXPECT_EQ(robotwin.VaeTokens(), 120);
  EXPECT_EQ(robotwin.action_dim, 14);
  EXPECT_EQ(robotwin.normalization, "z_score");
}

TEST(ModelConfig, RejectsUnknownFieldsAndBadValues) {
  EXPECT_THROW(ConfigFromJson(R"({"action_dimm": 7})"), std::invalid_argument);
  EXPECT_THROW(ConfigFromJson(R"({"mot": {"num_layer": 2}})"), std::invalid_argument);
  EXPECT_THROW(ConfigFromJson(R"({"image_height": 100})"), std::invalid_argument);
  EXPECT_THROW(ConfigFromJson(R"({"normalization": "minmax"})"), std::invalid_argument);
  EXPECT_THROW(ConfigFromJson(R"({"action_noise_scale": -0.1})"), std::invalid_argument);
  EXPECT_THROW(ConfigFromJson(R"({"action_noise_scale": 2.5})"), std::invalid_argument);
  EXPECT_EQ(ConfigFromJson(R"({"action_noise_scale": 0.5})").action_noise_scale, 0.5);
  EXPECT_THROW(ConfigFromJson(R"({"rtc": {"training_max_delay": 17}})"), std::invalid_argument);
  EXPECT_THROW(ConfigFromJson(R"({"rtc": {"training_max_delay": -1}})"), std::invalid_argument);
  EXPECT_EQ(ConfigFromJson(R"({"rtc": {"training_max_delay": 16}})").rtc.training_max_delay, 16);
  EXPECT_THROW(ConfigFromJson("not json"), std::invalid_argument);
  EXPECT_THROW(PresetConfig("huge"), std::invalid_argument);
}

TEST(ModelConfig, PatchMergesObjectsAndReplacesArrays) {
  const ModelConfig demo = PresetConfig("demo");
  const ModelConfig big = PatchConfig(demo, R"({"image_height": 96, "image_width": 192, "mot": {"num_layers": 2},
      "cameras": [{"name": "front", "height": 96, "width": 96, "x": 0, "y": 0},
                  {"name": "wrist", "height": 96, "width": 96, "x": 96, "y": 0}]})");
  EXPECT_EQ(big.image_height, 96);
  EXPECT_EQ(big.image_width, 192);
  ASSERT_EQ(big.cameras.size(), 2u);
  EXPECT_EQ(big.cameras[1].x, 96);
  EXPECT_EQ(big.cameras[1].width, 96);
  EXPECT_EQ(big.DinoTokens(), 6 * 12);
  EXPECT_EQ(big.mot.num_layers, 2);
  // Siblings of a patched key keep the preset's values.
  EXPECT_EQ(big.mot.num_heads, demo.mot.num_heads);
  EXPECT_EQ(big.mot.video.hidden_dim, demo.mot.video.hidden_dim);
  EXPECT_EQ(big.action_horizon, demo.action_horizon);
  EXPECT_EQ(ConfigToJson(PatchConfig(demo, "{}")), ConfigToJson(demo));
}

TEST(ModelConfig, PatchRejectsBadJsonUnknownKeysAndInconsistentResults) {
  const ModelConfig demo = PresetConfig("demo");
  EXPECT_THROW(PatchConfig(demo, "{"), std::invalid_argument);
  EXPECT_THROW(PatchConfig(demo, "[1]"), std::invalid_argument);
  EXPECT_THROW(PatchConfig(demo, R"({"mot": {"num_layer": 2}})"), std::invalid_argument);
  // The cameras no longer fit the image.
  EXPECT_THROW(PatchConfig(demo, R"({"image_width": 64})"), std::invalid_argument);
}

TEST(ModelConfig, MissingFieldsKeepDefaults) {
  ModelConfig c = ConfigFromJson(R"({"name": "x"})");
  EXPECT_EQ(c.name, "x");
  EXPECT_EQ(c.action_horizon, 32);
  EXPECT_EQ(c.mot.num_layers, 30);
  EXPECT_EQ(c.action_noise_scale, 1.0);    // The official sampler.
  EXPECT_EQ(c.rtc.training_max_delay, 0);  // Models trained before training-time RTC existed.
}

}  // namespace
}  // namespace stwam
