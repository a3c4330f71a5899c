#include "model/encoders/dino_encoder.h"

#include <gtest/gtest.h>

#include <iostream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "test_util.h"

namespace stwam {
namespace {

double MaxAbsDiff(const torch::Tensor& a, const torch::Tensor& b) {
  return (a.to(torch::kFloat64) - b.to(torch::kFloat64)).abs().max().item<double>();
}

bool Contains(const std::string& haystack, const std::string& needle) {
  return haystack.find(needle) != std::string::npos;
}

// The configuration the fixture was generated with, read from its metadata.
DinoConfig FixtureConfig(const SafetensorsFile& io) {
  auto j = nlohmann::json::parse(io.metadata.at("config"));
  DinoConfig c;
  c.embed_dim = j.at("embed_dim");
  c.num_heads = j.at("num_heads");
  c.num_layers = j.at("num_layers");
  c.patch_size = j.at("patch_size");
  c.num_register_tokens = j.at("num_register_tokens");
  c.mlp_ratio = j.at("mlp_ratio");
  c.rope_theta = j.at("rope_theta");
  c.eps = j.at("layernorm_eps");
  return c;
}

DinoConfig TinyConfig() {
  DinoConfig c;
  c.embed_dim = 64;
  c.num_heads = 2;
  c.num_layers = 2;
  c.num_register_tokens = 4;
  return c;
}

// Random weights on the scale of a trained model (unit-ish LayerNorm, LayerScale ~0.3).
void Randomize(DinoEncoderImpl& model, uint64_t seed) {
  torch::manual_seed(seed);
  torch::NoGradGuard no_grad;
  for (auto& item : model.named_parameters()) {
    auto& p = item.value();
    const auto& name = item.key();
    if (Contains(name, "lambda1")) {
      p.copy_(0.3 + 0.1 * torch::randn(p.sizes()));
    } else if (p.dim() == 1 && Contains(name, "norm") && Contains(name, ".weight")) {
      p.copy_(1.0 + 0.2 * torch::randn(p.sizes()));
    } else if (p.dim() >= 2 && !Contains(name, "token")) {
      p.copy_(torch::randn(p.sizes()) / std::sqrt(static_cast<double>(p[0].numel())));
    } else {
      p.copy_(0.2 * torch::randn(p.sizes()));
    }
  }
}

// The timm (Eva) naming of a native state dict, with the fused qkv that timm stores.
TensorMap ToTimm(const TensorMap& native, int num_layers, bool with_qkv_bias) {
  TensorMap timm;
  timm["cls_token"] = native.at("embeddings.cls_token");
  timm["reg_token"] = native.at("embeddings.register_tokens");
  timm["patch_embed.proj.weight"] = native.at("embeddings.patch_embeddings.weight");
  timm["patch_embed.proj.bias"] = native.at("embeddings.patch_embeddings.bias");
  timm["norm.weight"] = native.at("norm.weight");
  timm["norm.bias"] = native.at("norm.bias");
  for (int i = 0; i < num_layers; ++i) {
    const std::string l = "layer." + std::to_string(i) + ".", b = "blocks." + std::to_string(i) + ".";
    timm[b + "attn.qkv.weight"] =
        torch::cat({native.at(l + "attention.q_proj.weight"), native.at(l + "attention.k_proj.weight"),
                    native.at(l + "attention.v_proj.weight")});
    if (with_qkv_bias) {
      auto qb = native.at(l + "attention.q_proj.bias");
      timm[b + "attn.qkv.bias"] = torch::cat({qb, torch::zeros_like(qb), native.at(l + "attention.v_proj.bias")});
    }
    timm[b + "attn.proj.weight"] = native.at(l + "attention.o_proj.weight");
    timm[b + "attn.proj.bias"] = native.at(l + "attention.o_proj.bias");
    timm[b + "mlp.fc1.weight"] = native.at(l + "mlp.up_proj.weight");
    timm[b + "mlp.fc1.bias"] = native.at(l + "mlp.up_proj.bias");
    timm[b + "mlp.fc2.weight"] = native.at(l + "mlp.down_proj.weight");
    timm[b + "mlp.fc2.bias"] = native.at(l + "mlp.down_proj.bias");
    timm[b + "gamma_1"] = native.at(l + "layer_scale1.lambda1");
    timm[b + "gamma_2"] = native.at(l + "layer_scale2.lambda1");
    for (const char* n : {"norm1.weight", "norm1.bias", "norm2.weight", "norm2.bias"}) timm[b + n] = native.at(l + n);
  }
  return timm;
}

TensorMap Clone(const TensorMap& m) {
  TensorMap out;
  for (const auto& [k, v] : m) out[k] = v.clone();
  return out;
}

std::string LoadError(DinoEncoderImpl& model, const TensorMap& file) {
  try {
    LoadDinoWeights(model, file, "test.safetensors");
  } catch (const WeightError& e) {
    return e.what();
  }
  return "";
}

// ---------------------------------------------------------------------------------------------
// Parity against the official Python implementation.

void CheckAgainstFixture(const std::string& weights_file) {
  auto io = testing::LoadFixture("dino_encoder.io.safetensors");
  auto weights = testing::LoadFixture(weights_file);
  const DinoConfig config = FixtureConfig(io);
  DinoEncoder model(config);
  LoadDinoWeights(*model, weights.tensors, weights_file);

  const auto& video = io.tensors.at("video");  // [B, 3, T, H, W]
  const int64_t b = video.size(0), t = video.size(2);
  auto frames = video.permute({0, 2, 1, 3, 4}).reshape({b * t, 3, video.size(3), video.size(4)});

  std::vector<torch::Tensor> hidden;
  auto all_tokens = model->ForwardFeatures(frames, &hidden);
  ASSERT_EQ(hidden.size(), static_cast<size_t>(config.num_layers));
  auto hidden_stacked = torch::stack(hidden);
  const auto& expected_hidden = io.tensors.at("hidden_after_each_layer");
  EXPECT_TRUE(testing::AllClose(hidden_stacked, expected_hidden, 1e-4, 0));
  EXPECT_TRUE(testing::AllClose(all_tokens, io.tensors.at("final_norm_all_tokens"), 1e-4, 0));
  EXPECT_TRUE(testing::AllClose(all_tokens.select(1, 0), io.tensors.at("cls_token_out"), 1e-4, 0));
  auto patch_tokens =
      all_tokens.narrow(1, 1 + config.num_register_tokens, all_tokens.size(1) - 1 - config.num_register_tokens);
  EXPECT_TRUE(testing::AllClose(patch_tokens, io.tensors.at("patch_tokens"), 1e-4, 0));

  auto latents = model->EncodeVideo(video);
  EXPECT_TRUE(testing::AllClose(latents, io.tensors.at("latents"), 1e-4, 0));

  // EncodeFrames gives the same numbers in the [N, D, h, w] layout.
  auto frame_latents = model->EncodeFrames(frames);
  auto expected_frames = io.tensors.at("latents").permute({0, 2, 1, 3, 4}).reshape(frame_latents.sizes());
  EXPECT_TRUE(testing::AllClose(frame_latents, expected_frames, 1e-4, 0));

  std::cout << "[dino parity " << weights_file << "] max abs diff: hidden "
            << MaxAbsDiff(hidden_stacked, expected_hidden) << ", final_norm_all_tokens "
            << MaxAbsDiff(all_tokens, io.tensors.at("final_norm_all_tokens")) << ", patch_tokens "
            << MaxAbsDiff(patch_tokens, io.tensors.at("patch_tokens")) << ", latents "
            << MaxAbsDiff(latents, io.tensors.at("latents")) << "\n";
}

TEST(ParityDino, NativeWeightsMatchOfficial) {
  STWAM_REQUIRE_FIXTURE("dino_encoder.io.safetensors");
  CheckAgainstFixture("dino_encoder.weights.safetensors");
}

TEST(ParityDino, TimmWeightsMatchOfficial) {
  STWAM_REQUIRE_FIXTURE("dino_encoder.io.safetensors");
  CheckAgainstFixture("dino_encoder.timm.weights.safetensors");
}

TEST(ParityDino, BothNamingsLoadTheSameParameters) {
  STWAM_REQUIRE_FIXTURE("dino_encoder.io.safetensors");
  auto io = testing::LoadFixture("dino_encoder.io.safetensors");
  DinoEncoder native(FixtureConfig(io)), timm(FixtureConfig(io));
  LoadDinoWeights(*native, testing::LoadFixture("dino_encoder.weights.safetensors").tensors, "native");
  LoadDinoWeights(*timm, testing::LoadFixture("dino_encoder.timm.weights.safetensors").tensors, "timm");
  auto a = StateDict(*native), b = StateDict(*timm);
  ASSERT_EQ(a.size(), b.size());
  for (const auto& [name, value] : a) {
    ASSERT_TRUE(b.count(name)) << name;
    // The timm file has no mask_token (zeros); the native file's is perturbed. It is unused.
    if (name == "embeddings.mask_token") continue;
    EXPECT_TRUE(torch::equal(value, b.at(name))) << name;
  }
  EXPECT_TRUE(torch::equal(b.at("embeddings.mask_token"), torch::zeros_like(b.at("embeddings.mask_token"))));
}

TEST(ParityDino, RopeTables) {
  STWAM_REQUIRE_FIXTURE("dino_encoder.io.safetensors");
  auto io = testing::LoadFixture("dino_encoder.io.safetensors");
  const DinoConfig c = FixtureConfig(io);
  const auto& video = io.tensors.at("video");
  auto [cos, sin] = DinoRopeTables(video.size(3) / c.patch_size, video.size(4) / c.patch_size,
                                   c.embed_dim / c.num_heads, c.rope_theta);
  EXPECT_TRUE(testing::AllClose(cos, io.tensors.at("rope_cos"), 1e-6, 0));
  EXPECT_TRUE(testing::AllClose(sin, io.tensors.at("rope_sin"), 1e-6, 0));
  std::cout << "[dino parity] rope max abs diff: cos " << MaxAbsDiff(cos, io.tensors.at("rope_cos")) << ", sin "
            << MaxAbsDiff(sin, io.tensors.at("rope_sin")) << "\n";
}

// ---------------------------------------------------------------------------------------------
// Unit tests on random tiny models.

TEST(DinoEncoder, ParameterNamesAreTheNativeCheckpointNames) {
  DinoEncoder model(TinyConfig());
  auto names = StateDict(*model);
  for (const char* key :
       {"embeddings.cls_token", "embeddings.mask_token", "embeddings.register_tokens",
        "embeddings.patch_embeddings.weight", "embeddings.patch_embeddings.bias", "layer.1.norm1.weight",
        "layer.1.attention.q_proj.bias", "layer.1.attention.k_proj.weight", "layer.1.attention.o_proj.bias",
        "layer.1.layer_scale1.lambda1", "layer.1.layer_scale2.lambda1", "layer.1.mlp.up_proj.weight",
        "layer.1.mlp.down_proj.bias", "norm.bias"}) {
    EXPECT_TRUE(names.count(key)) << key;
  }
  EXPECT_FALSE(names.count("layer.0.attention.k_proj.bias"));
  EXPECT_EQ(names.at("layer.0.mlp.up_proj.weight").sizes(), (std::vector<int64_t>{256, 64}));
  EXPECT_EQ(names.at("embeddings.register_tokens").sizes(), (std::vector<int64_t>{1, 4, 64}));
  EXPECT_EQ(names.size(), 5u + 2 * 17u + 2u);
}

TEST(DinoEncoder, BatchedFramesEqualPerFrameResults) {
  DinoEncoder model(TinyConfig());
  Randomize(*model, 1);
  torch::manual_seed(2);
  auto images = torch::rand({5, 3, 32, 48}) * 2 - 1;
  auto batched = model->EncodeFrames(images);
  ASSERT_EQ(batched.sizes(), (std::vector<int64_t>{5, 64, 2, 3}));
  EXPECT_GT(batched.abs().max().item<double>(), 0.1);
  for (int64_t i = 0; i < images.size(0); ++i) {
    auto single = model->EncodeFrames(images.narrow(0, i, 1));
    EXPECT_TRUE(testing::AllClose(batched.narrow(0, i, 1), single, 1e-5, 1e-5)) << "frame " << i;
  }
  // Frames are independent: changing one leaves the others untouched.
  auto changed = images.clone();
  changed[0].neg_();
  auto other = model->EncodeFrames(changed);
  EXPECT_TRUE(testing::AllClose(other.narrow(0, 1, 4), batched.narrow(0, 1, 4), 1e-5, 1e-5));
  EXPECT_FALSE(testing::AllClose(other[0], batched[0], 1e-3, 0));
}

// The trainable path (out-of-place RoPE, matmul attention on 1.x) computes what the frozen fast path does,
// and its gradients reach every parameter; a frozen encoder records nothing.
TEST(DinoEncoder, TrainablePathMatchesFrozenPathAndHasGradients) {
  DinoEncoder model(TinyConfig());
  Randomize(*model, 4);
  torch::manual_seed(5);
  auto images = torch::rand({3, 3, 32, 48}) * 2 - 1;
  auto frozen = model->EncodeFrames(images);
  EXPECT_FALSE(model->RecordsGradients());
  EXPECT_FALSE(frozen.requires_grad());

  for (auto& p : model->parameters()) p.set_requires_grad(true);
  EXPECT_TRUE(model->RecordsGradients());
  auto trained = model->EncodeFrames(images);
  ASSERT_TRUE(trained.requires_grad());
  EXPECT_LT(MaxAbsDiff(trained.detach(), frozen), 1e-4);
  {
    torch::NoGradGuard no_grad;  // Grad mode off wins over trainable parameters.
    EXPECT_FALSE(model->RecordsGradients());
    EXPECT_FALSE(model->EncodeFrames(images).requires_grad());
  }
  trained.pow(2).mean().backward();
  for (const auto& item : model->named_parameters()) {
    if (item.key() == "embeddings.mask_token") continue;  // Only used for masked-image modelling.
    ASSERT_TRUE(item.value().grad().defined()) << item.key();
    EXPECT_GT(item.value().grad().abs().sum().item<double>(), 0.0) << item.key();
  }
}

TEST(DinoEncoder, VideoLayoutMatchesFrames) {
  DinoEncoder model(TinyConfig());
  Randomize(*model, 3);
  torch::manual_seed(4);
  auto video = torch::rand({2, 3, 3, 16, 32}) * 2 - 1;  // B=2, T=3, 1x2 grid.
  auto latents = model->EncodeVideo(video);
  ASSERT_EQ(latents.sizes(), (std::vector<int64_t>{2, 64, 3, 1, 2}));
  for (int64_t b = 0; b < 2; ++b) {
    for (int64_t t = 0; t < 3; ++t) {
      auto frame = model->EncodeFrames(video.select(2, t).narrow(0, b, 1));
      EXPECT_TRUE(testing::AllClose(latents.select(2, t).narrow(0, b, 1), frame, 1e-5, 1e-5)) << b << "," << t;
    }
  }
}

TEST(DinoEncoder, ForwardFeaturesLayout) {
  DinoEncoder model(TinyConfig());
  Randomize(*model, 5);
  auto images = torch::rand({2, 3, 32, 16}) * 2 - 1;
  std::vector<torch::Tensor> hidden;
  auto tokens = model->ForwardFeatures(images, &hidden);
  ASSERT_EQ(tokens.sizes(), (std::vector<int64_t>{2, 1 + 4 + 2, 64}));
  ASSERT_EQ(hidden.size(), 2u);
  EXPECT_EQ(hidden[1].sizes(), tokens.sizes());
  // The final LayerNorm of the last hidden state is the output.
  const auto& n = StateDict(*model);
  auto expected = torch::layer_norm(hidden[1], {64}, n.at("norm.weight"), n.at("norm.bias"), 1e-6);
  EXPECT_TRUE(testing::AllClose(tokens, expected, 1e-6, 0));
  // Patch tokens in latents: row-major over the grid.
  auto latents = model->EncodeFrames(images);
  EXPECT_TRUE(testing::AllClose(latents.flatten(2).transpose(1, 2), tokens.narrow(1, 5, 2), 1e-6, 0));
}

TEST(DinoEncoder, EmptyBatch) {
  DinoEncoder model(TinyConfig());
  auto out = model->EncodeFrames(torch::zeros({0, 3, 32, 32}));
  EXPECT_EQ(out.sizes(), (std::vector<int64_t>{0, 64, 2, 2}));
  EXPECT_EQ(model->EncodeVideo(torch::zeros({0, 3, 2, 16, 16})).sizes(), (std::vector<int64_t>{0, 64, 2, 1, 1}));
}

TEST(DinoEncoder, RejectsBadShapes) {
  DinoEncoder model(TinyConfig());
  EXPECT_THROW(model->EncodeFrames(torch::zeros({1, 3, 30, 32})), std::invalid_argument);
  EXPECT_THROW(model->EncodeFrames(torch::zeros({1, 4, 32, 32})), std::invalid_argument);
  EXPECT_THROW(model->EncodeFrames(torch::zeros({3, 32, 32})), std::invalid_argument);
  EXPECT_THROW(model->EncodeVideo(torch::zeros({1, 3, 32, 32})), std::invalid_argument);
  EXPECT_THROW(model->EncodeVideo(torch::zeros({1, 3, 2, 32, 40})), std::invalid_argument);
  EXPECT_THROW(model->EncodeFrames(torch::zeros({1, 3, 32, 32}), std::array<int64_t, 2>{40, 32}),
               std::invalid_argument);
  try {
    model->EncodeFrames(torch::zeros({1, 3, 32, 40}));
    FAIL() << "expected invalid_argument";
  } catch (const std::invalid_argument& e) {
    EXPECT_TRUE(Contains(e.what(), "patch_size=16")) << e.what();
  }
  DinoConfig bad = TinyConfig();
  bad.num_heads = 3;
  EXPECT_THROW(DinoEncoder{bad}, std::invalid_argument);
  bad.embed_dim = 48;
  bad.num_heads = 8;  // head_dim 6 is not a multiple of 4.
  EXPECT_THROW(DinoEncoder{bad}, std::invalid_argument);
}

TEST(DinoEncoder, ResizeToMatchesManualBilinearResize) {
  DinoEncoder model(TinyConfig());
  Randomize(*model, 6);
  auto images = torch::rand({2, 3, 40, 50}) * 2 - 1;
  auto resized = torch::nn::functional::interpolate(images, torch::nn::functional::InterpolateFuncOptions()
                                                                .size(std::vector<int64_t>{32, 48})
                                                                .mode(torch::kBilinear)
                                                                .align_corners(false));
  auto out = model->EncodeFrames(images, std::array<int64_t, 2>{32, 48});
  EXPECT_TRUE(testing::AllClose(out, model->EncodeFrames(resized), 1e-6, 0));
  // Matching sizes: no resize at all.
  EXPECT_TRUE(torch::equal(model->EncodeFrames(resized, std::array<int64_t, 2>{32, 48}), model->EncodeFrames(resized)));
}

TEST(DinoEncoder, RopeTablesShapeAndSymmetry) {
  auto [cos, sin] = DinoRopeTables(2, 3, 16, 100.0);
  ASSERT_EQ(cos.sizes(), (std::vector<int64_t>{6, 16}));
  EXPECT_EQ(cos.scalar_type(), torch::kFloat32);
  // Repeated twice: second half equals the first.
  EXPECT_TRUE(torch::equal(cos.narrow(1, 0, 8), cos.narrow(1, 8, 8)));
  // Patch (0, 0) has coordinates (-1/2, -2/3); the first frequency is 1, so angle_h = -pi, angle_w = -4pi/3.
  EXPECT_NEAR(cos[0][0].item<double>(), std::cos(-M_PI), 1e-6);
  EXPECT_NEAR(sin[0][4].item<double>(), std::sin(-4 * M_PI / 3), 1e-6);
  // Last patch (1, 2): coordinates (1/2, 2/3).
  EXPECT_NEAR(sin[5][0].item<double>(), std::sin(M_PI), 1e-6);
  EXPECT_NEAR(cos[5][12].item<double>(), std::cos(4 * M_PI / 3), 1e-6);
  // Second frequency is 100^-0.25.
  EXPECT_NEAR(sin[0][1].item<double>(), std::sin(-M_PI * std::pow(100.0, -0.25)), 1e-6);
  EXPECT_THROW(DinoRopeTables(2, 3, 18, 100.0), std::invalid_argument);
  EXPECT_THROW(DinoRopeTables(0, 3, 16, 100.0), std::invalid_argument);
}

TEST(DinoEncoder, TimmNamingLoadsTheSameModel) {
  DinoEncoder source(TinyConfig());
  Randomize(*source, 7);
  const auto native = Clone(StateDict(*source));
  auto images = torch::rand({2, 3, 32, 32}) * 2 - 1;
  auto expected = source->EncodeFrames(images);
  for (bool with_bias : {true, false}) {
    auto timm = ToTimm(native, 2, with_bias);
    DinoEncoder loaded(TinyConfig());
    LoadDinoWeights(*loaded, timm, "timm.safetensors");
    auto state = StateDict(*loaded);
    EXPECT_TRUE(
        torch::equal(state.at("layer.1.attention.k_proj.weight"), native.at("layer.1.attention.k_proj.weight")));
    EXPECT_TRUE(torch::equal(state.at("embeddings.mask_token"), torch::zeros({1, 1, 64})));
    if (with_bias) {
      EXPECT_TRUE(torch::equal(loaded->EncodeFrames(images), expected));
      EXPECT_TRUE(torch::equal(state.at("layer.0.attention.v_proj.bias"), native.at("layer.0.attention.v_proj.bias")));
    } else {
      EXPECT_TRUE(torch::equal(state.at("layer.0.attention.q_proj.bias"), torch::zeros({64})));
      EXPECT_TRUE(torch::equal(state.at("layer.0.attention.v_proj.bias"), torch::zeros({64})));
    }
  }
  // A non-zero k bias is dropped with a warning.
  auto timm = ToTimm(native, 2, true);
  timm["blocks.1.attn.qkv.bias"] = timm["blocks.1.attn.qkv.bias"].clone();
  timm["blocks.1.attn.qkv.bias"].narrow(0, 64, 64).fill_(0.5);
  DinoEncoder loaded(TinyConfig());
  ::testing::internal::CaptureStderr();
  LoadDinoWeights(*loaded, timm, "timm.safetensors");
  const std::string err = ::testing::internal::GetCapturedStderr();
  EXPECT_TRUE(Contains(err, "blocks.1.attn.qkv.bias")) << err;
  EXPECT_TRUE(torch::equal(loaded->EncodeFrames(images), expected));
}

TEST(DinoEncoder, TimmLoaderIsStrict) {
  DinoEncoder source(TinyConfig());
  Randomize(*source, 8);
  const auto timm = ToTimm(Clone(StateDict(*source)), 2, true);
  DinoEncoder model(TinyConfig());

  auto unknown = timm;
  unknown["blocks.0.attn.extra_scale"] = torch::ones({64});
  unknown["head.weight"] = torch::ones({10, 64});
  std::string err = LoadError(*model, unknown);
  EXPECT_TRUE(Contains(err, "test.safetensors")) << err;
  EXPECT_TRUE(Contains(err, "blocks.0.attn.extra_scale")) << err;
  EXPECT_TRUE(Contains(err, "head.weight")) << err;

  auto extra_block = timm;
  extra_block["blocks.2.mlp.fc1.bias"] = torch::ones({256});
  extra_block["blocks.2.attn.qkv.weight"] = torch::ones({192, 64});
  err = LoadError(*model, extra_block);
  EXPECT_TRUE(Contains(err, "blocks.2.mlp.fc1.bias")) << err;
  EXPECT_TRUE(Contains(err, "blocks.2.attn.qkv.weight")) << err;

  auto wrong = timm;
  wrong["blocks.1.mlp.fc1.weight"] = torch::ones({128, 64});
  err = LoadError(*model, wrong);
  EXPECT_TRUE(Contains(err, "blocks.1.mlp.fc1.weight")) << err;
  EXPECT_TRUE(Contains(err, "[128,64]")) << err;

  auto wrong_qkv = timm;
  wrong_qkv["blocks.0.attn.qkv.weight"] = torch::ones({190, 64});
  err = LoadError(*model, wrong_qkv);
  EXPECT_TRUE(Contains(err, "blocks.0.attn.qkv.weight")) << err;

  auto missing = timm;
  missing.erase("blocks.1.gamma_2");
  err = LoadError(*model, missing);
  EXPECT_TRUE(Contains(err, "layer.1.layer_scale2.lambda1")) << err;

  // A failed load leaves the model untouched (the checks run before any copy).
  EXPECT_TRUE(torch::equal(StateDict(*model).at("layer.0.mlp.up_proj.weight"), torch::zeros({256, 64})));
}

TEST(DinoEncoder, NativeLoaderIsStrict) {
  DinoEncoder source(TinyConfig());
  Randomize(*source, 9);
  const auto native = Clone(StateDict(*source));
  DinoEncoder model(TinyConfig());

  auto unknown = native;
  unknown["layer.0.attention.k_proj.bias"] = torch::zeros({64});
  std::string err = LoadError(*model, unknown);
  EXPECT_TRUE(Contains(err, "layer.0.attention.k_proj.bias")) << err;

  auto wrong = native;
  wrong["layer.1.attention.o_proj.weight"] = torch::ones({64, 32});
  err = LoadError(*model, wrong);
  EXPECT_TRUE(Contains(err, "layer.1.attention.o_proj.weight")) << err;

  auto missing = native;
  missing.erase("layer.0.attention.q_proj.bias");
  err = LoadError(*model, missing);
  EXPECT_TRUE(Contains(err, "layer.0.attention.q_proj.bias")) << err;

  // mask_token is unused by the forward pass and may be absent.
  auto no_mask = native;
  no_mask.erase("embeddings.mask_token");
  EXPECT_EQ(LoadError(*model, no_mask), "");
  auto images = torch::rand({1, 3, 16, 16}) * 2 - 1;
  EXPECT_TRUE(torch::equal(model->EncodeFrames(images), source->EncodeFrames(images)));
}

TEST(DinoEncoder, BFloat16IsCloseToFloat32) {
  DinoEncoder model(TinyConfig());
  Randomize(*model, 10);
  torch::manual_seed(11);
  auto images = torch::rand({2, 3, 32, 48}) * 2 - 1;
  auto fp32 = model->EncodeFrames(images);
  model->to(torch::kBFloat16);
  auto bf16 = model->EncodeFrames(images);
  EXPECT_EQ(bf16.scalar_type(), torch::kBFloat16);
  const double scale = fp32.abs().max().item<double>();
  const double diff = MaxAbsDiff(bf16, fp32);
  std::cout << "[dino] bf16 vs fp32 max abs diff " << diff << " (output max " << scale << ")\n";
  EXPECT_TRUE(testing::AllClose(bf16, fp32, 0.1, 0.05));
  EXPECT_LT(diff, 0.05 * scale);
  // bf16 inputs are accepted as well.
  EXPECT_TRUE(testing::AllClose(model->EncodeFrames(images.to(torch::kBFloat16)), fp32, 0.1, 0.05));
}

TEST(DinoEncoder, Float64MatchesFloat32) {
  DinoEncoder model(TinyConfig());
  Randomize(*model, 12);
  auto images = torch::rand({2, 3, 16, 32}) * 2 - 1;
  auto fp32 = model->EncodeFrames(images);
  model->to(torch::kFloat64);
  auto fp64 = model->EncodeFrames(images);
  EXPECT_EQ(fp64.scalar_type(), torch::kFloat64);
  EXPECT_TRUE(testing::AllClose(fp32, fp64, 1e-5, 1e-5));
}

}  // namespace
}  // namespace stwam
