#include "model/encoders/text_encoder.h"

#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <set>
#include <tuple>

#include "fixture_config.h"
#include "model/encoders/text_pipeline.h"
#include "model/io/safetensors.h"
#include "test_util.h"

namespace stwam {
namespace {

// The public fixture's sizes (section 3 of the parity README), for the unit tests; the parity tests
// read theirs from the fixture.
TextEncoderConfig FixtureConfig() {
  TextEncoderConfig c;
  c.vocab_size = 300;
  c.dim = 32;
  c.dim_attn = 32;
  c.ffn_dim = 64;
  c.num_heads = 4;
  c.num_layers = 2;
  c.num_buckets = 32;
  c.max_distance = 128;
  c.max_length = 128;
  c.eps = 1e-6;
  return c;
}

double MaxAbsDiff(const torch::Tensor& a, const torch::Tensor& b) {
  return (a.to(torch::kDouble) - b.to(torch::kDouble)).abs().max().item<double>();
}

// Random but fixed weights, with norm weights away from 1 so a dropped norm would show.
TextEncoder RandomEncoder(const TextEncoderConfig& c, uint64_t seed) {
  torch::manual_seed(seed);
  TextEncoder enc(c);
  torch::NoGradGuard no_grad;
  for (auto& p : enc->parameters()) p.copy_(torch::randn_like(p) * (p.dim() == 1 ? 0.2 : 0.3) + (p.dim() == 1 ? 1 : 0));
  enc->eval();
  return enc;
}

TEST(ParityT5, RelativePositionBucketsAreExact) {
  STWAM_REQUIRE_FIXTURE("umt5_encoder.io.safetensors");
  const auto io = testing::LoadFixture("umt5_encoder.io.safetensors");
  const auto c = testing::T5FromFixture(testing::FixtureConfig(io));
  const auto expected = io.tensors.at("rel_pos_buckets");
  const auto buckets = T5RelativePositionBuckets(c.max_length, c.max_length, c.num_buckets, c.max_distance, true);
  ASSERT_EQ(buckets.sizes(), expected.sizes());
  EXPECT_EQ(buckets.scalar_type(), torch::kLong);
  EXPECT_TRUE(torch::equal(buckets, expected));
}

class ParityT5Encoder : public ::testing::Test {
 protected:
  void SetUp() override {
    STWAM_REQUIRE_FIXTURE("umt5_encoder.io.safetensors");
    io_ = testing::LoadFixture("umt5_encoder.io.safetensors");
    const auto weights = testing::LoadFixture("umt5_encoder.weights.safetensors");
    config_ = testing::FixtureConfig(io_);
    encoder_ = TextEncoder(testing::T5FromFixture(config_));
    LoadTextEncoderWeights(*encoder_, weights.tensors, "umt5_encoder.weights.safetensors");
    encoder_->eval();
  }

