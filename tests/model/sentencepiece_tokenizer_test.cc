#include "model/encoders/sentencepiece_tokenizer.h"

#include <gtest/gtest.h>

#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <random>
#include <sstream>

#include "test_util.h"

namespace stwam {
namespace {

#ifdef STWAM_SPM_REFERENCE
constexpr const char* kReferenceTool = STWAM_SPM_REFERENCE;
#else
constexpr const char* kReferenceTool = "";
#endif

bool HaveReferenceTool() {
  std::error_code ec;
  return *kReferenceTool && std::filesystem::exists(kReferenceTool, ec);
}

#define REQUIRE_REFERENCE_TOOL()                                                                        \
  do {                                                                                                  \
    if (!HaveReferenceTool())                                                                           \
      GTEST_SKIP() << "spm_reference was not built (libsentencepiece-dev not found at configure time)"; \
  } while (0)

std::string ReadAll(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

void WriteAll(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

std::string ShellQuote(const std::string& s) {
  std::string out = "'";
  for (char c : s) out += c == '\'' ? std::string("'\\''") : std::string(1, c);
  return out + "'";
}

// Runs spm_reference with `args`; returns its stdout, failing the test on a non-zero exit.
std::string RunReference(const std::vector<std::string>& args, const std::string& scratch) {
  std::string cmd = ShellQuote(kReferenceTool);
  for (const auto& a : args) cmd += " " + ShellQuote(a);
  const std::string out = scratch + ".out", err = scratch + ".err";
  cmd += " >" + ShellQuote(out) + " 2>" + ShellQuote(err);
  const int rc = std::system(cmd.c_str());
  EXPECT_EQ(rc, 0) << cmd << "\n" << ReadAll(err);
  return ReadAll(out);
}

std::string Hex(const std::string& s) {
  static const char* kDigits = "0123456789abcdef";
  std::string out;
  for (unsigned char c : s) out += {kDigits[c >> 4], kDigits[c & 15]};
  return out;
}

std::vector<int> ParseIds(const std::string& line) {
  std::istringstream in(line);
  std::vector<int> ids;
  for (int id; in >> id;) ids.push_back(id);
  return ids;
}

// The strings every model is checked on: the cases the brief names plus the ones that walk
// through every branch of the normaliser (user symbols, invalid UTF-8, zero-width, NBSP).
const std::vector<std::string>& TestStrings() {
  static const std::vector<std::string> kStrings = [] {
    std::vector<std::string> s = {
        "",
        " ",
        "   ",
        "hello world",
        "pick up the black bowl and place it on the plate",
        "Pick up the black bowl and place it on the plate.",
        "  leading spaces",
        "trailing spaces   ",
        "  both sides  ",
        "multiple     inner    spaces",
        "tabs\tand\nnewlines\r\n end",
        "digits 0123456789 and 3.14159, 42nd, 1,000,000",
        "punctuation !\"#$%&'()*+,-./:;<=>?@[\\]^_`{|}~",
        "\xef\xbc\xa6\xef\xbc\xb5\xef\xbc\xac\xef\xbc\xac\xe3\x80\x80\xef\xbd\x97\xef\xbd\x89\xef\xbd\x84\xef\xbd\x94"
        "\xef\xbd\x88\xe3\x80\x80\xef\xbc\x91\xef\xbc\x92\xef\xbc\x93\xef\xbc\x81",  // Full-width "FULL width 123!"
        "\xef\xbd\xb6\xef\xbe\x80\xef\xbd\xb6\xef\xbe\x85 half-width katakana",
        // Ligatures fi and fl, TM, one half, circled 1, the kg square.
        "ligature \xef\xac\x81ne \xef\xac\x82ow \xe2\x84\xa2 \xc2\xbd \xe2\x91\xa0 \xe3\x8e\x8f",
        "caf\xc3\xa9 na\xc3\xafve r\xc3\xa9sum\xc3\xa9 \xc3\x9cn\xc3\xaf"
        "c\xc3\xb6"
        "d\xc3\xa9",
        "cafe\xcc\x81 with a combining accent",
        "\xe6\x9c\xba\xe5\x99\xa8\xe4\xba\xba\xe6\x8b\xbf\xe8\xb5\xb7\xe9\xbb\x91\xe8\x89\xb2\xe7\x9a\x84\xe7\xa2\x97",
        "\xe6\xb7\xb7\xe5\x90\x88 mixed \xe4\xb8\xad\xe6\x96\x87 text",
        "emoji \xf0\x9f\x98\x80\xf0\x9f\xa4\x96\xf0\x9f\x91\x8d\xf0\x9f\x8f\xbd and \xf0\x9f\x98\x80\xf0\x9f\x98\x80",
        "<sep>robot[ROBOT]x<sep><sep>",
        "user symbols inside words: abc<sep>def [ROBOT]s",
        "\xc2\xa0nbsp and\xe2\x80\x8bzero width\xe3\x80\x80ideographic",
        "invalid utf8 \xff\xfe and truncated \xc3",
        "A video recorded from a robot's point of view executing the following instruction: put both the alphabet "
        "soup and the cream cheese box in the basket",
    };
    std::string long_text;
    for (int i = 0; i < 40; ++i) long_text += "open the top drawer and put the bowl inside, then close it. ";
    s.push_back(long_text);
    return s;
  }();
  return kStrings;
}

// A deterministic training corpus with the scripts the test strings use.
std::string Corpus() {
  const std::vector<std::string> words = {"the",
                                          "robot",
                                          "picks",
                                          "up",
                                          "black",
                                          "bowl",
                                          "and",
                                          "places",
                                          "it",
                                          "on",
                                          "plate",
                                          "open",
                                          "drawer",
                                          "close",
                                          "top",
                                          "put",
                                          "cream",
                                          "cheese",
                                          "in",
                                          "basket",
                                          "turn",
                                          "stove",
                                          "push",
                                          "button",
                                          "wipe",
                                          "table",
                                          "stack",
                                          "cups",
                                          "both",
                                          "alphabet",
                                          "soup",
                                          "box",
                                          "inside",
                                          "then",
                                          "video",
                                          "point",
                                          "view",
                                          "caf\xc3\xa9",
                                          "na\xc3\xafve",
                                          "r\xc3\xa9sum\xc3\xa9",
                                          "\xe6\x9c\xba\xe5\x99\xa8\xe4\xba\xba",
                                          "\xe6\x8b\xbf\xe8\xb5\xb7",
                                          "\xe9\xbb\x91\xe8\x89\xb2\xe7\x9a\x84\xe7\xa2\x97",
                                          "\xe4\xb8\xad\xe6\x96\x87",
                                          "\xef\xbc\x91\xef\xbc\x92\xef\xbc\x93",
                                          "\xef\xbc\xa1\xef\xbc\xa2\xef\xbc\xa3",
                                          "\xef\xac\x81ne",
                                          "\xe2\x91\xa0",
                                          "<sep>",
                                          "[ROBOT]"};
  std::mt19937 rng(1234);
  std::ostringstream out;
  for (int line = 0; line < 3000; ++line) {
    const int n = 3 + static_cast<int>(rng() % 10);
    for (int w = 0; w < n; ++w) out << (w ? " " : "") << words[rng() % words.size()];
    if (rng() % 5 == 0) out << " " << rng() % 100000;
    out << std::string(".,!? ").substr(rng() % 5, 1) << "\n";
  }
  return out.str();
}

struct ReferenceConfig {
  std::string name;
  std::string args;
};

// Trains each reference model once per test binary run, with T5's special-id layout.
class ReferenceModels {
 public:
  static ReferenceModels& Get() {
    static ReferenceModels models;
    return models;
  }

  // Path of the trained model for `config` (trained on first use).
  std::string Model(const ReferenceConfig& config) {
    auto it = paths_.find(config.name);
    if (it != paths_.end()) return it->second;
    if (dir_.empty()) {
      dir_ = testing::MakeTempDir("spm");
      WriteAll(dir_ + "/corpus.txt", Corpus());
    }
    const std::string prefix = dir_ + "/" + config.name;
    RunReference({"train", "--input=" + dir_ + "/corpus.txt --model_prefix=" + prefix +
                               " --vocab_size=600 --user_defined_symbols=<sep>,[ROBOT] --pad_id=0 --eos_id=1"
                               " --unk_id=2 --bos_id=-1 --hard_vocab_limit=false --num_threads=1 --minloglevel=2 " +
                               config.args},
                 prefix + ".train");
    return paths_[config.name] = prefix + ".model";
  }

  const std::string& dir() const { return dir_; }

  ~ReferenceModels() {
    std::error_code ec;
    if (!dir_.empty()) std::filesystem::remove_all(dir_, ec);
  }

 private:
  std::string dir_;
  std::map<std::string, std::string> paths_;
};

const ReferenceConfig kUnigramNfkc{"unigram_nmt_nfkc", "--model_type=unigram --normalization_rule_name=nmt_nfkc"};

class SentencePieceReference : public ::testing::TestWithParam<ReferenceConfig> {};

TEST_P(SentencePieceReference, MatchesLibraryIds) {
  REQUIRE_REFERENCE_TOOL();
  const std::string model = ReferenceModels::Get().Model(GetParam());
  ASSERT_FALSE(HasFailure());
  const std::string scratch = ReferenceModels::Get().dir() + "/" + GetParam().name;
  std::string hex;
  for (const auto& s : TestStrings()) hex += Hex(s) + "\n";
  WriteAll(scratch + ".hex", hex);
  std::istringstream ref(RunReference({"encode", model, scratch + ".hex"}, scratch + ".encode"));
  const auto tok = SentencePieceTokenizer::FromFile(model);
  size_t checked = 0, nonempty = 0;
  for (const auto& s : TestStrings()) {
    std::string line;
    ASSERT_TRUE(std::getline(ref, line)) << "reference printed too few lines";
    const auto expected = ParseIds(line);
    EXPECT_EQ(tok.Encode(s), expected) << "text (hex " << Hex(s) << "): '" << s << "'";
    ++checked;
    nonempty += !expected.empty();
  }
  EXPECT_EQ(checked, TestStrings().size());
  EXPECT_GT(nonempty, TestStrings().size() - 4);  // Only the blank strings encode to nothing.

  std::map<std::string, int> info;
  std::istringstream info_out(RunReference({"info", model}, scratch + ".info"));
  std::string key;
  for (int value; info_out >> key >> value;) info[key] = value;
  EXPECT_EQ(tok.vocab_size(), info["vocab_size"]);
  EXPECT_EQ(tok.unk_id(), info["unk_id"]);
  EXPECT_EQ(tok.bos_id(), info["bos_id"]);
  EXPECT_EQ(tok.eos_id(), info["eos_id"]);
  EXPECT_EQ(tok.pad_id(), info["pad_id"]);
  EXPECT_EQ(tok.eos_id(), 1);
  EXPECT_EQ(tok.pad_id(), 0);
}

INSTANTIATE_TEST_SUITE_P(
    Models, SentencePieceReference,
    ::testing::Values(
        kUnigramNfkc,
        ReferenceConfig{"unigram_byte_fallback",
                        "--model_type=unigram --normalization_rule_name=nmt_nfkc --byte_fallback=true"},
        ReferenceConfig{"bpe_nmt_nfkc", "--model_type=bpe --normalization_rule_name=nmt_nfkc"},
        ReferenceConfig{"bpe_nfkc_cf_byte_fallback",
                        "--model_type=bpe --normalization_rule_name=nfkc_cf --byte_fallback=true"},
        ReferenceConfig{"unigram_identity_raw_whitespace",
                        "--model_type=unigram --normalization_rule_name=identity --remove_extra_whitespaces=false "
                        "--add_dummy_prefix=false"},
        ReferenceConfig{"unigram_whitespace_suffix",
                        "--model_type=unigram --normalization_rule_name=nfkc --treat_whitespace_as_suffix=true"}),
    [](const ::testing::TestParamInfo<ReferenceConfig>& info) { return info.param.name; });

TEST(SentencePieceTokenizer, ReferenceToolLoadsNeitherTorchNorProtobuf) {
  REQUIRE_REFERENCE_TOOL();
  const auto dir = testing::MakeTempDir("spm-libs");
  const std::string libs = RunReference({"libs"}, dir + "/libs");
  std::filesystem::remove_all(dir);
  EXPECT_NE(libs.find("libsentencepiece"), std::string::npos) << libs;
  for (const char* forbidden : {"torch", "libc10", "libprotobuf"}) {
    EXPECT_EQ(libs.find(forbidden), std::string::npos) << forbidden << " is mapped into spm_reference:\n" << libs;
  }
}

TEST(SentencePieceTokenizer, NormalizesWithPrecompiledCharsmap) {
  REQUIRE_REFERENCE_TOOL();
  const auto tok = SentencePieceTokenizer::FromFile(ReferenceModels::Get().Model(kUnigramNfkc));
  const std::string ws = "\xe2\x96\x81";
  // Full-width letters/digits and the ideographic space fold to ASCII; runs of spaces collapse.
  EXPECT_EQ(tok.Normalize("\xef\xbc\xa1\xef\xbc\xa2\xef\xbc\xa3\xe3\x80\x80\xef\xbc\x91\xef\xbc\x92\xef\xbc\x93"),
            ws + "ABC" + ws + "123");
  EXPECT_EQ(tok.Normalize("  a   b  "), ws + "a" + ws + "b");
  EXPECT_EQ(tok.Normalize("\xef\xac\x81"), ws + "fi");
  EXPECT_EQ(tok.Normalize("cafe\xcc\x81"), ws + "caf\xc3\xa9");
  EXPECT_EQ(tok.Normalize("x<sep>y"), ws + "x<sep>y");  // User-defined symbols are not normalised.
  EXPECT_EQ(tok.Normalize("\xff"), ws + "\xef\xbf\xbd");
  EXPECT_EQ(tok.Normalize("   "), "");
}

TEST(SentencePieceTokenizer, EncodeForT5AppendsEosPadsAndTruncates) {
  REQUIRE_REFERENCE_TOOL();
  const auto tok = SentencePieceTokenizer::FromFile(ReferenceModels::Get().Model(kUnigramNfkc));
  const std::string text = "pick up the black bowl";
  const auto ids = tok.Encode(text);
  ASSERT_GE(ids.size(), 3u);

  auto enc = tok.EncodeForT5(text, 32);
  ASSERT_EQ(enc.ids.size(), 32u);
  ASSERT_EQ(enc.attention_mask.size(), 32u);
  EXPECT_EQ(enc.length, static_cast<int>(ids.size()) + 1);
  for (size_t i = 0; i < 32; ++i) {
    const int64_t expected = i < ids.size() ? ids[i] : i == ids.size() ? 1 : 0;
    EXPECT_EQ(enc.ids[i], expected) << i;
    EXPECT_EQ(enc.attention_mask[i], i <= ids.size() ? 1 : 0) << i;
  }

  // Too long: the first max_length - 1 ids, then eos; every position real.
  const int short_len = static_cast<int>(ids.size()) - 1;
  enc = tok.EncodeForT5(text, short_len);
  ASSERT_EQ(enc.ids.size(), static_cast<size_t>(short_len));
  EXPECT_EQ(enc.length, short_len);
  for (int i = 0; i + 1 < short_len; ++i) EXPECT_EQ(enc.ids[i], ids[i]);
  EXPECT_EQ(enc.ids.back(), 1);
  EXPECT_EQ(enc.attention_mask, std::vector<int64_t>(short_len, 1));

  // Exactly fitting and degenerate lengths.
  enc = tok.EncodeForT5(text, static_cast<int>(ids.size()) + 1);
  EXPECT_EQ(enc.ids.back(), 1);
  EXPECT_EQ(enc.length, static_cast<int>(ids.size()) + 1);
  enc = tok.EncodeForT5(text, 1);
  EXPECT_EQ(enc.ids, std::vector<int64_t>{1});
  enc = tok.EncodeForT5("", 4);
  EXPECT_EQ(enc.ids, (std::vector<int64_t>{1, 0, 0, 0}));
  EXPECT_EQ(enc.attention_mask, (std::vector<int64_t>{1, 0, 0, 0}));
  EXPECT_EQ(enc.length, 1);
  EXPECT_THROW(tok.EncodeForT5(text, 0), std::invalid_argument);
}

TEST(SentencePieceTokenizer, RejectsTruncatedOrCorruptModelsWithoutCrashing) {
  REQUIRE_REFERENCE_TOOL();
  const std::string path = ReferenceModels::Get().Model(kUnigramNfkc);
  const std::string bytes = ReadAll(path);
  ASSERT_GT(bytes.size(), 4000u);

  auto expect_error = [](const std::string& data, const std::string& fragment) {
    try {
      SentencePieceTokenizer::FromSerialized(data, "test.model");
      ADD_FAILURE() << "expected std::invalid_argument containing '" << fragment << "'";
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find(fragment), std::string::npos) << e.what();
      EXPECT_NE(std::string(e.what()).find("test.model"), std::string::npos) << e.what();
    }
  };
  expect_error(bytes.substr(0, bytes.size() - 1), "truncated");
  expect_error(bytes.substr(0, bytes.size() / 2), "truncated");  // Inside the charsmap.
  expect_error("", "no pieces");
  expect_error("this is not a sentencepiece model", "");
  EXPECT_THROW(SentencePieceTokenizer::FromFile(path + ".does-not-exist"), std::invalid_argument);

  // Every cut either loads (it fell on a field boundary) or throws invalid_argument.
  std::vector<size_t> cuts;
  for (size_t n = 0; n < 3000; ++n) cuts.push_back(n);
  for (size_t n = 3000; n < bytes.size(); n += bytes.size() / 300) cuts.push_back(n);
  int rejected = 0;
  for (size_t n : cuts) {
    try {
      const auto tok = SentencePieceTokenizer::FromSerialized(bytes.substr(0, n), "cut");
      tok.Encode("a sample sentence");
    } catch (const std::invalid_argument&) {
      ++rejected;
    }
  }
  EXPECT_GT(rejected, static_cast<int>(cuts.size()) * 8 / 10);

  // Random byte corruption: never a crash, only clean errors or a (different) working model.
  std::mt19937 rng(7);
  int loaded = 0;
  for (int trial = 0; trial < 400; ++trial) {
    std::string corrupt = bytes;
    for (int k = 0; k < 4; ++k) corrupt[rng() % corrupt.size()] ^= static_cast<char>(1 + rng() % 255);
    try {
      const auto tok = SentencePieceTokenizer::FromSerialized(corrupt, "corrupt");
      ++loaded;
      for (const auto& s : TestStrings()) {
        for (int id : tok.Encode(s)) ASSERT_TRUE(id >= 0 && id < tok.vocab_size()) << id;
      }
    } catch (const std::invalid_argument&) {
    }
  }
  RecordProperty("corrupt_models_that_loaded", loaded);
}

// ---------------------------------------------------------------------------------------------
// Hand-built models (no reference tool needed).

class ProtoWriter {
 public:
  ProtoWriter& Varint(int field, uint64_t value) {
    Key(field, 0);
    Raw(value);
    return *this;
  }
  ProtoWriter& Float(int field, float value) {
    Key(field, 5);
    uint32_t bits;
    std::memcpy(&bits, &value, 4);
    for (int i = 0; i < 4; ++i) out_.push_back(static_cast<char>((bits >> (8 * i)) & 0xFF));
    return *this;
  }
  ProtoWriter& Bytes(int field, const std::string& value) {
    Key(field, 2);
    Raw(value.size());
    out_ += value;
    return *this;
  }
  const std::string& str() const { return out_; }

 private:
  void Key(int field, int wire) { Raw(static_cast<uint64_t>(field) << 3 | wire); }
  void Raw(uint64_t v) {
    do {
      out_.push_back(static_cast<char>((v & 0x7F) | (v > 0x7F ? 0x80 : 0)));
      v >>= 7;
    } while (v);
  }
  std::string out_;
};

std::string Piece(const std::string& piece, float score, int type = 1) {
  return ProtoWriter().Bytes(1, piece).Float(2, score).Varint(3, type).str();
}

// <pad> <eos> <unk> then a few pieces; identity normalisation (no charsmap).
std::string TinyModel(int model_type = 1, const std::vector<std::string>& extra_pieces = {}) {
  ProtoWriter m;
  m.Bytes(1, Piece("<pad>", 0, 3)).Bytes(1, Piece("</s>", 0, 3)).Bytes(1, Piece("<unk>", 0, 2));
  m.Bytes(1, Piece("\xe2\x96\x81"
                   "ab",
                   -1.0f));
  m.Bytes(1, Piece("a", -2.0f)).Bytes(1, Piece("b", -2.5f)).Bytes(1, Piece("\xe2\x96\x81", -3.0f));
  m.Bytes(1, Piece("\xe2\x96\x81"
                   "a",
                   -1.5f))
      .Bytes(1, Piece("<x>", 0, 4));
  for (const auto& p : extra_pieces) m.Bytes(1, p);
  m.Bytes(2, ProtoWriter().Varint(3, model_type).Varint(40, 2).Varint(42, 1).Varint(43, 0).str());
  m.Bytes(3, ProtoWriter().Bytes(1, "identity").str());
  return m.str();
}

TEST(SentencePieceTokenizer, HandBuiltUnigramModel) {
  const auto tok = SentencePieceTokenizer::FromSerialized(TinyModel(), "tiny");
  EXPECT_EQ(tok.vocab_size(), 9);
  EXPECT_EQ(tok.model_type(), SentencePieceTokenizer::ModelType::kUnigram);
  EXPECT_EQ(tok.unk_id(), 2);
  EXPECT_EQ(tok.eos_id(), 1);
  EXPECT_EQ(tok.pad_id(), 0);
  EXPECT_EQ(tok.bos_id(), -1);
  // "▁ab" (-1) beats "▁a"+"b" (-4); "▁a" (-1.5) beats "▁"+"a" (-5).
  EXPECT_EQ(tok.Encode("ab"), (std::vector<int>{3}));
  EXPECT_EQ(tok.Encode("  a   ab "), (std::vector<int>{7, 3}));
  // Unknown characters: a run of them is one unk; a user-defined symbol is taken whole.
  EXPECT_EQ(tok.Encode("a zz\xe4\xb8\xad"), (std::vector<int>{7, 6, 2}));
  EXPECT_EQ(tok.Encode("a<x>b"), (std::vector<int>{7, 8, 5}));
  EXPECT_EQ(tok.IdToPiece(3),
            "\xe2\x96\x81"
            "ab");
  EXPECT_EQ(tok.PieceToId("</s>"), 1);
  EXPECT_EQ(tok.PieceToId("missing"), 2);
  EXPECT_THROW(tok.IdToPiece(9), std::out_of_range);
}

TEST(SentencePieceTokenizer, HandBuiltBpeModel) {
  const auto tok = SentencePieceTokenizer::FromSerialized(TinyModel(2), "tiny-bpe");
  EXPECT_EQ(tok.model_type(), SentencePieceTokenizer::ModelType::kBpe);
  // Merges: "▁"+"a" -> "▁a" (-1.5), then "▁a"+"b" -> "▁ab" (-1).
  EXPECT_EQ(tok.Encode("ab"), (std::vector<int>{3}));
  EXPECT_EQ(tok.Encode("a b"), (std::vector<int>{7, 6, 5}));
}

TEST(SentencePieceTokenizer, RejectsInconsistentModels) {
  auto expect_error = [](const std::string& data, const std::string& fragment) {
    try {
      SentencePieceTokenizer::FromSerialized(data, "bad.model");
      ADD_FAILURE() << "expected an error containing '" << fragment << "'";
    } catch (const std::invalid_argument& e) {
      EXPECT_NE(std::string(e.what()).find(fragment), std::string::npos) << e.what();
    }
  };
  expect_error(TinyModel(3), "model_type 3");
  expect_error(TinyModel(1, {Piece("a", -1.0f)}), "already defined");
  expect_error(TinyModel(1, {Piece("", -1.0f)}), "is empty");
  expect_error(TinyModel(1, {Piece("<unk2>", 0, 2)}), "second UNKNOWN");
  expect_error(TinyModel(1, {Piece("<0x41>", 0, 6)}), "byte_fallback is false");
  expect_error(TinyModel(1, {Piece("q", 0, 9)}), "unknown piece type 9");
  expect_error(ProtoWriter().Bytes(1, Piece("a", -1.0f)).str(), "no UNKNOWN piece");
  expect_error(TinyModel() + ProtoWriter().Bytes(3, ProtoWriter().Bytes(2, "abc").str()).str(), "too short");
  expect_error(
      TinyModel() + ProtoWriter().Bytes(3, ProtoWriter().Bytes(2, std::string("\xff\x00\x00\x00xyzw", 8)).str()).str(),
      "declares a trie");
  expect_error(ProtoWriter().Float(1, 1.0f).str(), "wire type");
  expect_error(std::string("\x0a\xff\xff\xff\xff\xff\xff\xff\xff\xff\xff\x01", 12), "varint");
}

}  // namespace
}  // namespace stwam
