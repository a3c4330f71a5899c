#include "model/encoders/sentencepiece_tokenizer.h"

#include <algorithm>
#include <cfloat>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <queue>
#include <sstream>
#include <stdexcept>
#include <string_view>
#include <unordered_map>
#include <unordered_set>
#include <utility>

#include "absl/strings/match.h"

namespace stwam {
namespace {

// ---------------------------------------------------------------------------------------------
// Protobuf wire format (only what ModelProto needs). Every read is bounds-checked.

enum WireType { kVarint = 0, kFixed64 = 1, kLengthDelimited = 2, kStartGroup = 3, kEndGroup = 4, kFixed32 = 5 };

class WireReader {
 public:
  // `base` is the offset of `data` in the whole file, so errors point at the right byte.
  WireReader(std::string_view data, size_t base, const std::string& what, const std::string& message)
      : data_(data), base_(base), what_(what), message_(message) {}

  bool Done() const { return pos_ >= data_.size(); }

  void ReadTag(uint32_t* field, int* wire_type) {
    const size_t at = pos_;
    const uint64_t tag = ReadVarint();
    *field = static_cast<uint32_t>(tag >> 3);
    *wire_type = static_cast<int>(tag & 7);
    if (*field == 0 || (tag >> 3) > 0x1FFFFFFF) Fail(at, "invalid field number " + std::to_string(tag >> 3));
  }

  uint64_t ReadVarint() {
    const size_t at = pos_;
    uint64_t value = 0;
    for (int shift = 0; shift < 70; shift += 7) {
      if (pos_ >= data_.size()) Fail(at, "truncated varint");
      const uint8_t byte = static_cast<uint8_t>(data_[pos_++]);
      if (shift == 63 && byte > 1) Fail(at, "varint longer than 64 bits");
      value |= static_cast<uint64_t>(byte & 0x7F) << shift;
      if ((byte & 0x80) == 0) return value;
    }
    Fail(at, "varint longer than 10 bytes");
    return 0;
  }

  uint32_t ReadFixed32() {
    if (data_.size() - pos_ < 4) Fail(pos_, "truncated 32-bit field");
    uint32_t value = 0;
    for (int i = 3; i >= 0; --i) value = (value << 8) | static_cast<uint8_t>(data_[pos_ + i]);
    pos_ += 4;
    return value;
  }

  std::string_view ReadBytes(size_t* offset) {
    const size_t at = pos_;
    const uint64_t length = ReadVarint();
    if (length > data_.size() - pos_) {
      Fail(at, "truncated length-delimited field (needs " + std::to_string(length) + " bytes, " +
                   std::to_string(data_.size() - pos_) + " left)");
    }
    *offset = base_ + pos_;
    std::string_view bytes = data_.substr(pos_, static_cast<size_t>(length));
    pos_ += static_cast<size_t>(length);
    return bytes;
  }

  void Skip(uint32_t field, int wire_type) {
    size_t offset = 0;
    switch (wire_type) {
      case kVarint:
        ReadVarint();
        break;
      case kFixed64:
        if (data_.size() - pos_ < 8) Fail(pos_, "truncated 64-bit field");
        pos_ += 8;
        break;
      case kLengthDelimited:
        ReadBytes(&offset);
        break;
      case kFixed32:
        ReadFixed32();
        break;
      default:
        // Groups are deprecated and never used by sentencepiece; anything else is not protobuf.
        Fail(pos_, "unsupported wire type " + std::to_string(wire_type) + " for field " + std::to_string(field));
    }
  }

  // Checks that a known field arrived with the wire type its declaration implies.
  void Expect(uint32_t field, int wire_type, int expected) {
    if (wire_type != expected) {
      Fail(pos_, "field " + std::to_string(field) + " has wire type " + std::to_string(wire_type) + ", expected " +
                     std::to_string(expected));
    }
  }

  [[noreturn]] void Fail(size_t at, const std::string& problem) const {
    throw std::invalid_argument("sentencepiece model " + what_ + ": " + problem + " in " + message_ +
                                " at byte offset " + std::to_string(base_ + at));
  }

