// Byte-level BPE as the Hugging Face `tokenizers` library runs it for GPT-2-style tokenizer.json files.
#include "model/encoders/bpe_tokenizer.h"

#define PCRE2_CODE_UNIT_WIDTH 8
#include <pcre2.h>
#include <unicode/unorm2.h>
#include <unicode/ustring.h>

#include <algorithm>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>
#include <unordered_map>
#include <utility>

namespace stwam {

namespace {

// GPT-2's ByteLevel pre-tokenizer regex (used when a ByteLevel pre-tokenizer has use_regex = true).
constexpr const char* kGpt2Pattern = R"('s|'t|'re|'ve|'m|'ll|'d| ?\p{L}+| ?\p{N}+| ?[^\s\p{L}\p{N}]+|\s+(?!\S)|\s+)";

void AppendUtf8(uint32_t cp, std::string& out) {
  if (cp < 0x80) {
    out += static_cast<char>(cp);
  } else if (cp < 0x800) {
    out += static_cast<char>(0xC0 | (cp >> 6));
    out += static_cast<char>(0x80 | (cp & 0x3F));
  } else {
    out += static_cast<char>(0xE0 | (cp >> 12));
    out += static_cast<char>(0x80 | ((cp >> 6) & 0x3F));
    out += static_cast<char>(0x80 | (cp & 0x3F));
  }
}

// GPT-2's reversible byte -> printable code point table: printable Latin-1 bytes map to
// themselves, the other 68 bytes to U+0100 onwards in byte order.
std::vector<std::string> ByteSymbols() {
  std::vector<std::string> table(256);
  uint32_t next = 256;
  for (uint32_t b = 0; b < 256; ++b) {
    const bool printable = (b >= 33 && b <= 126) || (b >= 161 && b <= 172) || (b >= 174);
    AppendUtf8(printable ? b : next++, table[b]);
  }
  return table;
}

// Byte length of the UTF-8 sequence starting with `lead` (the input has been validated).
size_t Utf8Length(unsigned char lead) {
  if (lead < 0x80) return 1;
  if ((lead >> 5) == 0x6) return 2;
  if ((lead >> 4) == 0xE) return 3;
  return 4;
}

struct Regex {
  pcre2_code* code = nullptr;
  ~Regex() {
    if (code) pcre2_code_free(code);
  }
};

}  // namespace

struct BpeTokenizer::Impl {
  std::string json;
  std::unordered_map<std::string, int64_t> vocab;
  std::unordered_map<std::string, int> merge_rank;     // "left right" -> rank.
  std::vector<std::pair<std::string, int64_t>> added;  // Longest first.
  std::unordered_map<std::string, int64_t> added_ids;
  bool nfc = false;
  bool add_prefix_space = false;
  std::unique_ptr<Regex> regex;  // Null: the whole segment is one piece.
  std::vector<std::string> byte_symbols = ByteSymbols();
  int64_t size = 0;