  SafetensorsFile io_;
  nlohmann::json config_;
  TextEncoder encoder_{nullptr};
};

TEST_F(ParityT5Encoder, Block0PositionBias) {
  torch::NoGradGuard no_grad;
  const auto bias = encoder_->PositionBias(0, config_.at("seq_len").get<int64_t>());
  const auto& expected = io_.tensors.at("block0_pos_bias");
  const double diff = MaxAbsDiff(bias, expected);
  RecordProperty("max_abs_diff", std::to_string(diff));
  std::cout << "[ParityT5] block0_pos_bias max abs diff " << diff << "\n";
  EXPECT_TRUE(testing::AllClose(bias, expected, 1e-6, 0));
}

TEST_F(ParityT5Encoder, EncoderOutputRaw) {
  torch::NoGradGuard no_grad;
  const auto out = encoder_->Forward(io_.tensors.at("input_ids"), io_.tensors.at("attention_mask"));
  const auto& expected = io_.tensors.at("encoder_output_raw");
  const double diff = MaxAbsDiff(out, expected);
  RecordProperty("max_abs_diff", std::to_string(diff));
  std::cout << "[ParityT5] encoder_output_raw max abs diff " << diff << "\n";
  EXPECT_TRUE(testing::AllClose(out, expected, 1e-4, 1e-4));
}

TEST_F(ParityT5Encoder, ContextZeroesPaddingAndReturnsAllTrueMask) {
  torch::NoGradGuard no_grad;
  const auto [context, mask] = encoder_->EncodeContext(io_.tensors.at("input_ids"), io_.tensors.at("attention_mask"));
  const auto& expected = io_.tensors.at("context");
  const double diff = MaxAbsDiff(context, expected);
  RecordProperty("max_abs_diff", std::to_string(diff));
  std::cout << "[ParityT5] context max abs diff " << diff << "\n";
  EXPECT_TRUE(testing::AllClose(context, expected, 1e-4, 1e-4));
  EXPECT_EQ(mask.scalar_type(), torch::kBool);
  EXPECT_TRUE(torch::equal(mask, io_.tensors.at("context_mask")));
  // Exactly zero from each sample's real length on.
  const auto lengths = config_.at("lengths").get<std::vector<int64_t>>();
  for (size_t i = 0; i < lengths.size(); ++i) {
    const auto row = context[static_cast<int64_t>(i)];
    EXPECT_GT(row[lengths[i] - 1].abs().max().item<float>(), 0.0f) << "sample " << i;
    if (lengths[i] < row.size(0)) {
      EXPECT_EQ(row.slice(0, lengths[i]).abs().max().item<float>(), 0.0f) << "sample " << i;
    }
  }
}

TEST(TextEncoder, ParameterNamesMatchCheckpoint) {
  auto c = FixtureConfig();
  TextEncoder enc(c);
  std::set<std::string> names;
  for (const auto& [name, t] : StateDict(*enc)) names.insert(name);
  std::set<std::string> expected = {"token_embedding.weight", "norm.weight"};
  for (int i = 0; i < c.num_layers; ++i) {
    const std::string b = "blocks." + std::to_string(i) + ".";
    for (const char* n :
         {"norm1.weight", "attn.q.weight", "attn.k.weight", "attn.v.weight", "attn.o.weight", "norm2.weight",
          "ffn.gate.0.weight", "ffn.fc1.weight", "ffn.fc2.weight", "pos_embedding.embedding.weight"}) {
      expected.insert(b + n);
    }
  }
  EXPECT_EQ(names, expected);
  const auto sd = StateDict(*enc);
  EXPECT_EQ(sd.at("blocks.1.pos_embedding.embedding.weight").sizes(), (std::vector<int64_t>{32, 4}));
  EXPECT_EQ(sd.at("blocks.0.ffn.gate.0.weight").sizes(), (std::vector<int64_t>{64, 32}));
}

TEST(TextEncoder, StrictLoadNamesMissingAndUnexpectedKeys) {
  auto enc = RandomEncoder(FixtureConfig(), 1);
  TensorMap weights;
  for (const auto& [name, t] : StateDict(*enc)) weights[name] = t.clone();
  weights.erase("blocks.1.attn.o.weight");
  weights["blocks.1.attn.o.bias"] = torch::zeros({32});
  TextEncoder other(FixtureConfig());
  try {
    LoadTextEncoderWeights(*other, weights, "umt5.safetensors");
    FAIL() << "expected WeightError";
  } catch (const WeightError& e) {
    const std::string what = e.what();
    EXPECT_NE(what.find("blocks.1.attn.o.weight"), std::string::npos) << what;
    EXPECT_NE(what.find("blocks.1.attn.o.bias"), std::string::npos) << what;
    EXPECT_NE(what.find("umt5.safetensors"), std::string::npos) << what;
  }
}

TEST(TextEncoder, RejectsBadConfigAndShapes) {
  auto c = FixtureConfig();
  c.dim_attn = 30;
  EXPECT_THROW(TextEncoder{c}, std::invalid_argument);
  c = FixtureConfig();
  c.num_layers = 0;
  EXPECT_THROW(TextEncoder{c}, std::invalid_argument);
  TextEncoder enc(FixtureConfig());
  torch::NoGradGuard no_grad;
  EXPECT_THROW(enc->Forward(torch::zeros({4}, torch::kLong)), std::invalid_argument);
  EXPECT_THROW(enc->Forward(torch::zeros({1, 4}, torch::kFloat)), std::invalid_argument);
  EXPECT_THROW(enc->Forward(torch::zeros({1, 4}, torch::kLong), torch::ones({1, 5})), std::invalid_argument);
  EXPECT_THROW(enc->PositionBias(2, 8), std::out_of_range);
}

// Batched prompts of different lengths give the same rows as encoding each prompt alone, and the
// real positions do not depend on how much padding follows them.
TEST(TextEncoder, BatchMatchesSingleWithDifferentLengths) {
  const auto c = FixtureConfig();
  auto enc = RandomEncoder(c, 3);
  torch::NoGradGuard no_grad;
  const int64_t length = 48;
  const std::vector<int64_t> lengths = {5, 17, 48};
  torch::manual_seed(11);
  auto ids = torch::randint(2, c.vocab_size, {3, length}, torch::kLong);
  auto mask = torch::zeros({3, length}, torch::kLong);
  for (int64_t i = 0; i < 3; ++i) {
    mask[i].slice(0, 0, lengths[i]).fill_(1);
    ids[i].slice(0, lengths[i]).fill_(0);
  }
  const auto [batch, batch_mask] = enc->EncodeContext(ids, mask);
  ASSERT_EQ(batch.sizes(), (std::vector<int64_t>{3, length, c.dim}));
  EXPECT_TRUE(batch_mask.all().item<bool>());
  for (int64_t i = 0; i < 3; ++i) {
    const auto [single, m] = enc->EncodeContext(ids.slice(0, i, i + 1), mask.slice(0, i, i + 1));
    EXPECT_TRUE(testing::AllClose(batch[i], single[0], 1e-6, 1e-6)) << "row " << i;
    // Without any padding at all (sequence cut to its real length).
    const auto unpadded = enc->Forward(ids.slice(0, i, i + 1).slice(1, 0, lengths[i]));
    EXPECT_TRUE(testing::AllClose(batch[i].slice(0, 0, lengths[i]), unpadded[0], 1e-5, 1e-5)) << "row " << i;
    if (lengths[i] < length) {
      EXPECT_EQ(batch[i].slice(0, lengths[i]).abs().max().item<float>(), 0.0f);
    }
  }
  // Garbage in the padded slots changes nothing in the real positions.
  auto noisy = ids.clone();
  noisy[0].slice(0, lengths[0]).fill_(123);
  const auto [noisy_out, nm] = enc->EncodeContext(noisy, mask);
  EXPECT_TRUE(testing::AllClose(noisy_out, batch, 1e-6, 1e-6));
}

TEST(TextEncoder, BFloat16TracksFloat32) {
  const auto c = FixtureConfig();
  auto enc = RandomEncoder(c, 5);
  torch::NoGradGuard no_grad;
  auto ids = torch::randint(2, c.vocab_size, {2, 16}, torch::kLong);
  auto mask = torch::ones({2, 16}, torch::kBool);
  mask[1].slice(0, 10).fill_(false);
  const auto ref = enc->EncodeContext(ids, mask).first;
  enc->to(torch::kBFloat16);
  const auto bf16 = enc->EncodeContext(ids, mask).first;
  EXPECT_EQ(bf16.scalar_type(), torch::kBFloat16);
  // Relative L2 error: robust to the few peaky softmax rows that unscaled T5 logits produce.
  const auto diff = bf16.to(torch::kDouble) - ref.to(torch::kDouble);
  const double rel = diff.norm().item<double>() / ref.to(torch::kDouble).norm().item<double>();
  std::cout << "[TextEncoder] bf16 vs fp32 relative L2 error " << rel << ", max abs diff " << MaxAbsDiff(bf16, ref)
            << "\n";
  EXPECT_LT(rel, 0.05);
  EXPECT_TRUE(torch::isfinite(bf16.to(torch::kFloat)).all().item<bool>());
}

TEST(TextPipeline, CleansWhitespaceLikeWan) {
  EXPECT_EQ(CleanPromptWhitespace("  pick   up\tthe\n bowl  "), "pick up the bowl");
  EXPECT_EQ(CleanPromptWhitespace("a\xc2\xa0\xe3\x80\x80"
                                  "b"),
            "a b");
  EXPECT_EQ(CleanPromptWhitespace("&amp;amp; &lt;x&gt; &#39;q&#x27; &quot;"), "& <x> 'q' \"");
  EXPECT_EQ(CleanPromptWhitespace("fish &amp chips &unknown; &#150;"), "fish & chips &unknown; \xe2\x80\x93");
  EXPECT_EQ(CleanPromptWhitespace(" \t "), "");
}

// End to end with a hand-made tokenizer: pipeline output == manual tokenisation + EncodeContext.
TEST(TextPipeline, EncodesInstructionIntoPaddedContext) {
  auto c = FixtureConfig();
  c.max_length = 16;
  c.prompt_template = "Do: {task}";
  auto enc = RandomEncoder(c, 9);
  const auto dir = testing::MakeTempDir("textpipe");
  WriteSafetensors(dir + "/umt5.safetensors", StateDict(*enc));

  // A tiny unigram model: <pad> </s> <unk> and the pieces needed for the prompt.
  auto piece = [](const std::string& p, float score, int type) {
    std::string m;
    auto varint = [&m](uint64_t v) {
      do {
        m.push_back(static_cast<char>((v & 0x7F) | (v > 0x7F ? 0x80 : 0)));
        v >>= 7;
      } while (v);
    };
    m.push_back(0x0a);
    varint(p.size());
    m += p;
    m.push_back(0x15);
    m.append(reinterpret_cast<const char*>(&score), 4);
    m.push_back(0x18);
    varint(type);
    return m;
  };
  std::string model;
  const std::vector<std::tuple<std::string, float, int>> pieces = {{"<pad>", 0, 3},
                                                                   {"</s>", 0, 3},
                                                                   {"<unk>", 0, 2},
                                                                   {"\xe2\x96\x81"
                                                                    "Do",
                                                                    -1, 1},
                                                                   {":", -2, 1},
                                                                   {"\xe2\x96\x81", -3, 1},
                                                                   {"\xe2\x96\x81"
                                                                    "pick",
                                                                    -1, 1},
                                                                   {"\xe2\x96\x81"
                                                                    "up",
                                                                    -1, 1}};
  for (const auto& [p, s, t] : pieces) {
    const std::string bytes = piece(p, s, t);
    model.push_back(0x0a);
    model.push_back(static_cast<char>(bytes.size()));
    model += bytes;
  }
  {
    std::ofstream out(dir + "/spiece.model", std::ios::binary);
    out << model;
  }
  const auto pipeline = TextPipeline::Load(c, dir + "/spiece.model", dir + "/umt5.safetensors");
  EXPECT_EQ(pipeline.Prompt("  pick   up "), "Do: pick up");
  const auto tokens = pipeline.Tokenize("pick up");
  EXPECT_EQ(tokens.length, 5);  // ▁Do : ▁pick ▁up </s>
  EXPECT_EQ(std::vector<int64_t>(tokens.ids.begin(), tokens.ids.begin() + 6), (std::vector<int64_t>{3, 4, 6, 7, 1, 0}));

  const auto context = pipeline.Encode("pick up");
  ASSERT_EQ(context.sizes(), (std::vector<int64_t>{16, c.dim}));
  torch::NoGradGuard no_grad;
  const auto ids = torch::tensor(tokens.ids).view({1, 16});
  const auto mask = torch::tensor(tokens.attention_mask).view({1, 16});
  const auto expected = enc->EncodeContext(ids, mask).first[0];
  EXPECT_TRUE(testing::AllClose(context, expected, 1e-6, 1e-6));
  EXPECT_EQ(context.slice(0, 5).abs().max().item<float>(), 0.0f);

  // An optimized BLAS (OpenBLAS) picks its kernel by matrix shape, so a batch of two sums in another
  // order than one sample alone: float32 rounding, a few 1e-6 here.
  const auto batch = pipeline.EncodeBatch({"pick up", "up"});
  EXPECT_TRUE(testing::AllClose(batch[0], context, 1e-5, 1e-5));
  EXPECT_TRUE(testing::AllClose(batch[1], pipeline.Encode("up"), 1e-5, 1e-5));
  std::filesystem::remove_all(dir);
}

}  // namespace
}  // namespace stwam