 private:
  std::string_view data_;
  size_t pos_ = 0;
  size_t base_;
  const std::string& what_;
  std::string message_;
};

// Piece types of ModelProto.SentencePiece.Type.
enum PieceType { kNormal = 1, kUnknown = 2, kControl = 3, kUserDefined = 4, kUnused = 5, kByte = 6 };

struct PieceProto {
  std::string piece;
  float score = 0.0f;
  int type = kNormal;
};

struct TrainerSpecProto {
  int model_type = 1;
  bool treat_whitespace_as_suffix = false;
  bool byte_fallback = false;
  std::string unk_piece = "<unk>", bos_piece = "<s>", eos_piece = "</s>", pad_piece = "<pad>";
};

struct NormalizerSpecProto {
  std::string name;
  std::string precompiled_charsmap;
  bool add_dummy_prefix = true;
  bool remove_extra_whitespaces = true;
  bool escape_whitespaces = true;
};

struct ModelProto {
  std::vector<PieceProto> pieces;
  TrainerSpecProto trainer_spec;
  NormalizerSpecProto normalizer_spec;
};

bool ReadBool(WireReader& r) { return r.ReadVarint() != 0; }

float ReadFloat(WireReader& r) {
  const uint32_t bits = r.ReadFixed32();
  float value;
  std::memcpy(&value, &bits, sizeof(value));
  return value;
}

// int32 fields are sign-extended to 64 bits on the wire.
int32_t ReadInt32(WireReader& r) { return static_cast<int32_t>(static_cast<uint32_t>(r.ReadVarint())); }

void ParsePiece(std::string_view data, size_t base, const std::string& what, int index, PieceProto* piece) {
  WireReader r(data, base, what, "pieces[" + std::to_string(index) + "]");
  while (!r.Done()) {
    uint32_t field;
    int wire;
    r.ReadTag(&field, &wire);
    size_t offset;
    switch (field) {
      case 1:
        r.Expect(field, wire, kLengthDelimited);
        piece->piece = std::string(r.ReadBytes(&offset));
        break;
      case 2:
        r.Expect(field, wire, kFixed32);
        piece->score = ReadFloat(r);
        break;
      case 3: {
        r.Expect(field, wire, kVarint);
        const int32_t type = ReadInt32(r);
        if (type < kNormal || type > kByte) r.Fail(0, "unknown piece type " + std::to_string(type));
        piece->type = type;
        break;
      }
      default:
        r.Skip(field, wire);
    }
  }
}

void ParseTrainerSpec(std::string_view data, size_t base, const std::string& what, TrainerSpecProto* spec) {
  WireReader r(data, base, what, "trainer_spec");
  while (!r.Done()) {
    uint32_t field;
    int wire;
    r.ReadTag(&field, &wire);
    size_t offset;
    switch (field) {
      case 3:
        r.Expect(field, wire, kVarint);
        spec->model_type = ReadInt32(r);
        break;
      case 24:
        r.Expect(field, wire, kVarint);
        spec->treat_whitespace_as_suffix = ReadBool(r);
        break;
      case 35:
        r.Expect(field, wire, kVarint);
        spec->byte_fallback = ReadBool(r);
        break;
      case 45:
      case 46:
      case 47:
      case 48: {
        r.Expect(field, wire, kLengthDelimited);
        std::string value(r.ReadBytes(&offset));
        std::string* target = field == 45   ? &spec->unk_piece
                              : field == 46 ? &spec->bos_piece
                              : field == 47 ? &spec->eos_piece
                                            : &spec->pad_piece;
        // sentencepiece falls back to the default piece when the field is set but empty.
        if (!value.empty()) *target = std::move(value);
        break;
      }
      default:
        // The numeric unk/bos/eos/pad ids (40-43) only steer training; at encode time
        // sentencepiece resolves the special ids from the piece strings, and so does this code.
        r.Skip(field, wire);
    }
  }
}

void ParseNormalizerSpec(std::string_view data, size_t base, const std::string& what, NormalizerSpecProto* spec) {
  WireReader r(data, base, what, "normalizer_spec");
  while (!r.Done()) {
    uint32_t field;
    int wire;
    r.ReadTag(&field, &wire);
    size_t offset;
    switch (field) {
      case 1:
        r.Expect(field, wire, kLengthDelimited);
        spec->name = std::string(r.ReadBytes(&offset));
        break;
      case 2:
        r.Expect(field, wire, kLengthDelimited);
        spec->precompiled_charsmap = std::string(r.ReadBytes(&offset));
        break;
      case 3:
        r.Expect(field, wire, kVarint);
        spec->add_dummy_prefix = ReadBool(r);
        break;
      case 4:
        r.Expect(field, wire, kVarint);
        spec->remove_extra_whitespaces = ReadBool(r);
        break;
      case 5:
        r.Expect(field, wire, kVarint);
        spec->escape_whitespaces = ReadBool(r);
        break;
      default:
        r.Skip(field, wire);
    }
  }
}

ModelProto ParseModelProto(std::string_view data, const std::string& what) {
  ModelProto model;
  WireReader r(data, 0, what, "ModelProto");
  while (!r.Done()) {
    uint32_t field;
    int wire;
    r.ReadTag(&field, &wire);
    size_t offset = 0;
    switch (field) {
      case 1: {
        r.Expect(field, wire, kLengthDelimited);
        std::string_view bytes = r.ReadBytes(&offset);
        model.pieces.emplace_back();
        ParsePiece(bytes, offset, what, static_cast<int>(model.pieces.size()) - 1, &model.pieces.back());
        break;
      }
      case 2: {
        r.Expect(field, wire, kLengthDelimited);
        std::string_view bytes = r.ReadBytes(&offset);
        ParseTrainerSpec(bytes, offset, what, &model.trainer_spec);  // Repeated occurrences merge.
        break;
      }
      case 3: {
        r.Expect(field, wire, kLengthDelimited);
        std::string_view bytes = r.ReadBytes(&offset);
        ParseNormalizerSpec(bytes, offset, what, &model.normalizer_spec);
        break;
      }
      default:
        // self_test_data (4) and denormalizer_spec (5) play no part in encoding.
        r.Skip(field, wire);
    }
  }
  return model;
}

// ---------------------------------------------------------------------------------------------
// UTF-8 helpers with sentencepiece's exact semantics.

constexpr std::string_view kSpaceSymbol = "\xe2\x96\x81";      // U+2581, the escaped space.
constexpr std::string_view kReplacementChar = "\xef\xbf\xbd";  // U+FFFD.

// Byte length of the UTF-8 sequence a lead byte announces (no validation), as OneCharLen.
size_t OneCharLen(const char* s) { return "\1\1\1\1\1\1\1\1\1\1\1\1\2\2\3\4"[(static_cast<uint8_t>(*s)) >> 4]; }

bool IsTrailByte(char c) { return static_cast<signed char>(c) < -0x40; }

bool IsValidCodepoint(uint32_t c) { return c < 0xD800 || (c >= 0xE000 && c <= 0x10FFFF); }

// True when `input` starts with a well-formed UTF-8 character (a literal U+FFFD counts as
// well-formed); *length gets its byte length, or 1 for a malformed byte.
bool DecodeUtf8Prefix(std::string_view input, size_t* length) {
  const auto* b = reinterpret_cast<const uint8_t*>(input.data());
  const size_t n = input.size();
  uint32_t cp = 0xFFFD;
  *length = 1;
  if (b[0] < 0x80) {
    return true;
  } else if (n >= 2 && (b[0] & 0xE0) == 0xC0) {
    const uint32_t c = ((b[0] & 0x1Fu) << 6) | (b[1] & 0x3Fu);
    if (IsTrailByte(input[1]) && c >= 0x80 && IsValidCodepoint(c)) *length = 2, cp = c;
  } else if (n >= 3 && (b[0] & 0xF0) == 0xE0) {
    const uint32_t c = ((b[0] & 0x0Fu) << 12) | ((b[1] & 0x3Fu) << 6) | (b[2] & 0x3Fu);
    if (IsTrailByte(input[1]) && IsTrailByte(input[2]) && c >= 0x800 && IsValidCodepoint(c)) *length = 3, cp = c;
  } else if (n >= 4 && (b[0] & 0xF8) == 0xF0) {
    const uint32_t c = ((b[0] & 0x07u) << 18) | ((b[1] & 0x3Fu) << 12) | ((b[2] & 0x3Fu) << 6) | (b[3] & 0x3Fu);
    if (IsTrailByte(input[1]) && IsTrailByte(input[2]) && IsTrailByte(input[3]) && c >= 0x10000 &&
        IsValidCodepoint(c)) {
      *length = 4, cp = c;
    }
  }
  return cp != 0xFFFD || *length == 3;
}

std::string ByteToPiece(uint8_t byte) {
  char buffer[8];
  std::snprintf(buffer, sizeof(buffer), "<0x%02X>", byte);
  return buffer;
}

// ---------------------------------------------------------------------------------------------
// The precompiled charsmap: <uint32 LE trie size><Darts-clone double array><NUL-separated
// replacement strings>. Each trie leaf's value is the offset of its replacement string.

class CharsMap {
 public:
  CharsMap() = default;

