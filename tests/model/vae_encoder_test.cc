#include "model/encoders/vae_encoder.h"

#include <gtest/gtest.h>

#include <iostream>
#include <nlohmann/json.hpp>

#include "fixture_config.h"
#include "test_util.h"

namespace stwam {
namespace {

using testing::AllClose;

double MaxAbsDiff(const torch::Tensor& a, const torch::Tensor& b) {
  return (a.to(torch::kFloat64) - b.to(torch::kFloat64)).abs().max().item<double>();
}

// Checks `actual` against `expected` within 1e-4 absolute and prints the measured max diff.
::testing::AssertionResult Matches(const std::string& name, const torch::Tensor& actual, const torch::Tensor& expected,
                                   double atol = 1e-4) {
  auto result = AllClose(actual, expected, atol, 0.0);
  if (result) std::cout << "[ vae parity ] " << name << " max abs diff " << MaxAbsDiff(actual, expected) << "\n";
  return result;
}

VaeConfig TinyConfig() {
  VaeConfig c;
  c.base_dim = 8;
  return c;
}

// Perturbs every parameter as the fixtures do (by its own std; constant ones such as the RMS
// gammas by 0.2), so that a dropped scale or bias shows while activations keep a sane scale.
void Randomize(VaeEncoderImpl& vae, uint64_t seed) {
  torch::manual_seed(seed);
  torch::NoGradGuard no_grad;
  for (auto& p : vae.parameters()) {
    const double std = p.numel() > 1 ? p.std().item<double>() : 0.0;
    p.add_(torch::randn_like(p) * (std > 0 ? std : 0.2));
  }
}

class ParityVae : public ::testing::Test {
 protected:
  void SetUp() override {
    STWAM_REQUIRE_FIXTURE("wan_vae_encoder.io.safetensors");
    weights_ = testing::LoadFixture("wan_vae_encoder.weights.safetensors");
    io_ = testing::LoadFixture("wan_vae_encoder.io.safetensors");
    config_ = testing::FixtureConfig(io_);
    vae_ = VaeEncoder(testing::VaeFromFixture(config_));
    LoadVaeWeights(*vae_, weights_.tensors, "wan_vae_encoder.weights.safetensors");
  }
  const torch::Tensor& Io(const std::string& name) { return io_.tensors.at(name); }

  // Latent shape [1, z, frames, H / spatial, W / spatial] of the fixture's image size.
  std::vector<int64_t> LatentShape(int64_t frames) const {
    const auto hw = config_.at("image_hw").get<std::vector<int64_t>>();
    const int64_t s = config_.at("spatial_factor").get<int64_t>();
    return {1, config_.at("z_dim").get<int64_t>(), frames, hw[0] / s, hw[1] / s};
  }