  std::string Normalize(const std::string& text) const;
  void Pieces(const std::string& text, std::vector<std::string>& out) const;
  void EncodeWord(const std::string& piece, std::vector<int64_t>& out) const;
  void EncodeSegment(const std::string& segment, std::vector<int64_t>& out) const;
};

std::string BpeTokenizer::Impl::Normalize(const std::string& text) const {
  // ICU both validates the UTF-8 (PCRE2 requires valid input) and composes to NFC.
  UErrorCode status = U_ZERO_ERROR;
  int32_t len16 = 0;
  u_strFromUTF8(nullptr, 0, &len16, text.data(), static_cast<int32_t>(text.size()), &status);
  if (status != U_BUFFER_OVERFLOW_ERROR && U_FAILURE(status)) throw std::invalid_argument("text is not valid UTF-8");
  status = U_ZERO_ERROR;
  std::vector<UChar> utf16(static_cast<size_t>(len16) + 1);
  u_strFromUTF8(utf16.data(), len16 + 1, nullptr, text.data(), static_cast<int32_t>(text.size()), &status);
  if (U_FAILURE(status)) throw std::invalid_argument("text is not valid UTF-8");
  if (!nfc) return text;
  const UNormalizer2* norm = unorm2_getNFCInstance(&status);
  if (U_FAILURE(status)) throw std::runtime_error("ICU has no NFC normalizer");
  if (unorm2_isNormalized(norm, utf16.data(), len16, &status) && U_SUCCESS(status)) return text;
  status = U_ZERO_ERROR;
  const int32_t cap = 3 * len16 + 16;  // NFC never grows a string more than 3x.
  std::vector<UChar> normalized(static_cast<size_t>(cap));
  const int32_t n = unorm2_normalize(norm, utf16.data(), len16, normalized.data(), cap, &status);
  if (U_FAILURE(status)) throw std::runtime_error("NFC normalization failed");
  int32_t len8 = 0;
  status = U_ZERO_ERROR;
  u_strToUTF8(nullptr, 0, &len8, normalized.data(), n, &status);
  status = U_ZERO_ERROR;
  std::string out(static_cast<size_t>(len8), '\0');
  u_strToUTF8(out.data(), len8, nullptr, normalized.data(), n, &status);
  if (U_FAILURE(status)) throw std::runtime_error("NFC normalization failed");
  return out;
}

// The "Isolated" split: every regex match is a piece and so is every gap between matches.
void BpeTokenizer::Impl::Pieces(const std::string& text, std::vector<std::string>& out) const {
  if (!regex) {
    if (!text.empty()) out.push_back(text);
    return;
  }
  pcre2_match_data* md = pcre2_match_data_create_from_pattern(regex->code, nullptr);
  const auto* subject = reinterpret_cast<PCRE2_SPTR>(text.data());
  size_t pos = 0, last = 0;
  while (pos < text.size()) {
    const int rc = pcre2_match(regex->code, subject, text.size(), pos, PCRE2_NO_UTF_CHECK, md, nullptr);
    if (rc == PCRE2_ERROR_NOMATCH) break;
    if (rc < 0) {
      pcre2_match_data_free(md);
      throw std::runtime_error("pre-tokenizer regex failed with PCRE2 error " + std::to_string(rc));
    }
    const PCRE2_SIZE* ov = pcre2_get_ovector_pointer(md);
    const size_t start = ov[0], end = ov[1];
    if (start > last) out.push_back(text.substr(last, start - last));
    if (end > start) {
      out.push_back(text.substr(start, end - start));
      pos = last = end;
    } else {  // An empty match: step over one character.
      pos = start + Utf8Length(static_cast<unsigned char>(text[start]));
      last = start;
    }
  }
  pcre2_match_data_free(md);
  if (last < text.size()) out.push_back(text.substr(last));
}

void BpeTokenizer::Impl::EncodeWord(const std::string& piece, std::vector<int64_t>& out) const {
  std::vector<std::string> symbols;
  symbols.reserve(piece.size());
  for (unsigned char b : piece) symbols.push_back(byte_symbols[b]);
  // Repeatedly merge the lowest-ranked adjacent pair (all its occurrences, left to right).
  while (symbols.size() > 1) {
    int best = std::numeric_limits<int>::max();
    std::string best_left, best_right;
    for (size_t i = 0; i + 1 < symbols.size(); ++i) {
      auto it = merge_rank.find(symbols[i] + " " + symbols[i + 1]);
      if (it != merge_rank.end() && it->second < best) {
        best = it->second;
        best_left = symbols[i];
        best_right = symbols[i + 1];
      }
    }
    if (best == std::numeric_limits<int>::max()) break;
    std::vector<std::string> merged;
    merged.reserve(symbols.size());
    for (size_t i = 0; i < symbols.size(); ++i) {
      if (i + 1 < symbols.size() && symbols[i] == best_left && symbols[i + 1] == best_right) {
        merged.push_back(best_left + best_right);
        ++i;
      } else {
        merged.push_back(symbols[i]);
      }
    }
    symbols.swap(merged);
  }
  for (const auto& s : symbols) {
    auto it = vocab.find(s);
    if (it == vocab.end()) throw std::invalid_argument("BPE symbol '" + s + "' is not in the vocabulary");
    out.push_back(it->second);
  }
}

void BpeTokenizer::Impl::EncodeSegment(const std::string& segment, std::vector<int64_t>& out) const {
  if (segment.empty()) return;
  std::string text = Normalize(segment);
  if (add_prefix_space && !text.empty() && text[0] != ' ') text.insert(text.begin(), ' ');
  std::vector<std::string> pieces;
  Pieces(text, pieces);
  for (const auto& p : pieces) EncodeWord(p, out);
}

BpeTokenizer::BpeTokenizer(std::shared_ptr<const Impl> impl) : impl_(std::move(impl)) {}

BpeTokenizer BpeTokenizer::FromJson(const std::string& json_text, const std::string& what) {
  auto fail = [&what](const std::string& msg) { return std::invalid_argument(what + ": " + msg); };
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(json_text);
  } catch (const std::exception& e) {
    throw fail(std::string("not valid JSON: ") + e.what());
  }
  auto impl = std::make_shared<Impl>();
  impl->json = json_text;
  try {
    const auto& model = j.at("model");
    if (model.value("type", std::string("BPE")) != "BPE") throw fail("model.type must be BPE");
    for (auto it = model.at("vocab").begin(); it != model.at("vocab").end(); ++it) {
      impl->vocab[it.key()] = it.value().get<int64_t>();
      impl->size = std::max(impl->size, it.value().get<int64_t>() + 1);
    }
    int rank = 0;
    for (const auto& m : model.at("merges")) {
      std::string key;
      if (m.is_string()) {
        key = m.get<std::string>();
      } else if (m.is_array() && m.size() == 2) {
        key = m[0].get<std::string>() + " " + m[1].get<std::string>();
      } else {
        throw fail("model.merges entry " + std::to_string(rank) + " is neither \"a b\" nor [a, b]");
      }
      impl->merge_rank.emplace(key, rank++);
    }
    if (j.contains("added_tokens") && j["added_tokens"].is_array()) {
      for (const auto& t : j["added_tokens"]) {
        const std::string content = t.at("content").get<std::string>();
        const int64_t id = t.at("id").get<int64_t>();
        if (content.empty()) throw fail("an added token is empty");
        impl->added.emplace_back(content, id);
        impl->added_ids[content] = id;
        impl->size = std::max(impl->size, id + 1);
      }
    }
    std::stable_sort(impl->added.begin(), impl->added.end(),
                     [](const auto& a, const auto& b) { return a.first.size() > b.first.size(); });

    const auto& normalizer = j.value("normalizer", nlohmann::json());
    if (!normalizer.is_null()) {
      const std::string type = normalizer.value("type", std::string());
      if (type == "NFC") {
        impl->nfc = true;
      } else {
        throw fail("normalizer type '" + type + "' is not supported (null or NFC)");
      }
    }

    std::vector<nlohmann::json> pre;
    const auto& p = j.value("pre_tokenizer", nlohmann::json());
    if (!p.is_null()) {
      if (p.value("type", std::string()) == "Sequence") {
        for (const auto& s : p.at("pretokenizers")) pre.push_back(s);
      } else {
        pre.push_back(p);
      }
    }
    std::string pattern;
    bool byte_level = false;
    for (const auto& s : pre) {
      const std::string type = s.value("type", std::string());
      if (type == "Split") {
        if (!pattern.empty()) throw fail("only one regex pre-tokenizer is supported");
        if (!s.at("pattern").contains("Regex")) throw fail("Split pre-tokenizer needs a Regex pattern");
        if (s.value("behavior", std::string()) != "Isolated" || s.value("invert", false)) {
          throw fail("Split pre-tokenizer must use behavior Isolated without invert");
        }
        pattern = s.at("pattern").at("Regex").get<std::string>();
      } else if (type == "ByteLevel") {
        byte_level = true;
        impl->add_prefix_space = s.value("add_prefix_space", false);
        if (s.value("use_regex", true)) {
          if (!pattern.empty()) throw fail("only one regex pre-tokenizer is supported");
          pattern = kGpt2Pattern;
        }
      } else {
        throw fail("pre_tokenizer type '" + type + "' is not supported (Split, ByteLevel, Sequence)");
      }
    }
    if (!byte_level) throw fail("only byte-level BPE is supported (no ByteLevel pre-tokenizer found)");
    if (!pattern.empty()) {
      int error = 0;
      PCRE2_SIZE offset = 0;
      impl->regex = std::make_unique<Regex>();
      impl->regex->code = pcre2_compile(reinterpret_cast<PCRE2_SPTR>(pattern.data()), pattern.size(),
                                        PCRE2_UTF | PCRE2_UCP, &error, &offset, nullptr);
      if (!impl->regex->code) {
        PCRE2_UCHAR message[256];
        pcre2_get_error_message(error, message, sizeof(message));
        throw fail("pre-tokenizer regex does not compile at offset " + std::to_string(offset) + ": " +
                   reinterpret_cast<const char*>(message));
      }
      pcre2_jit_compile(impl->regex->code, PCRE2_JIT_COMPLETE);  // Optional speed-up; falls back silently.
    }
  } catch (const nlohmann::json::exception& e) {
    throw fail(std::string("malformed tokenizer.json: ") + e.what());
  }
  for (const auto& s : impl->byte_symbols) {
    if (!impl->vocab.count(s)) throw fail("the vocabulary lacks the byte symbol '" + s + "'");
  }
  return BpeTokenizer(std::move(impl));
}