  CharsMap(std::string_view blob, const std::string& what) {
    auto fail = [&](const std::string& problem) {
      throw std::invalid_argument("sentencepiece model " + what + ": normalizer_spec.precompiled_charsmap " + problem);
    };
    if (blob.size() <= 4) fail("is too short (" + std::to_string(blob.size()) + " bytes)");
    uint32_t trie_size = 0;
    for (int i = 3; i >= 0; --i) trie_size = (trie_size << 8) | static_cast<uint8_t>(blob[i]);
    if (trie_size > blob.size() - 4) {
      fail("declares a trie of " + std::to_string(trie_size) + " bytes but holds only " +
           std::to_string(blob.size() - 4));
    }
    // As in sentencepiece, the unit count is the trie size in whole 4-byte units.
    const size_t num_units = trie_size / 4;
    if (num_units == 0) fail("has an empty trie");
    units_.resize(num_units);
    for (size_t u = 0; u < num_units; ++u) {
      uint32_t unit = 0;
      for (int i = 3; i >= 0; --i) unit = (unit << 8) | static_cast<uint8_t>(blob[4 + 4 * u + i]);
      units_[u] = unit;
    }
    normalized_ = std::string(blob.substr(4 + trie_size));
  }

  bool empty() const { return units_.empty(); }

