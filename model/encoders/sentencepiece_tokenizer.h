// A native reader and encoder for sentencepiece `.model` files (umT5's `spiece.model`).
//
// libsentencepiece cannot be linked into the model library: it exports its own protobuf-lite,
// which interposes the libprotobuf symbols LibTorch uses and crashes the process at start-up.
// This class parses the serialized ModelProto itself and reproduces sentencepiece 0.1.97's
// encoder: the precompiled-charsmap normaliser, whitespace handling, user-defined symbols,
// unigram Viterbi (and BPE) segmentation, unknown-piece merging and byte fallback.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

namespace stwam {

class SentencePieceTokenizer {
 public:
  enum class ModelType { kUnigram = 1, kBpe = 2 };

  // Ids, attention mask (1 = real token) and real length of one prompt, padded to max_length.
  struct T5Encoding {
    std::vector<int64_t> ids;
    std::vector<int64_t> attention_mask;
    int length = 0;  // Number of real tokens, eos included.
  };

  // Reads and validates the model at `path`. Throws std::invalid_argument naming the file and
  // the problem (unreadable, truncated, malformed wire data, inconsistent pieces, unsupported
  // model type); never reads out of bounds.
  static SentencePieceTokenizer FromFile(const std::string& path);

  // Same, from serialized bytes already in memory; `what` names the source in errors.
  static SentencePieceTokenizer FromSerialized(const std::string& bytes, const std::string& what);

  // Ids of `text` (UTF-8; invalid bytes become U+FFFD, as in sentencepiece), without bos/eos.
  // Thread-safe: the tokenizer is immutable. Throws std::invalid_argument only for a model whose
  // charsmap turns out to be corrupt at a place load-time checks could not reach.
  std::vector<int> Encode(const std::string& text) const;

  // The normalised form of `text` that the segmenter sees (spaces escaped as U+2581).
  std::string Normalize(const std::string& text) const;

  // What the Hugging Face T5 tokenizer returns with add_special_tokens=True,
  // padding='max_length', truncation=True: Encode(text) cut to max_length - 1 ids, then eos, then
  // pad ids up to max_length. Throws std::invalid_argument if max_length < 1 or the model has no
  // eos or pad piece.
  T5Encoding EncodeForT5(const std::string& text, int max_length) const;

  int vocab_size() const;
  ModelType model_type() const;
  // Special ids as sentencepiece reports them: the id of the trainer spec's unk/bos/eos/pad piece
  // when that piece has the UNKNOWN (unk) or CONTROL (others) type, else -1.
  int unk_id() const;
  int bos_id() const;
  int eos_id() const;
  int pad_id() const;
  bool byte_fallback() const;

  // The piece string of `id`; throws std::out_of_range for an id outside [0, vocab_size()).
  const std::string& IdToPiece(int id) const;
  // The id of `piece`, or unk_id() when it is not in the vocabulary.
  int PieceToId(const std::string& piece) const;

 private:
  struct Model;
  explicit SentencePieceTokenizer(std::shared_ptr<const Model> model);

  std::shared_ptr<const Model> model_;  // Immutable, so copies share it safely.
};

}  // namespace stwam
