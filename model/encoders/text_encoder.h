// The frozen umT5 text encoder of ST-WAM (Wan's `WanTextEncoder`): token embedding, pre-norm T5
// blocks with per-block relative position tables (umT5, shared_pos = false), final RMS norm.
#pragma once

#include <torch/torch.h>

#include <memory>
#include <string>
#include <utility>

#include "model/config.h"
#include "model/io/tensor_map.h"

namespace stwam {

// T5 relative-position bucket of every (query i, key j) pair, i.e. of the offset j - i, as an
// int64 tensor [query_length, key_length] on `device`. Bidirectional: half the buckets per sign,
// exact below num_buckets/4, logarithmic up to max_distance. Computed with the same float32
// arithmetic as the official code, so the result is bit-identical.
torch::Tensor T5RelativePositionBuckets(int64_t query_length, int64_t key_length, int num_buckets, int max_distance,
                                        bool bidirectional = true, torch::Device device = torch::kCPU);

class T5LayerNormImpl;

// Parameter names match the converted umT5 checkpoint: token_embedding.weight,
// blocks.{i}.{norm1,norm2}.weight, blocks.{i}.attn.{q,k,v,o}.weight,
// blocks.{i}.ffn.{gate.0,fc1,fc2}.weight, blocks.{i}.pos_embedding.embedding.weight, norm.weight.
// Runs in the dtype and on the device of its parameters (move it with ->to()); norm statistics
// and softmax are computed in float32. Forward passes only read the module, so concurrent calls
// are safe; loading weights or moving the module is not.
class TextEncoderImpl : public torch::nn::Module {
 public:
  // Throws std::invalid_argument for non-positive sizes or dim_attn not divisible by num_heads.
  explicit TextEncoderImpl(const TextEncoderConfig& config);

  // Encoder output before ST-WAM's post-processing: ids [B,L] (int64, values in [0, vocab)),
  // mask [B,L] (bool or integer, non-zero = real token; undefined = all real) -> [B,L,dim].
  // Pad keys are masked out of attention; pad query rows are still computed. Throws
  // std::invalid_argument for malformed shapes.
  torch::Tensor Forward(const torch::Tensor& ids, const torch::Tensor& mask = {});

  // ST-WAM's `encode_prompt`: Forward, then every position >= the sample's real length (the
  // number of non-zero mask entries) set to zero. Returns {context [B,L,dim], mask [B,L] bool,
  // all true}: the zeroed positions stay visible to downstream cross-attention, as upstream.
  std::pair<torch::Tensor, torch::Tensor> EncodeContext(const torch::Tensor& ids, const torch::Tensor& mask);

  // Relative-position bias of block `block` for a length-L self-attention: [1, heads, L, L].
  torch::Tensor PositionBias(int block, int64_t length);

  const TextEncoderConfig& config() const { return config_; }

 private:
  TextEncoderConfig config_;
  torch::nn::Embedding token_embedding_{nullptr};
  torch::nn::ModuleList blocks_{nullptr};
  std::shared_ptr<T5LayerNormImpl> norm_;
};
TORCH_MODULE(TextEncoder);

// Strictly loads umT5 encoder weights (names as above) into `module`; throws WeightError naming
// every missing, unexpected or mis-shaped key, prefixed with `what`.
void LoadTextEncoderWeights(TextEncoderImpl& module, const TensorMap& tensors, const std::string& what);

}  // namespace stwam