  // Longest charsmap key that prefixes `input`, among the first 32 matches (sentencepiece's
  // result buffer); 0 when none. *replacement gets the replacement string.
  size_t LongestPrefix(std::string_view input, std::string_view* replacement) const {
    constexpr size_t kMaxResults = 32;
    size_t num_results = 0, longest = 0;
    uint32_t value = 0;
    size_t node = Offset(units_[0]);
    for (size_t i = 0; i < input.size(); ++i) {
      const uint8_t c = static_cast<uint8_t>(input[i]);
      node ^= c;
      if (node >= units_.size()) break;
      const uint32_t unit = units_[node];
      if (Label(unit) != c) break;
      node ^= Offset(unit);
      if (HasLeaf(unit)) {
        if (node >= units_.size()) Corrupt("a leaf points outside the trie");
        if (num_results < kMaxResults && (longest == 0 || i + 1 > longest)) {
          longest = i + 1;
          value = units_[node] & ((1u << 31) - 1);
        }
        ++num_results;
      }
    }
    if (longest == 0) return 0;
    if (value >= normalized_.size()) Corrupt("a replacement offset lies outside the string blob");
    const size_t end = normalized_.find('\0', value);
    *replacement = std::string_view(normalized_).substr(value, end == std::string::npos ? end : end - value);
    return longest;
  }

 private:
  static bool HasLeaf(uint32_t unit) { return ((unit >> 8) & 1) == 1; }
  static uint32_t Label(uint32_t unit) { return unit & ((1u << 31) | 0xFF); }
  static uint32_t Offset(uint32_t unit) { return (unit >> 10) << ((unit & (1u << 9)) >> 6); }
  [[noreturn]] static void Corrupt(const std::string& problem) {
    throw std::invalid_argument("sentencepiece precompiled_charsmap is corrupt: " + problem);
  }

  std::vector<uint32_t> units_;
  std::string normalized_;
};

}  // namespace

// ---------------------------------------------------------------------------------------------

struct SentencePieceTokenizer::Model {
  std::vector<PieceProto> pieces;
  TrainerSpecProto trainer;
  NormalizerSpecProto normalizer;
  CharsMap charsmap;