  SafetensorsFile weights_, io_;
  nlohmann::json config_;
  VaeEncoder vae_{nullptr};
};

TEST_F(ParityVae, DownsamplingFactorsMatchTheFixture) {
  EXPECT_EQ(vae_->SpatialFactor(), config_.at("spatial_factor").get<int64_t>());
  EXPECT_EQ(vae_->TemporalFactor(), config_.at("temporal_factor").get<int64_t>());
  EXPECT_EQ(Io("image").size(2), config_.at("image_hw")[0].get<int64_t>());
  EXPECT_EQ(Io("video").size(2), config_.at("video_frames").get<int64_t>());
}

TEST_F(ParityVae, ImagePatchified2x2) {
  // A pure rearrangement: must be exact.
  const auto& image = Io("image");
  EXPECT_TRUE(torch::equal(Patchify2x2(image.unsqueeze(2)), Io("image_patchified_2x2")));
  EXPECT_TRUE(torch::equal(Patchify2x2(image).unsqueeze(2), Io("image_patchified_2x2")));
  std::cout << "[ vae parity ] image_patchified_2x2 max abs diff "
            << MaxAbsDiff(Patchify2x2(image.unsqueeze(2)), Io("image_patchified_2x2")) << "\n";
}

TEST_F(ParityVae, ImageMuUnnormalized) {
  EXPECT_TRUE(
      Matches("image_mu_unnormalized", vae_->EncodeImagesMu(Io("image")).unsqueeze(2), Io("image_mu_unnormalized")));
}

TEST_F(ParityVae, ImageLatents) {
  auto latents = vae_->EncodeImages(Io("image"));
  ASSERT_EQ(latents.unsqueeze(2).sizes(), LatentShape(1));
  EXPECT_TRUE(Matches("image_latents", latents.unsqueeze(2), Io("image_latents")));
}

TEST_F(ParityVae, ImageLatentsThroughFull3dPath) {
  EXPECT_TRUE(
      Matches("image_latents via EncodeVideo(T=1)", vae_->EncodeVideo(Io("image").unsqueeze(2)), Io("image_latents")));
}

TEST_F(ParityVae, VideoMuUnnormalized) {
  EXPECT_TRUE(Matches("video_mu_unnormalized", vae_->EncodeVideoMu(Io("video")), Io("video_mu_unnormalized")));
}

TEST_F(ParityVae, VideoLatents) {
  auto latents = vae_->EncodeVideo(Io("video"));
  const int64_t frames = 1 + (config_.at("video_frames").get<int64_t>() - 1) / vae_->TemporalFactor();
  ASSERT_EQ(latents.sizes(), LatentShape(frames));
  EXPECT_TRUE(Matches("video_latents", latents, Io("video_latents")));
}

TEST_F(ParityVae, LatentsMeanAndStdConstants) {
  EXPECT_TRUE(Matches("latents_mean", VaeEncoderImpl::LatentsMean(), Io("latents_mean"), 1e-7));
  EXPECT_TRUE(Matches("latents_std", VaeEncoderImpl::LatentsStd(), Io("latents_std"), 1e-7));
}

TEST_F(ParityVae, Float64ModelStaysClose) {
  vae_->to(torch::kFloat64);
  auto latents = vae_->EncodeImages(Io("image"));
  EXPECT_EQ(latents.scalar_type(), torch::kFloat64);
  EXPECT_TRUE(Matches("image_latents (float64 model)", latents.unsqueeze(2), Io("image_latents")));
}

TEST(VaeEncoder, FastPathEqualsFull3dPathOnOneFrame) {
  VaeEncoder vae(TinyConfig());
  Randomize(*vae, 1);
  auto images = torch::rand({2, 3, 32, 48}) * 2 - 1;
  auto fast = vae->EncodeImagesMu(images);
  auto full = vae->EncodeVideoMu(images.unsqueeze(2));
  ASSERT_EQ(full.sizes(), (std::vector<int64_t>{2, 48, 1, 2, 3}));
  EXPECT_TRUE(AllClose(fast, full.squeeze(2), 1e-5, 1e-5));
}

TEST(VaeEncoder, BatchEqualsPerImage) {
  VaeEncoder vae(TinyConfig());
  Randomize(*vae, 2);
  auto images = torch::rand({3, 3, 32, 32}) * 2 - 1;
  auto batched = vae->EncodeImages(images);
  ASSERT_EQ(batched.sizes(), (std::vector<int64_t>{3, 48, 2, 2}));
  for (int64_t i = 0; i < 3; ++i) {
    EXPECT_TRUE(AllClose(batched[i], vae->EncodeImages(images.narrow(0, i, 1))[0], 1e-5, 1e-5)) << "image " << i;
  }
}

TEST(VaeEncoder, VideoBatchEqualsPerClip) {
  VaeEncoder vae(TinyConfig());
  Randomize(*vae, 3);
  auto video = torch::rand({2, 3, 5, 32, 32}) * 2 - 1;
  auto batched = vae->EncodeVideo(video);
  ASSERT_EQ(batched.sizes(), (std::vector<int64_t>{2, 48, 2, 2, 2}));
  for (int64_t i = 0; i < 2; ++i) {
    EXPECT_TRUE(AllClose(batched[i], vae->EncodeVideo(video.narrow(0, i, 1))[0], 1e-5, 1e-5)) << "clip " << i;
  }
}

TEST(VaeEncoder, FirstLatentFrameOfClipEqualsImageLatent) {
  VaeEncoder vae(TinyConfig());
  Randomize(*vae, 4);
  auto video = torch::rand({1, 3, 9, 32, 48}) * 2 - 1;
  auto clip = vae->EncodeVideo(video);
  ASSERT_EQ(clip.sizes(), (std::vector<int64_t>{1, 48, 3, 2, 3}));
  auto image = vae->EncodeImages(video.select(2, 0));
  EXPECT_TRUE(AllClose(clip.select(2, 0), image, 1e-5, 1e-5));
}

// The feature cache must make the encoder causal: latent frame k depends on frames up to 4k only,
// and it must carry real history (a later latent frame changes when an earlier chunk does).
TEST(VaeEncoder, ClipEncodingIsCausalAndCarriesHistory) {
  VaeEncoder vae(TinyConfig());
  Randomize(*vae, 5);
  auto video = torch::rand({1, 3, 9, 32, 32}) * 2 - 1;
  auto base = vae->EncodeVideo(video);

  auto late = video.clone();
  late.narrow(2, 5, 4).uniform_(-1, 1);  // Frames 5..8 feed latent frame 2 only.
  auto changed_late = vae->EncodeVideo(late);
  EXPECT_TRUE(torch::equal(changed_late.narrow(2, 0, 2), base.narrow(2, 0, 2)));
  EXPECT_GT(MaxAbsDiff(changed_late.select(2, 2), base.select(2, 2)), 1e-3);

  auto early = video.clone();
  early.narrow(2, 1, 4).uniform_(-1, 1);  // Frames 1..4: latent frame 1, and via the cache frame 2.
  auto changed_early = vae->EncodeVideo(early);
  EXPECT_TRUE(torch::equal(changed_early.select(2, 0), base.select(2, 0)));
  EXPECT_GT(MaxAbsDiff(changed_early.select(2, 1), base.select(2, 1)), 1e-3);
  EXPECT_GT(MaxAbsDiff(changed_early.select(2, 2), base.select(2, 2)), 1e-4);
}

// bf16 runs in the weights' dtype end to end (fp16 convolutions exist on CUDA only in LibTorch).
TEST(VaeEncoder, Bfloat16ModelTracksFloat32) {
  VaeEncoder vae(TinyConfig());
  Randomize(*vae, 7);
  auto images = torch::rand({2, 3, 32, 48}) * 2 - 1;
  auto reference = vae->EncodeImages(images);
  vae->to(torch::kBFloat16);
  auto latents = vae->EncodeImages(images);
  EXPECT_EQ(latents.scalar_type(), torch::kBFloat16);
  EXPECT_TRUE(AllClose(latents, reference, 0.05, 0.05));
  auto clip = vae->EncodeVideo(images.unsqueeze(2));
  EXPECT_EQ(clip.scalar_type(), torch::kBFloat16);
  EXPECT_TRUE(AllClose(clip.squeeze(2), reference, 0.05, 0.05));
}

// Output widths that are and are not multiples of 16: LibTorch 2.6's oneDNN was seen getting the
// latter wrong in bf16 in the channel-first layout (vae_detail::Conv runs them channels-last there).
TEST(VaeEncoder, Bfloat16ConvTracksFloat32ForEveryOutputWidth) {
  torch::manual_seed(11);
  for (int64_t out : {12, 16, 20, 48}) {
    const auto x2 = torch::randn({2, 24, 10, 14});
    const auto w2 = torch::randn({out, 24, 3, 3}) * 0.1;
    const auto x3 = torch::randn({1, 24, 3, 8, 10});
    const auto w3 = torch::randn({out, 24, 3, 3, 3}) * 0.1;
    const auto b = torch::randn({out}) * 0.1;
    const auto bf = [](const torch::Tensor& t) { return t.to(torch::kBFloat16); };
    // The float32 reference from the bf16-rounded inputs, so that only the kernel's own error remains.
    const auto ref2 = vae_detail::Conv(bf(x2).to(torch::kFloat32), bf(w2).to(torch::kFloat32),
                                       bf(b).to(torch::kFloat32), {1, 1}, {1, 1});
    const auto got2 = vae_detail::Conv(bf(x2), bf(w2), bf(b), {1, 1}, {1, 1});
    EXPECT_EQ(got2.scalar_type(), torch::kBFloat16);
    EXPECT_TRUE(got2.is_contiguous());
    EXPECT_EQ(got2.sizes(), ref2.sizes());
    EXPECT_TRUE(AllClose(got2.to(torch::kFloat32), ref2, 0.03, 0.02)) << "2D, " << out << " output channels";
    const auto ref3 = vae_detail::Conv(bf(x3).to(torch::kFloat32), bf(w3).to(torch::kFloat32),
                                       bf(b).to(torch::kFloat32), {1, 1, 1}, {0, 1, 1});
    const auto got3 = vae_detail::Conv(bf(x3), bf(w3), bf(b), {1, 1, 1}, {0, 1, 1});
    EXPECT_EQ(got3.scalar_type(), torch::kBFloat16);
    EXPECT_TRUE(got3.is_contiguous());
    EXPECT_EQ(got3.sizes(), ref3.sizes());
    EXPECT_TRUE(AllClose(got3.to(torch::kFloat32), ref3, 0.03, 0.02)) << "3D, " << out << " output channels";
  }
}

TEST(VaeEncoder, NormalizeUsesPublishedConstants) {
  VaeEncoder vae(TinyConfig());
  auto mu = torch::randn({2, 48, 3, 4});
  auto expected = (mu - VaeEncoderImpl::LatentsMean().view({1, 48, 1, 1})) *
                  VaeEncoderImpl::LatentsStd().reciprocal().view({1, 48, 1, 1});
  EXPECT_TRUE(torch::equal(vae->Normalize(mu), expected));
  EXPECT_NEAR(VaeEncoderImpl::LatentsMean()[19].item<float>(), 0.5109f, 1e-7);
  EXPECT_NEAR(VaeEncoderImpl::LatentsStd()[39].item<float>(), 1.6887f, 1e-7);
}

TEST(VaeEncoder, Patchify2x2ChannelOrderPutsColumnOffsetFirst) {
  auto x = torch::arange(2 * 4 * 6, torch::kFloat32).view({1, 2, 4, 6});
  auto p = Patchify2x2(x);
  ASSERT_EQ(p.sizes(), (std::vector<int64_t>{1, 8, 2, 3}));
  for (int64_t c = 0; c < 2; ++c)
    for (int64_t hoff = 0; hoff < 2; ++hoff)
      for (int64_t woff = 0; woff < 2; ++woff)
        for (int64_t i = 0; i < 2; ++i)
          for (int64_t j = 0; j < 3; ++j)
            EXPECT_EQ(p[0][c * 4 + woff * 2 + hoff][i][j].item<float>(),
                      x[0][c][2 * i + hoff][2 * j + woff].item<float>());
  EXPECT_TRUE(torch::equal(Patchify2x2(x.unsqueeze(2)).squeeze(2), p));
  EXPECT_THROW(Patchify2x2(torch::zeros({1, 3, 5, 4})), std::invalid_argument);
  EXPECT_THROW(Patchify2x2(torch::zeros({3, 4, 4})), std::invalid_argument);
}

TEST(VaeEncoder, RejectsBadShapesAndConfigs) {
  VaeEncoder vae(TinyConfig());
  EXPECT_THROW(vae->EncodeImages(torch::zeros({1, 3, 40, 32})), std::invalid_argument);
  EXPECT_THROW(vae->EncodeImages(torch::zeros({1, 4, 32, 32})), std::invalid_argument);
  EXPECT_THROW(vae->EncodeImages(torch::zeros({3, 32, 32})), std::invalid_argument);
  EXPECT_THROW(vae->EncodeVideo(torch::zeros({1, 3, 4, 32, 32})), std::invalid_argument);
  EXPECT_THROW(vae->EncodeVideo(torch::zeros({1, 3, 32, 32})), std::invalid_argument);
  auto bad = TinyConfig();
  bad.z_dim = 16;
  EXPECT_THROW(VaeEncoder{bad}, std::invalid_argument);
  bad = TinyConfig();
  bad.temporal_downsample = {false, true, true, true};
  EXPECT_THROW(VaeEncoder{bad}, std::invalid_argument);
}

TEST(VaeEncoder, ParameterNamesFollowTheOnDiskNaming) {
  VaeEncoder vae(TinyConfig());
  auto names = StateDict(*vae);
  for (const char* key :
       {"conv1.weight", "encoder.conv1.weight", "encoder.downsamples.0.downsamples.2.resample.1.weight",
        "encoder.downsamples.1.downsamples.2.time_conv.weight", "encoder.downsamples.1.downsamples.0.shortcut.bias",
        "encoder.middle.1.norm.gamma", "encoder.middle.1.to_qkv.weight", "encoder.head.0.gamma",
        "encoder.head.2.bias"}) {
    EXPECT_TRUE(names.count(key)) << key;
  }
  EXPECT_FALSE(names.count("encoder.downsamples.0.downsamples.2.time_conv.weight"));   // downsample2d stage.
  EXPECT_FALSE(names.count("encoder.downsamples.3.downsamples.2.resample.1.weight"));  // last stage: none.
  EXPECT_EQ(names.at("conv1.weight").sizes(), (std::vector<int64_t>{96, 96, 1, 1, 1}));
}

TEST(VaeEncoder, LoaderRejectsMissingKeyNamingIt) {
  VaeEncoder source(TinyConfig());
  TensorMap file = StateDict(*source);
  file.erase("encoder.middle.1.proj.bias");
  VaeEncoder target(TinyConfig());
  try {
    LoadVaeWeights(*target, file, "vae.safetensors");
    FAIL() << "expected WeightError";
  } catch (const WeightError& e) {
    EXPECT_NE(std::string(e.what()).find("encoder.middle.1.proj.bias"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("vae.safetensors"), std::string::npos) << e.what();
  }
}

TEST(VaeEncoder, LoaderRejectsUnexpectedKey) {
  VaeEncoder source(TinyConfig());
  TensorMap file = StateDict(*source);
  file.emplace("encoder.extra.weight", torch::zeros({1}));
  VaeEncoder target(TinyConfig());
  EXPECT_THROW(LoadVaeWeights(*target, file, "vae.safetensors"), WeightError);
}

TEST(VaeEncoder, LoaderStripsModelPrefixAndIgnoresDecoder) {
  VaeEncoder source(TinyConfig());
  Randomize(*source, 6);
  TensorMap file;
  for (const auto& [name, tensor] : StateDict(*source)) file.emplace("model." + name, tensor.clone());
  file.emplace("model.decoder.conv1.weight", torch::zeros({4, 4}));
  file.emplace("model.conv2.weight", torch::zeros({48, 48, 1, 1, 1}));
  VaeEncoder target(TinyConfig());
  LoadVaeWeights(*target, file, "Wan2.2_VAE.pth");
  for (const auto& [name, tensor] : StateDict(*target)) {
    EXPECT_TRUE(torch::equal(tensor, file.at("model." + name))) << name;
  }
  // Unprefixed full-VAE files work too.
  TensorMap plain;
  for (const auto& [name, tensor] : file) plain.emplace(name.substr(6), tensor);
  VaeEncoder target2(TinyConfig());
  LoadVaeWeights(*target2, plain, "Wan2.2_VAE.safetensors");
  auto images = torch::rand({1, 3, 32, 32}) * 2 - 1;
  EXPECT_TRUE(torch::equal(target2->EncodeImages(images), source->EncodeImages(images)));
}

}  // namespace
}  // namespace stwam
