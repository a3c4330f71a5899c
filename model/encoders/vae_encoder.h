// Frozen Wan2.2 VAE encoder (WanVideoVAE38 encoder path, z_dim 48): pixels in [-1, 1] to the
// per-channel normalised posterior mean that ST-WAM's video expert consumes. Spatial factor 16
// (2x2 pixel patchify, then one 2x downsampling per dim_mult stage but the last), temporal
// factor 4 (one 2x per true entry of temporal_downsample), causal in time.
#pragma once

#include <torch/torch.h>

#include <memory>
#include <string>

#include "model/config.h"
#include "model/io/tensor_map.h"

namespace stwam {

namespace vae_detail {
class EncoderBodyImpl;  // The `encoder.*` module tree, defined in the .cc.
class CausalConvImpl;

// The encoder's convolution: 2D for a 4-D `x`, 3D for a 5-D one; one group, no dilation. The result has the dtype of
// `x` and the default contiguous layout, whichever kernel computed it.
torch::Tensor Conv(const torch::Tensor& x, const torch::Tensor& weight, const torch::Tensor& bias,
                   torch::IntArrayRef stride, torch::IntArrayRef padding);
}  // namespace vae_detail

// Parameters are named as in Wan2.2_VAE.safetensors (`encoder.*`, `conv1.*`; no decoder), so
// LoadVaeWeights maps the official file directly; they are frozen (requires_grad false). The Encode* methods only read
// the parameters: concurrent calls are safe, but not concurrently with loading or moving the module. They run under
// NoGradGuard and use the dtype and device of the weights (inputs are converted to them).
class VaeEncoderImpl : public torch::nn::Module {
 public:
  // Throws std::invalid_argument naming the field if `config` is unusable (z_dim must be 48:
  // the normalisation constants exist for the real VAE only).
  explicit VaeEncoderImpl(const VaeConfig& config);

  // images [N, 3, H, W] in [-1, 1], H and W multiples of SpatialFactor() -> normalised latents
  // [N, z_dim, H/16, W/16]. Each image is encoded as a one-frame clip (two zero frames of causal
  // padding), where every causal 3D convolution reduces exactly to a 2D one: this is the fast path
  // the server runs. Throws std::invalid_argument on a bad shape.
  torch::Tensor EncodeImages(const torch::Tensor& images) const;
  // As EncodeImages, but the raw posterior mean mu (before the mean/std normalisation).
  torch::Tensor EncodeImagesMu(const torch::Tensor& images) const;

  // video [B, 3, T, H, W] in [-1, 1] with T = 1 + TemporalFactor()*k -> normalised latents
  // [B, z_dim, 1 + k, H/16, W/16], via the full causal 3D path: the first frame, then chunks of
  // TemporalFactor() frames carried through a feature cache (bounded memory for long clips).
  // Latent frame 0 equals EncodeImages of video frame 0. Throws std::invalid_argument on a bad shape.
  torch::Tensor EncodeVideo(const torch::Tensor& video) const;
  // As EncodeVideo, but the raw posterior mean mu.
  torch::Tensor EncodeVideoMu(const torch::Tensor& video) const;

  // (mu - mean) * (1 / std) per channel (channel dim 1 of a 4D or 5D tensor), in mu's dtype.
  torch::Tensor Normalize(const torch::Tensor& mu) const;

  // The published per-channel latent mean and std of the real Wan2.2 VAE, float32 [48] on CPU.
  static torch::Tensor LatentsMean();
  static torch::Tensor LatentsStd();

  const VaeConfig& config() const { return config_; }
  int64_t SpatialFactor() const { return spatial_factor_; }    // 16 for four dim_mult stages.
  int64_t TemporalFactor() const { return temporal_factor_; }  // 4 for [false, true, true].

  // Moving the module also moves the (unregistered) normalisation constants.
  void to(torch::Device device, torch::Dtype dtype, bool non_blocking = false) override;
  void to(torch::Dtype dtype, bool non_blocking = false) override;
  void to(torch::Device device, bool non_blocking = false) override;

 private:
  torch::Tensor Mu2d(const torch::Tensor& images) const;
  torch::Tensor Mu3d(const torch::Tensor& video) const;
  void CheckSpatial(const torch::Tensor& x, const char* what) const;

  VaeConfig config_;
  int64_t spatial_factor_ = 16;
  int64_t temporal_factor_ = 4;
  std::shared_ptr<vae_detail::EncoderBodyImpl> encoder_;
  std::shared_ptr<vae_detail::CausalConvImpl> conv1_;  // 1x1x1, 2*z_dim -> 2*z_dim; mu = first z_dim.
  torch::Tensor mean_, inv_std_;                       // float32, on the module's device.
};
TORCH_MODULE(VaeEncoder);

// 2x2 pixel patchify: [B, C, H, W] -> [B, 4C, H/2, W/2], or [B, C, T, H, W] -> [B, 4C, T, H/2, W/2].
// Output channel c*4 + w_off*2 + h_off (the column offset is the slower index), as the official
// `patchify(x, 2)`. Throws std::invalid_argument for other ranks or odd H/W.
torch::Tensor Patchify2x2(const torch::Tensor& x);

// Loads the encoder weights from `tensors` in the on-disk Wan2.2_VAE naming. Also accepted: a
// file whose keys all carry the `model.` prefix of the official in-memory naming (stripped), and
// full VAE files: `decoder.*` and `conv2.*` keys are ignored, since only the encoder is built.
// Anything else is strict: throws WeightError naming every missing, unexpected or mis-shaped key,
// prefixed with `what`.
void LoadVaeWeights(VaeEncoderImpl& vae, const TensorMap& tensors, const std::string& what);

}  // namespace stwam