  // NORMAL, USER_DEFINED and UNUSED pieces (what sentencepiece segments with), and the rest.
  std::unordered_map<std::string_view, int> vocab;
  std::unordered_map<std::string_view, int> reserved;
  size_t max_piece_bytes = 0;
  std::unordered_set<std::string_view> user_defined;
  std::vector<size_t> user_defined_lengths;  // Distinct lengths, longest first.

  int unk = -1;
  int unk_special = -1, bos_special = -1, eos_special = -1, pad_special = -1;
  float min_score = FLT_MAX;
  float max_score = FLT_MIN;  // Sic: sentencepiece starts from FLT_MIN, the smallest positive float.

  int Lookup(std::string_view piece) const {
    auto it = reserved.find(piece);
    if (it != reserved.end()) return it->second;
    auto it2 = vocab.find(piece);
    return it2 != vocab.end() ? it2->second : unk;
  }

  // Resolves a special id the way SentencePieceProcessor::{unk,bos,eos,pad}_id do.
  int SpecialId(const std::string& piece, int type) const {
    const int id = Lookup(piece);
    return id >= 0 && pieces[id].type == type ? id : -1;
  }

  // Length of the longest user-defined symbol that prefixes `input`, or 0.
  size_t UserDefinedPrefix(std::string_view input) const {
    for (size_t length : user_defined_lengths) {
      if (length <= input.size() && user_defined.count(input.substr(0, length))) return length;
    }
    return 0;
  }

  // One normalisation step: the replacement of the longest rule at the start of `input` and how
  // many input bytes it consumes.
  std::pair<std::string_view, size_t> NormalizePrefix(std::string_view input) const {
    if (const size_t length = UserDefinedPrefix(input)) return {input.substr(0, length), length};
    std::string_view replacement;
    if (!charsmap.empty()) {
      if (const size_t length = charsmap.LongestPrefix(input, &replacement)) return {replacement, length};
    }
    size_t length = 0;
    if (!DecodeUtf8Prefix(input, &length)) return {kReplacementChar, 1};
    return {input.substr(0, length), length};
  }

  std::string Normalize(std::string_view input) const {
    std::string out;
    if (input.empty()) return out;
    const bool remove_ws = normalizer.remove_extra_whitespaces;
    const bool escape_ws = normalizer.escape_whitespaces;
    if (remove_ws) {
      while (!input.empty()) {
        const auto p = NormalizePrefix(input);
        if (p.first != " ") break;
        input.remove_prefix(p.second);
      }
    }
    if (input.empty()) return out;
    out.reserve(input.size() * 3);
    auto add_ws = [&]() { out.append(escape_ws ? kSpaceSymbol : std::string_view(" ")); };
    const bool suffix = trainer.treat_whitespace_as_suffix;
    if (!suffix && normalizer.add_dummy_prefix) add_ws();
    bool is_prev_space = remove_ws;
    while (!input.empty()) {
      const auto p = NormalizePrefix(input);
      std::string_view sp = p.first;
      while (is_prev_space && !sp.empty() && sp.front() == ' ') sp.remove_prefix(1);
      if (!sp.empty()) {
        for (char c : sp) {
          if (escape_ws && c == ' ') {
            out.append(kSpaceSymbol);
          } else {
            out.push_back(c);
          }
        }
        is_prev_space = sp.back() == ' ';
      }
      input.remove_prefix(p.second);
      if (!remove_ws) is_prev_space = false;
    }
    if (remove_ws) {
      const std::string_view space = escape_ws ? kSpaceSymbol : std::string_view(" ");
      while (absl::EndsWith(out, absl::string_view(space.data(), space.size()))) out.resize(out.size() - space.size());
    }
    if (suffix && normalizer.add_dummy_prefix) add_ws();
    return out;
  }

  using Segmentation = std::vector<std::pair<std::string_view, int>>;

