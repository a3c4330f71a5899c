#include "model/param_count.h"

#include <gtest/gtest.h>

#include "model/cair.h"
#include "model/encoders/dino_encoder.h"
#include "model/encoders/text_encoder.h"
#include "model/mot/mixture_of_transformers.h"

namespace stwam {
namespace {

int64_t Count(const torch::nn::Module& m) {
  int64_t n = 0;
  for (const auto& p : m.parameters()) n += p.numel();
  return n;
}

std::map<std::string, int64_t> ByName(const ModelConfig& c) {
  std::map<std::string, int64_t> out;
  for (const auto& p : CountParameters(c)) out[p.name] = p.count;
  return out;
}

TEST(ParameterCount, ArithmeticMatchesTheBuiltModules) {
  ModelConfig c = PresetConfig("tiny");
  c.cair.enabled = true;
  MixtureOfTransformers mot(c.mot);
  auto counts = ByName(c);
  EXPECT_EQ(counts["video expert"], Count(mot->video()));
  EXPECT_EQ(counts["semantic expert"], Count(mot->dino()));
  EXPECT_EQ(counts["action expert"], Count(mot->action()));
  EXPECT_EQ(counts["CAIR"], Count(*CairAdapter(c.cair, c.dino.embed_dim, c.mot.text_dim, c.HistoryFrames())));
  EXPECT_EQ(counts["DINOv3 encoder (frozen)"], Count(*DinoEncoder(c.dino)));
  EXPECT_EQ(counts["umT5 encoder (frozen)"], Count(*TextEncoder(c.text)));
}

TEST(ParameterCount, PaperConfigurationMatchesTheReferenceSizes) {
  auto counts = ByName(PresetConfig("paper-libero"));
  auto near = [](int64_t actual, double expected) { return std::abs(actual - expected) / expected < 0.01; };
  EXPECT_TRUE(near(counts["video expert"], 5.0e9)) << counts["video expert"];
  EXPECT_TRUE(near(counts["semantic expert"], 1.02e9)) << counts["semantic expert"];
  EXPECT_TRUE(near(counts["action expert"], 1.02e9)) << counts["action expert"];
  EXPECT_TRUE(near(counts["CAIR"], 36.6e6)) << counts["CAIR"];
  // DINOv3 ViT-S/16: about 21.6M parameters.
  EXPECT_TRUE(std::abs(counts["DINOv3 encoder (frozen)"] - 21.6e6) / 21.6e6 < 0.02)
      << counts["DINOv3 encoder (frozen)"];
}

}  // namespace
}  // namespace stwam
