// Frozen DINOv3 ViT encoder (ST-WAM's re-implementation): images in [-1, 1] -> final-norm patch
// tokens laid out as latents [N, D, H/16, W/16]. Token order CLS | registers | patches, 2-D RoPE on
// patch tokens only, LayerScale on both residual branches, exact GELU MLP, no attention mask.
#pragma once

#include <torch/torch.h>

#include <array>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <tuple>
#include <utility>
#include <vector>

#include "model/config.h"
#include "model/io/tensor_map.h"

namespace stwam {

class DinoBlockImpl;  // One transformer block; defined in the .cc.

// RoPE tables for a grid_h x grid_w patch grid: {cos, sin}, each float32 CPU [grid_h*grid_w, head_dim]
// in row-major patch order, "rotate-half" layout ([h-angles, w-angles] repeated twice). Each axis is
// normalised by its own patch count. Throws std::invalid_argument unless the grid is positive and
// head_dim is a positive multiple of 4. Thread-safe.
std::pair<torch::Tensor, torch::Tensor> DinoRopeTables(int64_t grid_h, int64_t grid_w, int64_t head_dim, double theta);

// Parameters are named like `_DinoViT.state_dict()` (HF/native naming): `embeddings.cls_token`,
// `embeddings.mask_token` (unused in the forward pass, kept for the checkpoint), `embeddings.register_tokens`,
// `embeddings.patch_embeddings.{weight,bias}`, `layer.{i}.{norm1,norm2}.*`,
// `layer.{i}.attention.{q_proj,k_proj,v_proj,o_proj}.*` (k_proj has no bias),
// `layer.{i}.layer_scale{1,2}.lambda1`, `layer.{i}.mlp.{up_proj,down_proj}.*`, `norm.*`.
// The encoder is frozen: parameters have requires_grad = false and every entry point runs without
// autograd. Computation uses the dtype and device of the parameters (move the module with ->to());
// inputs are converted to them. Forward calls do not modify the module and may run concurrently
// from several threads (the RoPE table cache is locked); loading weights or ->to() must not overlap
// with them.
class DinoEncoderImpl : public torch::nn::Module {
 public:
  // Throws std::invalid_argument for non-positive sizes, embed_dim not divisible by num_heads, or a
  // head_dim that is not a multiple of 4. Parameters start as zeros; load them with LoadDinoWeights.
  explicit DinoEncoderImpl(const DinoConfig& config);
  ~DinoEncoderImpl() override;

  // The encoder is frozen by default: the Encode* and ForwardFeatures calls record no autograd graph.
  // A trainer that sets requires_grad on its parameters (the demo preset trains its encoder) gets
  // gradients from calls made with grad mode on. True when the next call would record them.
  bool RecordsGradients() const;

  // images [N, 3, H, W] with values in [-1, 1] (any floating dtype, any device); H and W must be
  // multiples of patch_size. Returns the final-norm patch tokens as latents [N, D, H/p, W/p]
  // (contiguous, parameter dtype/device). If `resize_to` = {h, w} is given and differs from the frame
  // size, frames are first resized bilinearly (align_corners = false), as the official encoder does
  // for frames that do not match its input_resolution; then h and w must be multiples of patch_size.
  // All frames go through the ViT in one batch. Throws std::invalid_argument on a bad shape.
  torch::Tensor EncodeFrames(const torch::Tensor& images,
                             const c10::optional<std::array<int64_t, 2>>& resize_to = c10::nullopt) const;

  // video [B, 3, T, H, W] in [-1, 1] -> latents [B, D, T, H/p, W/p] (what ST-WAM consumes; the
  // official encode_video_to_latent without pooling). No resizing: H and W must be multiples of
  // patch_size. Throws std::invalid_argument on a bad shape.
  torch::Tensor EncodeVideo(const torch::Tensor& video) const;

  // Inspection entry point: images [N, 3, H, W] in [-1, 1] (sizes multiples of patch_size) ->
  // all tokens after the final LayerNorm, [N, 1 + R + P, D] (CLS | registers | patches). When
  // `per_layer_hidden` is non-null it receives the residual stream after each block (one [N, 1+R+P, D]
  // tensor per layer, appended). Throws std::invalid_argument on a bad shape.
  torch::Tensor ForwardFeatures(const torch::Tensor& images,
                                std::vector<torch::Tensor>* per_layer_hidden = nullptr) const;

  const DinoConfig& config() const { return config_; }

 private:
  // RoPE tables expanded to the whole sequence and laid out for the fused q|k rotation.
  struct Rope {
    torch::Tensor cos;  // [1+R+P, 2, 1, head_dim]; slot 0 (q) carries the attention scale if folded.
    torch::Tensor sin;  // Same, with the first half negated (rotate-half folded into the sign).
  };
  Rope RopeFor(int64_t grid_h, int64_t grid_w, const torch::Tensor& like) const;
  void CheckFrames(const torch::Tensor& images, const char* what) const;

  DinoConfig config_;
  int64_t head_dim_;
  std::shared_ptr<torch::nn::Module> embeddings_;
  torch::Tensor cls_token_, mask_token_, register_tokens_;
  torch::nn::Conv2d patch_embeddings_{nullptr};
  std::vector<std::shared_ptr<DinoBlockImpl>> blocks_;
  torch::nn::LayerNorm norm_{nullptr};

  // (grid_h, grid_w, dtype, device type, device index) -> tables. Small: one entry per frame size.
  using RopeKey = std::tuple<int64_t, int64_t, int, int, int>;
  mutable std::mutex rope_mu_;
  mutable std::map<RopeKey, Rope> rope_cache_;
};
TORCH_MODULE(DinoEncoder);

// Loads a DINO checkpoint into `model`. Accepts the native naming above or timm naming (detected by
// any `blocks.` key): `cls_token`, `reg_token`, `patch_embed.proj.*`, `blocks.{i}.attn.qkv.{weight,bias}`
// (rows q|k|v, split here), `blocks.{i}.attn.proj.*`, `blocks.{i}.mlp.fc{1,2}.*`, `blocks.{i}.gamma_{1,2}`,
// `blocks.{i}.norm{1,2}.*`, `norm.*`. As in the official loader the k bias is dropped (a warning goes
// to stderr if it is non-zero), and missing q/v biases and a missing mask_token become zeros.
// Unlike the official loader (which ignores unknown keys), loading is strict: any other missing key,
// any unexpected key and any shape mismatch throws WeightError naming the keys, prefixed with `what`.
// Not thread-safe with respect to other users of `model`.
void LoadDinoWeights(DinoEncoderImpl& model, const TensorMap& file, const std::string& what);

}  // namespace stwam