  // Best-path Viterbi over all vocabulary pieces, as sentencepiece's optimized unigram encoder
  // (positions in bytes; unknown characters become single-character unk nodes).
  Segmentation EncodeUnigram(std::string_view text) const {
    struct Best {
      int id = -1;
      float score = 0.0f;
      int starts_at = -1;
    };
    const size_t size = text.size();
    const float unk_score = min_score - 10.0f;
    std::vector<Best> best(size + 1);
    size_t start = 0;
    while (start < size) {
      const float score_here = best[start].score;
      bool has_single_node = false;
      const size_t mblen = std::min(OneCharLen(text.data() + start), size - start);
      const size_t max_len = std::min(max_piece_bytes, size - start);
      for (size_t length = 1; length <= max_len; ++length) {
        auto it = vocab.find(text.substr(start, length));
        if (it == vocab.end()) continue;
        const int id = it->second;
        const PieceProto& piece = pieces[id];
        if (piece.type == kUnused) continue;
        // Same arithmetic as sentencepiece: the conditional makes both branches double.
        const double score = piece.type == kUserDefined
                                 ? static_cast<double>(static_cast<float>(length) * max_score) - 0.1
                                 : static_cast<double>(piece.score);
        const double candidate = score + score_here;
        Best& target = best[start + length];
        if (target.starts_at == -1 || candidate > target.score) {
          target.score = static_cast<float>(candidate);
          target.starts_at = static_cast<int>(start);
          target.id = id;
        }
        if (length == mblen) has_single_node = true;
      }
      if (!has_single_node) {
        Best& target = best[start + mblen];
        const float candidate = unk_score + score_here;
        if (target.starts_at == -1 || candidate > target.score) {
          target.score = candidate;
          target.starts_at = static_cast<int>(start);
          target.id = unk;
        }
      }
      start += mblen;
    }
    Segmentation result;
    size_t end = size;
    while (end > 0) {
      const Best& node = best[end];
      if (node.starts_at < 0) throw std::logic_error("sentencepiece unigram lattice has an unreachable position");
      result.emplace_back(text.substr(node.starts_at, end - node.starts_at), node.id);
      end = static_cast<size_t>(node.starts_at);
    }
    std::reverse(result.begin(), result.end());
    return result;
  }

  // Greedy highest-score pair merging, as sentencepiece's BPE encoder (user-defined symbols are
  // frozen; merges into UNUSED pieces are undone afterwards).
  Segmentation EncodeBpe(std::string_view text) const {
    struct Symbol {
      int prev, next;
      bool freeze;
      std::string_view piece;
    };
    struct Pair {
      int left, right;
      float score;
      size_t size;
    };
    struct Compare {
      bool operator()(const Pair& a, const Pair& b) const {
        return a.score < b.score || (a.score == b.score && a.left > b.left);
      }
    };
    std::priority_queue<Pair, std::vector<Pair>, Compare> agenda;
    std::vector<Symbol> symbols;
    std::unordered_map<std::string_view, std::pair<std::string_view, std::string_view>> rev_merge;

    auto maybe_add = [&](int left, int right) {
      if (left == -1 || right == -1 || symbols[left].freeze || symbols[right].freeze) return;
      const std::string_view piece(symbols[left].piece.data(),
                                   symbols[left].piece.size() + symbols[right].piece.size());
      auto it = vocab.find(piece);
      if (it == vocab.end()) return;
      agenda.push(Pair{left, right, pieces[it->second].score, piece.size()});
      if (pieces[it->second].type == kUnused) rev_merge[piece] = {symbols[left].piece, symbols[right].piece};
    };

    int index = 0;
    while (!text.empty()) {
      Symbol s;
      const size_t user = UserDefinedPrefix(text);
      s.freeze = user > 0;
      const size_t length = user > 0 ? user : std::min(text.size(), OneCharLen(text.data()));
      s.piece = text.substr(0, length);
      s.prev = index == 0 ? -1 : index - 1;
      text.remove_prefix(length);
      s.next = text.empty() ? -1 : index + 1;
      ++index;
      symbols.push_back(s);
    }
    if (symbols.empty()) return {};
    for (size_t i = 1; i < symbols.size(); ++i) maybe_add(static_cast<int>(i) - 1, static_cast<int>(i));

    while (!agenda.empty()) {
      const Pair top = agenda.top();
      agenda.pop();
      Symbol& left = symbols[top.left];
      Symbol& right = symbols[top.right];
      if (left.piece.empty() || right.piece.empty() || left.piece.size() + right.piece.size() != top.size) continue;
      left.piece = std::string_view(left.piece.data(), left.piece.size() + right.piece.size());
      left.next = right.next;
      if (right.next >= 0) symbols[right.next].prev = top.left;
      right.piece = std::string_view();
      maybe_add(left.prev, top.left);
      maybe_add(top.left, left.next);
    }

    Segmentation result;
    std::function<void(std::string_view)> resegment = [&](std::string_view w) {
      const int id = Lookup(w);
      if (id < 0 || pieces[id].type != kUnused) {
        result.emplace_back(w, id);
        return;
      }
      auto it = rev_merge.find(w);
      if (it == rev_merge.end()) {
        result.emplace_back(w, id);
        return;
      }
      resegment(it->second.first);
      resegment(it->second.second);
    };
    for (int i = 0; i != -1; i = symbols[i].next) resegment(symbols[i].piece);
    return result;
  }

