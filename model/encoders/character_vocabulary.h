// A character-level sentencepiece model built in code, for models that have no trained
// tokenizer yet (random-weight presets, the first training run). Every printable ASCII
// character is a piece; anything else maps to <unk>.
#pragma once

#include <string>

namespace stwam {

// Serialized sentencepiece ModelProto (unigram, identity normalisation, T5 ids: pad 0, eos 1,
// unk 2) with exactly `vocab_size` pieces; unused slots are UNUSED pieces. Readable by
// SentencePieceTokenizer::FromSerialized and by the sentencepiece library. Throws
// std::invalid_argument if vocab_size < 100 (too small for the ASCII set).
std::string CharacterLevelSentencePieceModel(int vocab_size);

}  // namespace stwam
