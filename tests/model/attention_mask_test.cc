#include "model/mot/attention_mask.h"

#include <gtest/gtest.h>

#include "fixture_config.h"
#include "test_util.h"

namespace stwam {
namespace {

MaskLayout LayoutFromSegments(const torch::Tensor& segments) {
  // segments = [vae_len, dino_len, action_len, vae_tokens_per_frame, dino_tokens_per_frame].
  auto s = segments.to(torch::kInt64);
  MaskLayout l;
  l.vae_tokens_per_frame = s[3].item<int64_t>();
  l.dino_tokens_per_frame = s[4].item<int64_t>();
  l.vae_frames = s[0].item<int64_t>() / l.vae_tokens_per_frame;
  l.dino_frames = s[1].item<int64_t>() / l.dino_tokens_per_frame;
  l.action_tokens = s[2].item<int64_t>();
  EXPECT_EQ(l.VaeLen(), s[0].item<int64_t>());
  EXPECT_EQ(l.DinoLen(), s[1].item<int64_t>());
  return l;
}

void ExpectMaskEqual(const torch::Tensor& actual, const torch::Tensor& expected, const std::string& name) {
  ASSERT_EQ(actual.scalar_type(), torch::kBool) << name;
  ASSERT_EQ(actual.sizes(), expected.sizes()) << name;
  const int64_t mismatches = actual.ne(expected).sum().item<int64_t>();
  std::printf("  %-24s S=%ld mismatching entries %ld\n", name.c_str(), static_cast<long>(actual.size(0)),
              static_cast<long>(mismatches));
  EXPECT_EQ(mismatches, 0) << name;
}

TEST(ParityAttentionMask, AllFixtureCases) {
  STWAM_REQUIRE_FIXTURE("attention_mask.io.safetensors");
  auto file = testing::LoadFixture("attention_mask.io.safetensors");
  const auto& fx = file.tensors;
  const auto cases = testing::FixtureConfig(file);
  ASSERT_TRUE(cases.contains("inference_current_only"));
  for (auto it = cases.begin(); it != cases.end(); ++it) {
    const std::string n = it.key();
    auto layout = LayoutFromSegments(fx.at(n + ".segments"));
    ExpectMaskEqual(TriBranchAttentionMask(layout), fx.at(n + ".mask"), n);
  }
  // Inference: only the video -> action block is false (the README's "all True" is wrong).
  const auto& inf = fx.at("inference_current_only.mask");
  const auto seg = fx.at("inference_current_only.segments").to(torch::kInt64);
  const int64_t video = seg[0].item<int64_t>() + seg[1].item<int64_t>();
  EXPECT_TRUE(inf.slice(0, video).all().item<bool>());
  EXPECT_TRUE(inf.slice(0, 0, video).slice(1, 0, video).all().item<bool>());
  EXPECT_FALSE(inf.slice(0, 0, video).slice(1, video).any().item<bool>());
}

TEST(ParityAttentionMask, TrainingLossLayout) {
  STWAM_REQUIRE_FIXTURE("training_loss.io.safetensors");
  auto file = testing::LoadFixture("training_loss.io.safetensors");
  const auto& fx = file.tensors;
  const auto config = testing::FixtureConfig(file);
  const auto model = testing::FixtureConfig(testing::LoadFixture("stwam_action_path.weights.safetensors"));
  const auto patch = model.at("video").at("patch_size").get<std::vector<int64_t>>();
  // VAE latent frames in (h, w) patches, DINO frames of one token per cell, one token per action step.
  const auto& vae = fx.at("vae_latents");
  const auto& dino = fx.at("dino_latents");
  MaskLayout layout;
  layout.vae_frames = vae.size(2);
  layout.vae_tokens_per_frame = (vae.size(3) / patch[1]) * (vae.size(4) / patch[2]);
  layout.dino_frames = dino.size(2);
  layout.dino_tokens_per_frame = dino.size(3) * dino.size(4);
  layout.action_tokens = fx.at("action").size(1);
  EXPECT_EQ(layout.dino_frames, config.at("dino_frames").get<int64_t>());
  EXPECT_EQ(layout.action_tokens, config.at("action_len").get<int64_t>());
  EXPECT_EQ(layout.TotalLen(), fx.at("attention_mask").size(0));
  ExpectMaskEqual(TriBranchAttentionMask(layout), fx.at("attention_mask"), "training_loss.attention_mask");
}

TEST(AttentionMask, HandDerivedSmallCase) {
  // VAE 2 frames x 1 token, DINO 2 frames x 1 token, 1 action: order v0 v1 d0 d1 a.
  MaskLayout l{2, 1, 2, 1, 1};
  auto m = TriBranchAttentionMask(l);
  auto expected = torch::tensor({{1, 0, 1, 0, 0},   // v0: current frames only
                                 {1, 1, 1, 1, 0},   // v1: all video
                                 {1, 0, 1, 0, 0},   // d0
                                 {1, 1, 1, 1, 0},   // d1
                                 {1, 0, 1, 0, 1}})  // a: current frames + actions
                      .to(torch::kBool);
  EXPECT_TRUE(torch::equal(m, expected)) << m;
}

TEST(AttentionMask, InferenceBlocksOnlyVideoToAction) {
  auto m = TriBranchAttentionMask({1, 98, 1, 392, 32});
  const int64_t video = 98 + 392;
  EXPECT_EQ(m.size(0), video + 32);
  EXPECT_TRUE(m.slice(0, 0, video).slice(1, 0, video).all().item<bool>());  // static prefix
  EXPECT_FALSE(m.slice(0, 0, video).slice(1, video).any().item<bool>());
  EXPECT_TRUE(m.slice(0, video).all().item<bool>());  // action rows
}

TEST(AttentionMask, RejectsBadLayout) {
  EXPECT_THROW(TriBranchAttentionMask({0, 2, 1, 3, 8}), std::invalid_argument);
  EXPECT_THROW(TriBranchAttentionMask({1, 0, 1, 3, 8}), std::invalid_argument);
  EXPECT_THROW(TriBranchAttentionMask({1, 2, 0, 3, 8}), std::invalid_argument);
  EXPECT_THROW(TriBranchAttentionMask({1, 2, 1, 0, 8}), std::invalid_argument);
  EXPECT_THROW(TriBranchAttentionMask({1, 2, 1, 3, -1}), std::invalid_argument);
  EXPECT_EQ(TriBranchAttentionMask({2, 2, 2, 3, 0}).size(0), 10);
}

}  // namespace
}  // namespace stwam