  std::vector<int> Encode(const std::string& text) const {
    const std::string normalized = Normalize(text);
    std::vector<int> ids;
    if (normalized.empty()) return ids;
    const Segmentation segments = trainer.model_type == 2 ? EncodeBpe(normalized) : EncodeUnigram(normalized);
    ids.reserve(segments.size());
    bool prev_unk = false;
    for (const auto& [piece, id] : segments) {
      const bool is_unk = id >= 0 && pieces[id].type == kUnknown;
      if (is_unk && trainer.byte_fallback) {
        for (char byte : piece) ids.push_back(Lookup(ByteToPiece(static_cast<uint8_t>(byte))));
      } else if (!(is_unk && prev_unk)) {
        // A run of unknown pieces is merged into one unk, as sentencepiece does.
        ids.push_back(id);
      }
      prev_unk = is_unk;
    }
    return ids;
  }
};

SentencePieceTokenizer::SentencePieceTokenizer(std::shared_ptr<const Model> model) : model_(std::move(model)) {}

SentencePieceTokenizer SentencePieceTokenizer::FromFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::invalid_argument("sentencepiece model " + path + ": cannot open file");
  std::ostringstream buffer;
  buffer << in.rdbuf();
  if (in.bad()) throw std::invalid_argument("sentencepiece model " + path + ": read error");
  return FromSerialized(buffer.str(), path);
}

SentencePieceTokenizer SentencePieceTokenizer::FromSerialized(const std::string& bytes, const std::string& what) {
  auto fail = [&](const std::string& problem) {
    throw std::invalid_argument("sentencepiece model " + what + ": " + problem);
  };
  ModelProto proto = ParseModelProto(bytes, what);
  auto model = std::make_shared<Model>();
  model->pieces = std::move(proto.pieces);
  model->trainer = std::move(proto.trainer_spec);
  model->normalizer = std::move(proto.normalizer_spec);
  Model& m = *model;

  if (m.trainer.model_type != 1 && m.trainer.model_type != 2) {
    fail("trainer_spec.model_type " + std::to_string(m.trainer.model_type) +
         " is not supported (only 1 = UNIGRAM and 2 = BPE)");
  }
  if (m.pieces.empty()) fail("has no pieces");
  std::vector<bool> byte_found(256, false);
  for (size_t i = 0; i < m.pieces.size(); ++i) {
    const PieceProto& p = m.pieces[i];
    const std::string where = "pieces[" + std::to_string(i) + "]";
    if (p.piece.empty()) fail(where + " is empty");
    const bool normal = p.type == kNormal || p.type == kUserDefined || p.type == kUnused;
    auto& map = normal ? m.vocab : m.reserved;
    if (!map.emplace(p.piece, static_cast<int>(i)).second) {
      fail(where + " '" + p.piece + "' is already defined as piece " + std::to_string(map.at(p.piece)));
    }
    if (normal) m.max_piece_bytes = std::max(m.max_piece_bytes, p.piece.size());
    if (p.type == kUserDefined) m.user_defined.insert(p.piece);
    if (p.type == kNormal) {
      m.min_score = std::min(m.min_score, p.score);
      m.max_score = std::max(m.max_score, p.score);
    }
    if (p.type == kUnknown) {
      if (m.unk >= 0) fail(where + " is a second UNKNOWN piece (first: " + std::to_string(m.unk) + ")");
      m.unk = static_cast<int>(i);
    }
    if (p.type == kByte) {
      if (!m.trainer.byte_fallback) fail(where + " is a BYTE piece although trainer_spec.byte_fallback is false");
      int byte = -1;
      for (int b = 0; b < 256 && byte < 0; ++b) {
        if (p.piece == ByteToPiece(static_cast<uint8_t>(b))) byte = b;
      }
      if (byte < 0) fail(where + " '" + p.piece + "' is not a valid byte piece <0xXX>");
      byte_found[byte] = true;
    }
  }
  if (m.unk < 0) fail("has no UNKNOWN piece");
  if (m.trainer.byte_fallback && std::find(byte_found.begin(), byte_found.end(), false) != byte_found.end()) {
    fail("trainer_spec.byte_fallback is true but not all 256 byte pieces are present");
  }
  if (m.trainer.model_type == 1 && m.vocab.empty()) fail("has no NORMAL, USER_DEFINED or UNUSED pieces");
  for (std::string_view s : m.user_defined) m.user_defined_lengths.push_back(s.size());
  std::sort(m.user_defined_lengths.begin(), m.user_defined_lengths.end(), std::greater<size_t>());
  m.user_defined_lengths.erase(std::unique(m.user_defined_lengths.begin(), m.user_defined_lengths.end()),
                               m.user_defined_lengths.end());
  if (!m.normalizer.precompiled_charsmap.empty()) m.charsmap = CharsMap(m.normalizer.precompiled_charsmap, what);

  m.unk_special = m.SpecialId(m.trainer.unk_piece, kUnknown);
  m.bos_special = m.SpecialId(m.trainer.bos_piece, kControl);
  m.eos_special = m.SpecialId(m.trainer.eos_piece, kControl);
  m.pad_special = m.SpecialId(m.trainer.pad_piece, kControl);
  return SentencePieceTokenizer(std::move(model));
}