BpeTokenizer BpeTokenizer::FromFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::invalid_argument("cannot open tokenizer " + path);
  std::stringstream buffer;
  buffer << in.rdbuf();
  return FromJson(buffer.str(), path);
}

std::vector<int64_t> BpeTokenizer::Encode(const std::string& text) const {
  std::vector<int64_t> out;
  size_t start = 0, i = 0;
  while (i < text.size()) {
    const std::pair<std::string, int64_t>* hit = nullptr;
    for (const auto& a : impl_->added) {  // Longest first, so the first hit is the longest.
      if (text.compare(i, a.first.size(), a.first) == 0) {
        hit = &a;
        break;
      }
    }
    if (!hit) {
      ++i;
      continue;
    }
    impl_->EncodeSegment(text.substr(start, i - start), out);
    out.push_back(hit->second);
    i += hit->first.size();
    start = i;
  }
  impl_->EncodeSegment(text.substr(start), out);
  return out;
}

int64_t BpeTokenizer::TokenId(const std::string& token) const {
  auto a = impl_->added_ids.find(token);
  if (a != impl_->added_ids.end()) return a->second;
  auto v = impl_->vocab.find(token);
  return v == impl_->vocab.end() ? -1 : v->second;
}

int64_t BpeTokenizer::vocab_size() const { return impl_->size; }

