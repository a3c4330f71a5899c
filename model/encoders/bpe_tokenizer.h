// A byte-level BPE tokenizer reading Hugging Face `tokenizer.json` files (GPT-2 / Qwen family):
// added tokens are split off first, then each remaining segment is NFC-normalised (when the file
// asks for it), cut by the pre-tokenizer regex (PCRE2, UTF + UCP, so look-aheads such as
// Qwen's `\s+(?!\S)` work), mapped byte-wise to the GPT-2 printable alphabet and merged by rank.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

namespace stwam {

class BpeTokenizer {
 public:
  // Parses a tokenizer.json document. Supported: model BPE (merges as "a b" strings or [a, b]
  // pairs), normalizer null/NFC, pre_tokenizer Split(Regex, Isolated) and ByteLevel (alone or in a
  // Sequence). Throws std::invalid_argument naming `what` and the unsupported or malformed field.
  static BpeTokenizer FromJson(const std::string& json_text, const std::string& what);
  // Reads `path` and parses it; throws std::invalid_argument if it cannot be read or parsed.
  static BpeTokenizer FromFile(const std::string& path);

  // Token ids of `text` (UTF-8), added/special tokens recognised wherever they occur, no special
  // tokens added around it. Thread-safe (the tokenizer is immutable). Throws std::invalid_argument
  // for invalid UTF-8 and for a piece the vocabulary cannot express (a broken vocabulary).
  std::vector<int64_t> Encode(const std::string& text) const;

  // The id of a vocabulary entry or added token (exact string, e.g. "<|image_pad|>"), or -1.
  int64_t TokenId(const std::string& token) const;
  // Vocabulary plus added tokens (the highest id + 1).
  int64_t vocab_size() const;
  // The tokenizer.json text this tokenizer was built from (what a model directory stores).
  const std::string& json() const;

 private:
  struct Impl;
  explicit BpeTokenizer(std::shared_ptr<const Impl> impl);
  std::shared_ptr<const Impl> impl_;  // Immutable, shared by copies.
};

// A tokenizer.json for random test models: the 256 byte symbols (ids 0-255, in byte order), a few
// merges of common ASCII pairs, and Qwen's chat/vision special tokens from id 256 on
// (<|endoftext|>, <|im_start|>, <|im_end|>, <|vision_start|>, <|vision_end|>, <|image_pad|>), with
// Qwen3's normalizer and pre-tokenizer. Ids stay below 272.
std::string ByteLevelTestTokenizerJson();

}  // namespace stwam
