// Reading a downloaded Hugging Face Qwen3-VL folder: config.json (text_config / vision_config, the
// hub layout of transformers 4.57 and 5) and preprocessor_config.json, so that the port runs any
// Qwen3-VL checkpoint without a hand-written VlmConfig.
#pragma once

#include <string>

#include "model/config.h"

namespace stwam {

// Fills `base`'s architecture fields from `dir`/config.json, its min_pixels / max_pixels where they
// are 0 from `dir`/preprocessor_config.json (size.shortest_edge / longest_edge, or the legacy
// min_pixels / max_pixels keys), and sets weights to the folder's model.safetensors.index.json (else
// model.safetensors) and tokenizer to its tokenizer.json, both absolute; hf_dir becomes `dir`. Other
// fields of `base` (hidden_state) are kept. Throws std::invalid_argument naming the file and field for
// a missing file or field, or a setting the port does not implement (non-interleaved M-RoPE, attention
// bias, another activation, other image mean/std).
VlmConfig ReadHfQwen3VlConfig(const std::string& dir, const VlmConfig& base);

// The same with both pixel bounds from preprocessor_config.json and the default hidden_state.
VlmConfig ReadHfQwen3VlConfig(const std::string& dir);

}  // namespace stwam