const std::string& BpeTokenizer::json() const { return impl_->json; }

std::string ByteLevelTestTokenizerJson() {
  const auto symbols = ByteSymbols();
  nlohmann::ordered_json vocab = nlohmann::ordered_json::object();
  for (int b = 0; b < 256; ++b) vocab[symbols[static_cast<size_t>(b)]] = b;
  const std::vector<std::string> specials = {"<|endoftext|>",    "<|im_start|>",   "<|im_end|>",
                                             "<|vision_start|>", "<|vision_end|>", "<|image_pad|>"};
  const std::vector<std::pair<std::string, std::string>> merges = {{"Ġ", "t"}, {"h", "e"}, {"Ġt", "he"}, {"i", "n"},
                                                                   {"Ġ", "a"}, {"e", "r"}, {"o", "n"},   {"Ġ", "s"},
                                                                   {"r", "e"}, {"Ġ", "p"}};
  int64_t id = 256 + static_cast<int64_t>(specials.size());
  nlohmann::ordered_json merge_list = nlohmann::ordered_json::array();
  for (const auto& [a, b] : merges) {
    vocab[a + b] = id++;
    merge_list.push_back(a + " " + b);
  }
  nlohmann::ordered_json added = nlohmann::ordered_json::array();
  for (size_t i = 0; i < specials.size(); ++i) {
    added.push_back({{"id", 256 + static_cast<int64_t>(i)},
                     {"content", specials[i]},
                     {"single_word", false},
                     {"lstrip", false},
                     {"rstrip", false},
                     {"normalized", false},
                     {"special", true}});
  }
  const std::string qwen_pattern =
      R"((?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+)";
  nlohmann::ordered_json j = {
      {"version", "1.0"},
      {"added_tokens", added},
      {"normalizer", {{"type", "NFC"}}},
      {"pre_tokenizer",
       {{"type", "Sequence"},
        {"pretokenizers",
         {{{"type", "Split"}, {"pattern", {{"Regex", qwen_pattern}}}, {"behavior", "Isolated"}, {"invert", false}},
          {{"type", "ByteLevel"}, {"add_prefix_space", false}, {"trim_offsets", false}, {"use_regex", false}}}}}},
      {"decoder", {{"type", "ByteLevel"}}},
      {"model", {{"type", "BPE"}, {"vocab", vocab}, {"merges", merge_list}}}};
  return j.dump(1);
}

}  // namespace stwam