std::vector<int> SentencePieceTokenizer::Encode(const std::string& text) const { return model_->Encode(text); }

std::string SentencePieceTokenizer::Normalize(const std::string& text) const { return model_->Normalize(text); }

SentencePieceTokenizer::T5Encoding SentencePieceTokenizer::EncodeForT5(const std::string& text, int max_length) const {
  if (max_length < 1)
    throw std::invalid_argument("EncodeForT5: max_length must be >= 1, got " + std::to_string(max_length));
  if (eos_id() < 0)
    throw std::invalid_argument("EncodeForT5: the model has no CONTROL eos piece '" + model_->trainer.eos_piece + "'");
  if (pad_id() < 0)
    throw std::invalid_argument("EncodeForT5: the model has no CONTROL pad piece '" + model_->trainer.pad_piece + "'");
  std::vector<int> ids = Encode(text);
  if (ids.size() > static_cast<size_t>(max_length - 1)) ids.resize(max_length - 1);
  T5Encoding out;
  out.ids.assign(ids.begin(), ids.end());
  out.ids.push_back(eos_id());
  out.length = static_cast<int>(out.ids.size());
  out.attention_mask.assign(out.ids.size(), 1);
  out.ids.resize(max_length, pad_id());
  out.attention_mask.resize(max_length, 0);
  return out;
}

int SentencePieceTokenizer::vocab_size() const { return static_cast<int>(model_->pieces.size()); }

SentencePieceTokenizer::ModelType SentencePieceTokenizer::model_type() const {
  return model_->trainer.model_type == 2 ? ModelType::kBpe : ModelType::kUnigram;
}

int SentencePieceTokenizer::unk_id() const { return model_->unk_special; }
int SentencePieceTokenizer::bos_id() const { return model_->bos_special; }
int SentencePieceTokenizer::eos_id() const { return model_->eos_special; }
int SentencePieceTokenizer::pad_id() const { return model_->pad_special; }
bool SentencePieceTokenizer::byte_fallback() const { return model_->trainer.byte_fallback; }

const std::string& SentencePieceTokenizer::IdToPiece(int id) const {
  if (id < 0 || id >= vocab_size()) {
    throw std::out_of_range("sentencepiece id " + std::to_string(id) + " outside [0, " + std::to_string(vocab_size()) +
                            ")");
  }
  return model_->pieces[id].piece;
}

int SentencePieceTokenizer::PieceToId(const std::string& piece) const { return model_->Lookup(piece); }

}  // namespace stwam
