#include "model/encoders/text_pipeline.h"

#include <algorithm>
#include <cstdint>
#include <stdexcept>
#include <string_view>
#include <utility>

#include "model/io/safetensors.h"

namespace stwam {
namespace {

void AppendUtf8(uint32_t cp, std::string* out) {
  if (cp < 0x80) {
    out->push_back(static_cast<char>(cp));
  } else if (cp < 0x800) {
    out->push_back(static_cast<char>(0xC0 | (cp >> 6)));
    out->push_back(static_cast<char>(0x80 | (cp & 0x3F)));
  } else if (cp < 0x10000) {
    out->push_back(static_cast<char>(0xE0 | (cp >> 12)));
    out->push_back(static_cast<char>(0x80 | ((cp >> 6) & 0x3F)));
    out->push_back(static_cast<char>(0x80 | (cp & 0x3F)));
  } else {
    out->push_back(static_cast<char>(0xF0 | (cp >> 18)));
    out->push_back(static_cast<char>(0x80 | ((cp >> 12) & 0x3F)));
    out->push_back(static_cast<char>(0x80 | ((cp >> 6) & 0x3F)));
    out->push_back(static_cast<char>(0x80 | (cp & 0x3F)));
  }
}

// Decodes one UTF-8 character at s[i]; a malformed byte decodes as itself with length 1 (and
// is never whitespace, so it passes through untouched).
uint32_t DecodeAt(const std::string& s, size_t i, size_t* length) {
  const auto b0 = static_cast<uint8_t>(s[i]);
  auto trail = [&](size_t k) { return i + k < s.size() && (static_cast<uint8_t>(s[i + k]) & 0xC0) == 0x80; };
  *length = 1;
  if (b0 < 0x80) return b0;
  if ((b0 & 0xE0) == 0xC0 && trail(1)) {
    *length = 2;
    return ((b0 & 0x1Fu) << 6) | (static_cast<uint8_t>(s[i + 1]) & 0x3Fu);
  }
  if ((b0 & 0xF0) == 0xE0 && trail(1) && trail(2)) {
    *length = 3;
    return ((b0 & 0x0Fu) << 12) | ((static_cast<uint8_t>(s[i + 1]) & 0x3Fu) << 6) |
           (static_cast<uint8_t>(s[i + 2]) & 0x3Fu);
  }
  if ((b0 & 0xF8) == 0xF0 && trail(1) && trail(2) && trail(3)) {
    *length = 4;
    return ((b0 & 0x07u) << 18) | ((static_cast<uint8_t>(s[i + 1]) & 0x3Fu) << 12) |
           ((static_cast<uint8_t>(s[i + 2]) & 0x3Fu) << 6) | (static_cast<uint8_t>(s[i + 3]) & 0x3Fu);
  }
  return 0xFFFFFFFFu;  // Not a character.
}

// Python's str.isspace().
bool IsPythonSpace(uint32_t c) {
  return (c >= 0x09 && c <= 0x0D) || (c >= 0x1C && c <= 0x20) || c == 0x85 || c == 0xA0 || c == 0x1680 ||
         (c >= 0x2000 && c <= 0x200A) || c == 0x2028 || c == 0x2029 || c == 0x202F || c == 0x205F || c == 0x3000;
}

// Python's html.unescape for numeric references (with its cp1252 and invalid-code-point rules)
// and the most common named ones.
std::string HtmlUnescape(const std::string& s) {
  static const uint32_t kCp1252[32] = {0x20AC, 0x81,   0x201A, 0x0192, 0x201E, 0x2026, 0x2020, 0x2021,
                                       0x02C6, 0x2030, 0x0160, 0x2039, 0x0152, 0x8D,   0x017D, 0x8F,
                                       0x90,   0x2018, 0x2019, 0x201C, 0x201D, 0x2022, 0x2013, 0x2014,
                                       0x02DC, 0x2122, 0x0161, 0x203A, 0x0153, 0x9D,   0x017E, 0x0178};
  // Named references: (name including any ';', replacement). Legacy names also match without ';'.
  static const std::pair<const char*, const char*> kNamed[] = {
      {"amp;", "&"},   {"amp", "&"},   {"lt;", "<"},   {"lt", "<"},           {"gt;", ">"},        {"gt", ">"},
      {"quot;", "\""}, {"quot", "\""}, {"apos;", "'"}, {"nbsp;", "\xc2\xa0"}, {"nbsp", "\xc2\xa0"}};
  auto hex = [](char c) { return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f') || (c >= 'A' && c <= 'F'); };
  std::string out;
  size_t i = 0;
  while (i < s.size()) {
    if (s[i] != '&') {
      out.push_back(s[i++]);
      continue;
    }
    size_t j = i + 1;
    if (j < s.size() && s[j] == '#') {
      const bool is_hex = j + 1 < s.size() && (s[j + 1] == 'x' || s[j + 1] == 'X');
      size_t k = j + (is_hex ? 2 : 1);
      const size_t digits_begin = k;
      uint64_t value = 0;
      while (k < s.size() && (is_hex ? hex(s[k]) : (s[k] >= '0' && s[k] <= '9'))) {
        const char c = s[k];
        const uint64_t d = c <= '9' ? c - '0' : (c | 0x20) - 'a' + 10;
        value = std::min<uint64_t>(value * (is_hex ? 16 : 10) + d, 0x7FFFFFFFull);  // Saturates past U+10FFFF.
        ++k;
      }
      if (k == digits_begin) {  // "&#" or "&#x" without digits: left as is.
        out.push_back(s[i++]);
        continue;
      }
      if (k < s.size() && s[k] == ';') ++k;
      const auto cp = static_cast<uint32_t>(value);
      if (cp == 0) {
        AppendUtf8(0xFFFD, &out);
      } else if (cp == 0x0D) {
        out.push_back('\r');
      } else if (cp >= 0x80 && cp <= 0x9F) {
        AppendUtf8(kCp1252[cp - 0x80], &out);
      } else if ((cp >= 0xD800 && cp <= 0xDFFF) || cp > 0x10FFFF) {
        AppendUtf8(0xFFFD, &out);
      } else if ((cp >= 0x1 && cp <= 0x8) || cp == 0xB || (cp >= 0xE && cp <= 0x1F) || cp == 0x7F ||
                 (cp >= 0xFDD0 && cp <= 0xFDEF) || (cp & 0xFFFE) == 0xFFFE) {
        // Python drops these invalid code points.
      } else {
        AppendUtf8(cp, &out);
      }
      i = k;
      continue;
    }
    // Named: up to 32 characters not in "\t\n\f <&#;", plus an optional ';' (Python's regex).
    size_t k = j;
    while (k < s.size() && k - j < 32 && std::string_view("\t\n\f <&#;").find(s[k]) == std::string_view::npos) ++k;
    if (k == j) {
      out.push_back(s[i++]);
      continue;
    }
    if (k < s.size() && s[k] == ';') ++k;
    const std::string name = s.substr(j, k - j);
    // Exact name first, then the longest known prefix (at least 2 characters), as Python does.
    auto lookup = [](std::string_view key) -> const char* {
      for (const auto& [entity, replacement] : kNamed) {
        if (key == entity) return replacement;
      }
      return nullptr;
    };
    bool matched = false;
    for (size_t len = name.size(); len >= 2 && !matched; --len) {
      if (const char* replacement = lookup(std::string_view(name).substr(0, len))) {
        out += replacement;
        out += name.substr(len);
        matched = true;
      }
    }
    if (!matched) out += "&" + name;
    i = k;
  }
  return out;
}

}  // namespace

std::string CleanPromptWhitespace(const std::string& text) {
  const std::string unescaped = HtmlUnescape(HtmlUnescape(text));
  std::string out;
  bool pending_space = false;
  for (size_t i = 0; i < unescaped.size();) {
    size_t length = 1;
    const uint32_t cp = DecodeAt(unescaped, i, &length);
    if (IsPythonSpace(cp)) {
      pending_space = !out.empty();  // Leading whitespace is dropped, inner runs become one space.
    } else {
      if (pending_space) out.push_back(' ');
      pending_space = false;
      out.append(unescaped, i, length);
    }
    i += length;
  }
  return out;  // A trailing run never gets emitted.
}

TextPipeline::TextPipeline(const TextEncoderConfig& config, SentencePieceTokenizer tokenizer, const TensorMap& weights,
                           const std::string& what, torch::Device device, torch::ScalarType dtype)
    : config_(config), tokenizer_(std::move(tokenizer)), encoder_(config), device_(device) {
  if (config.max_length < 1) {
    throw std::invalid_argument("TextEncoderConfig.max_length must be positive, got " +
                                std::to_string(config.max_length));
  }
  if (tokenizer_.vocab_size() > config.vocab_size) {
    throw std::invalid_argument("tokenizer has " + std::to_string(tokenizer_.vocab_size()) +
                                " pieces but TextEncoderConfig.vocab_size is " + std::to_string(config.vocab_size));
  }
  LoadTextEncoderWeights(*encoder_, weights, what);
  encoder_->to(device, dtype);
  encoder_->eval();
}

TextPipeline TextPipeline::Load(const TextEncoderConfig& config, const std::string& tokenizer_path,
                                const std::string& weights_path, torch::Device device, torch::ScalarType dtype) {
  auto tokenizer = SentencePieceTokenizer::FromFile(tokenizer_path);
  const auto weights = ReadSafetensors(weights_path);
  return TextPipeline(config, std::move(tokenizer), weights.tensors, weights_path, device, dtype);
}

void TextPipeline::To(const torch::Device& device, torch::ScalarType dtype) {
  encoder_->to(device, dtype);
  device_ = device;
}

std::string TextPipeline::Prompt(const std::string& instruction) const {
  static const std::string kField = "{task}";
  std::string prompt;
  const std::string& t = config_.prompt_template;
  size_t pos = 0;
  while (true) {
    const size_t hit = t.find(kField, pos);
    prompt.append(t, pos, hit == std::string::npos ? std::string::npos : hit - pos);
    if (hit == std::string::npos) break;
    prompt += instruction;
    pos = hit + kField.size();
  }
  return CleanPromptWhitespace(prompt);
}

SentencePieceTokenizer::T5Encoding TextPipeline::Tokenize(const std::string& instruction) const {
  return tokenizer_.EncodeForT5(Prompt(instruction), config_.max_length);
}

torch::Tensor TextPipeline::EncodeBatch(const std::vector<std::string>& instructions) const {
  if (instructions.empty()) throw std::invalid_argument("TextPipeline::EncodeBatch: no instructions");
  const auto b = static_cast<int64_t>(instructions.size());
  std::vector<int64_t> ids, mask;
  ids.reserve(b * config_.max_length);
  mask.reserve(b * config_.max_length);
  for (const auto& instruction : instructions) {
    const auto enc = Tokenize(instruction);
    ids.insert(ids.end(), enc.ids.begin(), enc.ids.end());
    mask.insert(mask.end(), enc.attention_mask.begin(), enc.attention_mask.end());
  }
  auto ids_t = torch::tensor(ids, torch::kLong).view({b, config_.max_length}).to(device_);
  auto mask_t = torch::tensor(mask, torch::kLong).view({b, config_.max_length}).to(device_);
  torch::NoGradGuard no_grad;
  return encoder_.ptr()->EncodeContext(ids_t, mask_t).first;
}

torch::Tensor TextPipeline::Encode(const std::string& instruction) const { return EncodeBatch({instruction})[0]; }

}  // namespace stwam
