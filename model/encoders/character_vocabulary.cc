#include "model/encoders/character_vocabulary.h"

#include <cstdint>
#include <cstring>
#include <stdexcept>

namespace stwam {

namespace {

// Minimal protobuf wire-format writer: just the field kinds ModelProto needs.
class ProtoWriter {
 public:
  void Varint(int field, int64_t value) {
    Key(field, 0);
    RawVarint(static_cast<uint64_t>(value));
  }
  void Float(int field, float value) {
    Key(field, 5);
    uint32_t bits;
    std::memcpy(&bits, &value, 4);
    for (int i = 0; i < 4; ++i) out_.push_back(static_cast<char>((bits >> (8 * i)) & 0xff));
  }
  void Bytes(int field, const std::string& bytes) {
    Key(field, 2);
    RawVarint(bytes.size());
    out_ += bytes;
  }
  const std::string& str() const { return out_; }

 private:
  void Key(int field, int wire_type) { RawVarint((static_cast<uint64_t>(field) << 3) | wire_type); }
  void RawVarint(uint64_t v) {
    while (v >= 0x80) {
      out_.push_back(static_cast<char>((v & 0x7f) | 0x80));
      v >>= 7;
    }
    out_.push_back(static_cast<char>(v));
  }
  std::string out_;
};

enum PieceType { kNormal = 1, kUnknown = 2, kControl = 3, kUnused = 5 };

std::string Piece(const std::string& text, float score, PieceType type) {
  ProtoWriter w;
  w.Bytes(1, text);
  w.Float(2, score);
  w.Varint(3, type);
  return w.str();
}

}  // namespace

std::string CharacterLevelSentencePieceModel(int vocab_size) {
  if (vocab_size < 100) throw std::invalid_argument("character vocabulary needs vocab_size >= 100");
  ProtoWriter model;
  int count = 0;
  auto add = [&](const std::string& text, float score, PieceType type) {
    model.Bytes(1, Piece(text, score, type));
    ++count;
  };
  add("<pad>", 0, kControl);
  add("</s>", 0, kControl);
  add("<unk>", 0, kUnknown);
  add("\xe2\x96\x81", -1.0f, kNormal);  // U+2581, sentencepiece's whitespace marker.
  for (int c = 33; c < 127; ++c) add(std::string(1, static_cast<char>(c)), -2.0f, kNormal);
  while (count < vocab_size) add("<unused_" + std::to_string(count) + ">", 0, kUnused);

  ProtoWriter trainer;
  trainer.Varint(3, 1);  // model_type = UNIGRAM
  trainer.Varint(4, vocab_size);
  trainer.Varint(40, 2);   // unk_id
  trainer.Varint(41, -1);  // bos_id (none)
  trainer.Varint(42, 1);   // eos_id
  trainer.Varint(43, 0);   // pad_id
  model.Bytes(2, trainer.str());

  ProtoWriter normalizer;
  normalizer.Bytes(1, "identity");
  normalizer.Varint(3, 1);  // add_dummy_prefix
  normalizer.Varint(4, 1);  // remove_extra_whitespaces
  normalizer.Varint(5, 1);  // escape_whitespaces
  model.Bytes(3, normalizer.str());
  return model.str();
}

}  // namespace stwam
