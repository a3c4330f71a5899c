#include "model/encoders/vae_encoder.h"

#include <torch/version.h>

#include <array>
#include <cmath>
#include <deque>
#include <stdexcept>

namespace stwam {

namespace {

// Published normalisation of the real Wan2.2 VAE latents (48 channels); the official class
// hard-codes the same numbers. A port with another z_dim has no statistics to normalise with.
constexpr int kLatentChannels = 48;
constexpr std::array<float, kLatentChannels> kLatentsMean = {
    -0.2289f, -0.0052f, -0.1323f, -0.2339f, -0.2799f, 0.0174f,  0.1838f,  0.1557f,  -0.1382f, 0.0542f,
    0.2813f,  0.0891f,  0.1570f,  -0.0098f, 0.0375f,  -0.1825f, -0.2246f, -0.1207f, -0.0698f, 0.5109f,
    0.2665f,  -0.2108f, -0.2158f, 0.2502f,  -0.2055f, -0.0322f, 0.1109f,  0.1567f,  -0.0729f, 0.0899f,
    -0.2799f, -0.1230f, -0.0313f, -0.1649f, 0.0117f,  0.0723f,  -0.2839f, -0.2083f, -0.0520f, 0.3748f,
    0.0152f,  0.1957f,  0.1433f,  -0.2944f, 0.3573f,  -0.0548f, -0.1681f, -0.0667f};
constexpr std::array<float, kLatentChannels> kLatentsStd = {
    0.4765f, 1.0364f, 0.4514f, 1.1677f, 0.5313f, 0.4990f, 0.4818f, 0.5013f, 0.8158f, 1.0344f, 0.5894f, 1.0901f,
    0.6885f, 0.6165f, 0.8454f, 0.4978f, 0.5759f, 0.3523f, 0.7135f, 0.6804f, 0.5833f, 1.4146f, 0.8986f, 0.5659f,
    0.7069f, 0.5338f, 0.4889f, 0.4917f, 0.4069f, 0.4999f, 0.6866f, 0.4093f, 0.5709f, 0.6065f, 0.6415f, 0.4944f,
    0.5726f, 1.2042f, 0.5458f, 1.6887f, 0.3971f, 1.0600f, 0.3943f, 0.5537f, 0.5444f, 0.4089f, 0.7468f, 0.7744f};

torch::Tensor ConstantTensor(const std::array<float, kLatentChannels>& values) {
  return torch::from_blob(const_cast<float*>(values.data()), {kLatentChannels}, torch::kFloat32).clone();
}

bool StartsWith(const std::string& s, const std::string& prefix) { return s.compare(0, prefix.size(), prefix) == 0; }

// PyTorch's default conv init (kaiming-uniform with a = sqrt(5) gives bound 1/sqrt(fan_in)); the
// real values always come from a file, this only keeps a fresh module numerically sane.
torch::Tensor UniformInit(std::vector<int64_t> shape, int64_t fan_in) {
  const double bound = 1.0 / std::sqrt(static_cast<double>(fan_in));
  return torch::empty(shape).uniform_(-bound, bound);
}

}  // namespace

namespace vae_detail {

using torch::Tensor;

// Every convolution of the encoder goes through here. On CPU in float32 it calls oneDNN directly:
// ATen's own heuristic sends single-image convs with small activations, 1x1 convs when
// single-threaded and every 3D conv to its native im2col + BLAS kernels, which are 10-40x slower
// (with Debian's reference BLAS: 3D 3x3x3 conv 269 ms vs 7 ms, a 64-channel 12x24 conv 23 ms vs
// 0.3 ms). bf16 on CPU runs channels-last under LibTorch 2.x (below); other dtypes/devices (fp16 CPU,
// float64, CUDA) keep the regular dispatch.
Tensor Conv(const Tensor& x, const Tensor& weight, const Tensor& bias, torch::IntArrayRef stride,
            torch::IntArrayRef padding) {
  if (x.device().is_cpu() && x.scalar_type() == torch::kFloat32 && at::hasMKLDNN() &&
      at::globalContext().userEnabledMkldnn()) {
    const std::vector<int64_t> dilation(stride.size(), 1);
    return at::mkldnn_convolution(x, weight, bias, padding, stride, dilation, /*groups=*/1);
  }
#if TORCH_VERSION_MAJOR >= 2
  // The oneDNN inside LibTorch 2.6 was seen computing bf16 convolutions wrongly in the channel-first
  // layout when the output channels are not a multiple of 16 (errors of 0.2-0.3 on an AVX512-bf16
  // CPU; not on every machine), while its channels-last kernels were right; LibTorch 1.13 is right
  // in both layouts. So on 2.x bf16 always takes the channels-last kernels.
  if (x.device().is_cpu() && x.scalar_type() == torch::kBFloat16) {
    const auto format = x.dim() == 4 ? torch::MemoryFormat::ChannelsLast : torch::MemoryFormat::ChannelsLast3d;
    const Tensor xl = x.contiguous(format);
    const Tensor wl = weight.contiguous(format);
    const Tensor y =
        x.dim() == 4 ? torch::conv2d(xl, wl, bias, stride, padding) : torch::conv3d(xl, wl, bias, stride, padding);
    return y.contiguous();
  }
#endif
  return x.dim() == 4 ? torch::conv2d(x, weight, bias, stride, padding)
                      : torch::conv3d(x, weight, bias, stride, padding);
}

// The feature cache holds, per causal conv, the last two frames of its input from the previous
// chunks (per temporal downsampler, the last frame of its input); a chunk's causal padding is
// taken from there instead of zeros, so chunked encoding equals encoding the whole clip.
constexpr int64_t kCacheFrames = 2;

struct FeatureCache {
  std::deque<Tensor> slots;  // deque: references stay valid while later slots are appended.
  size_t next = 0;
  Tensor& Next() {
    if (next == slots.size()) slots.emplace_back();
    return slots[next++];
  }
};

// Causal 3D convolution (official CausalConv3d): square spatial kernel with symmetric "same"
// padding, `causal_pad` zero frames in front (2 * the declared temporal padding), none behind.
class CausalConvImpl : public torch::nn::Module {
 public:
  CausalConvImpl(int64_t in, int64_t out, int64_t kt, int64_t ks, int64_t causal_pad, int64_t stride_t = 1)
      : kt_(kt), ks_(ks), causal_pad_(causal_pad), stride_t_(stride_t) {
    weight =
        register_parameter("weight", UniformInit({out, in, kt, ks, ks}, in * kt * ks * ks), /*requires_grad=*/false);
    bias = register_parameter("bias", UniformInit({out}, in * kt * ks * ks), /*requires_grad=*/false);
  }

  // One frame preceded by kt-1 zero frames: only the kernel's last time slice meets data, so the
  // 3D conv is exactly a 2D conv with that slice. x [N, C, H, W].
  Tensor Forward2d(const Tensor& x) const {
    TORCH_CHECK(causal_pad_ == kt_ - 1, "VAE conv without full causal padding has no 2D form");
    return Conv(x, weight.select(2, kt_ - 1), bias, {1, 1}, {ks_ / 2, ks_ / 2});
  }

  // x [B, C, T, H, W]. With a cache, its frames stand in for (some of) the causal zero padding and
  // it is updated to the last kCacheFrames real input frames.
  Tensor Forward3d(const Tensor& x, Tensor* cache) const {
    Tensor seq = (cache != nullptr && cache->defined()) ? torch::cat({*cache, x}, 2) : x;
    const int64_t front = causal_pad_ - (seq.size(2) - x.size(2));
    TORCH_CHECK(front >= 0, "VAE feature cache longer than the causal padding");
    Tensor in = front > 0 ? torch::constant_pad_nd(seq, {0, 0, 0, 0, front, 0}) : seq;
    if (cache != nullptr) {
      const int64_t keep = std::min<int64_t>(kCacheFrames, seq.size(2));
      *cache = seq.narrow(2, seq.size(2) - keep, keep).clone();  // clone: do not pin the whole chunk.
    }
    return Conv(in, weight, bias, {stride_t_, 1, 1}, {0, ks_ / 2, ks_ / 2});
  }

  Tensor weight, bias;

 private:
  int64_t kt_, ks_, causal_pad_, stride_t_;
};

// nn.Conv2d parameters (resample convs, attention projections).
class Conv2dImpl : public torch::nn::Module {
 public:
  Conv2dImpl(int64_t in, int64_t out, int64_t k) {
    weight = register_parameter("weight", UniformInit({out, in, k, k}, in * k * k), /*requires_grad=*/false);
    bias = register_parameter("bias", UniformInit({out}, in * k * k), /*requires_grad=*/false);
  }
  Tensor weight, bias;
};

// Official RMS_norm: F.normalize over channels (dim 1, eps 1e-12) * sqrt(C) * gamma, computed in
// the input dtype as the official code does. gamma is [C, 1, 1, 1] (video) or [C, 1, 1] (images).
class ChannelRmsNormImpl : public torch::nn::Module {
 public:
  ChannelRmsNormImpl(int64_t dim, int64_t trailing_ones) : scale_(std::sqrt(static_cast<double>(dim))) {
    std::vector<int64_t> shape(1 + trailing_ones, 1);
    shape[0] = dim;
    gamma = register_parameter("gamma", torch::ones(shape), /*requires_grad=*/false);
  }

  // Works for [N, C, H, W] and [B, C, T, H, W] alike. The arithmetic runs on a channels-last
  // view (channel dim moved last): for the channels-last activations of the image path that is
  // contiguous, and the broadcast over channels then vectorises (about 20x faster than dividing
  // NCHW-strided by a [N,1,H,W] norm).
  Tensor Forward(const Tensor& x) const {
    Tensor xl = x.movedim(1, -1);
    Tensor denom = at::linalg_vector_norm(xl, 2, {-1}, /*keepdim=*/true).clamp_min(1e-12);
    Tensor y = xl / denom;
    y.mul_(gamma.view({-1}) * scale_);  // One pass over the activations instead of two.
    return y.movedim(-1, 1);
  }

  // Forward followed by SiLU, in place on the fresh result.
  Tensor ForwardSilu(const Tensor& x) const {
    Tensor y = Forward(x);
    torch::silu_(y);
    return y;
  }

  Tensor gamma;

 private:
  double scale_;
};

// Folds time into the batch: [B, C, T, H, W] -> [B*T, C, H, W], and back.
Tensor FoldTime(const Tensor& x) {
  return x.permute({0, 2, 1, 3, 4}).reshape({x.size(0) * x.size(2), x.size(1), x.size(3), x.size(4)});
}
Tensor UnfoldTime(const Tensor& x, int64_t batch) {
  return x.reshape({batch, x.size(0) / batch, x.size(1), x.size(2), x.size(3)}).permute({0, 2, 1, 3, 4});
}

// Official AvgDown3D: parameter-free shortcut of a down block. Pads the clip in front with zero
// frames to a multiple of ft, gathers each ft x fs x fs neighbourhood into channels (order c, t,
// h, w) and averages consecutive groups of channels down to `out` channels. x [B, C, T, H, W].
Tensor AvgDown(const Tensor& x, int64_t out, int64_t ft, int64_t fs) {
  const int64_t channels = x.size(1);
  const int64_t group = channels * ft * fs * fs / out;
  if (group == 1 && ft == 1 && fs == 1) return x;
  const int64_t pad_t = (ft - x.size(2) % ft) % ft;
  Tensor xp = pad_t > 0 ? torch::constant_pad_nd(x, {0, 0, 0, 0, pad_t, 0}) : x;
  const int64_t b = xp.size(0), t = xp.size(2), h = xp.size(3), w = xp.size(4);
  Tensor v = xp.reshape({b, channels, t / ft, ft, h / fs, fs, w / fs, fs})
                 .permute({0, 1, 3, 5, 7, 2, 4, 6})
                 .reshape({b, out, group, t / ft, h / fs, w / fs});
  return v.mean(2);
}

// Official ResidualBlock: residual = (RMS, SiLU, conv3, RMS, SiLU, dropout, conv3) as children
// 0/2/3/6 of `residual`; shortcut 1x1x1 conv when the width changes.
class ResidualBlockImpl : public torch::nn::Module {
 public:
  ResidualBlockImpl(int64_t in, int64_t out) {
    auto residual = register_module("residual", std::make_shared<torch::nn::Module>());
    norm0_ = residual->register_module("0", std::make_shared<ChannelRmsNormImpl>(in, 3));
    conv2_ = residual->register_module("2", std::make_shared<CausalConvImpl>(in, out, 3, 3, 2));
    norm3_ = residual->register_module("3", std::make_shared<ChannelRmsNormImpl>(out, 3));
    conv6_ = residual->register_module("6", std::make_shared<CausalConvImpl>(out, out, 3, 3, 2));
    if (in != out) shortcut_ = register_module("shortcut", std::make_shared<CausalConvImpl>(in, out, 1, 1, 0));
  }

  Tensor Forward2d(const Tensor& x) const {
    Tensor h = shortcut_ ? shortcut_->Forward2d(x) : x;
    Tensor y = conv2_->Forward2d(norm0_->ForwardSilu(x));
    y = conv6_->Forward2d(norm3_->ForwardSilu(y));
    return y.add_(h);
  }

  Tensor Forward3d(const Tensor& x, FeatureCache& cache) const {
    Tensor h = shortcut_ ? shortcut_->Forward3d(x, nullptr) : x;
    Tensor y = conv2_->Forward3d(norm0_->ForwardSilu(x), &cache.Next());
    y = conv6_->Forward3d(norm3_->ForwardSilu(y), &cache.Next());
    return y.add_(h);
  }

 private:
  std::shared_ptr<ChannelRmsNormImpl> norm0_, norm3_;
  std::shared_ptr<CausalConvImpl> conv2_, conv6_, shortcut_;
};

// Official Resample38 in the encoder modes: downsample2d (zero pad right/bottom by one, 3x3 conv
// stride 2, child `resample.1`) and downsample3d (the same, then `time_conv`: kernel 3 in time,
// stride 2, no padding, fed the previous chunk's last frame; skipped on the first chunk).
class ResampleImpl : public torch::nn::Module {
 public:
  ResampleImpl(int64_t dim, bool temporal) {
    auto resample = register_module("resample", std::make_shared<torch::nn::Module>());
    conv_ = resample->register_module("1", std::make_shared<Conv2dImpl>(dim, dim, 3));
    if (temporal) time_conv_ = register_module("time_conv", std::make_shared<CausalConvImpl>(dim, dim, 3, 1, 0, 2));
  }

  // The single-image case is the first chunk, where the time conv does not run.
  Tensor Forward2d(const Tensor& x) const {
    return Conv(torch::constant_pad_nd(x, {0, 1, 0, 1}), conv_->weight, conv_->bias, {2, 2}, {0, 0});
  }

  Tensor Forward3d(const Tensor& x, FeatureCache& cache) const {
    Tensor y =
        Conv(torch::constant_pad_nd(x, {0, 1, 0, 1}), conv_->weight.unsqueeze(2), conv_->bias, {1, 2, 2}, {0, 0, 0});
    if (!time_conv_) return y;
    Tensor& last = cache.Next();
    const int64_t t = y.size(2);
    if (!last.defined()) {
      last = y.narrow(2, t - 1, 1).clone();
      return y;
    }
    Tensor in = torch::cat({last, y}, 2);
    last = y.narrow(2, t - 1, 1).clone();
    return time_conv_->Forward3d(in, nullptr);
  }

 private:
  std::shared_ptr<Conv2dImpl> conv_;
  std::shared_ptr<CausalConvImpl> time_conv_;
};

// Official AttentionBlock: per-frame single-head self-attention over the H*W positions, with an
// RMS norm (gamma [C,1,1]) and 1x1 conv projections, added to the input.
class AttentionBlockImpl : public torch::nn::Module {
 public:
  explicit AttentionBlockImpl(int64_t dim) : dim_(dim) {
    norm_ = register_module("norm", std::make_shared<ChannelRmsNormImpl>(dim, 2));
    to_qkv_ = register_module("to_qkv", std::make_shared<Conv2dImpl>(dim, 3 * dim, 1));
    proj_ = register_module("proj", std::make_shared<Conv2dImpl>(dim, dim, 1));
  }

  // x [N, C, H, W]. q/k/v are channels 0..C-1 / C..2C-1 / 2C..3C-1 of to_qkv at every position.
  Tensor Forward2d(const Tensor& x) const {
    const int64_t n = x.size(0), c = x.size(1), h = x.size(2), w = x.size(3);
    Tensor qkv = Conv(norm_->Forward(x), to_qkv_->weight, to_qkv_->bias, {1, 1}, {0, 0});
    auto parts = qkv.permute({0, 2, 3, 1}).reshape({n, h * w, 3 * c}).chunk(3, -1);
    Tensor scores = torch::matmul(parts[0], parts[1].transpose(1, 2)).mul_(1.0 / std::sqrt(static_cast<double>(dim_)));
    // Softmax at least in float32 so bf16/fp16 models keep a well-conditioned normaliser.
    const auto dtype = scores.scalar_type();
    const bool reduced = dtype == torch::kBFloat16 || dtype == torch::kFloat16;
    Tensor probs = torch::softmax(scores, -1, reduced ? torch::kFloat32 : dtype).to(dtype);
    Tensor out = torch::matmul(probs, parts[2]).view({n, h, w, c}).permute({0, 3, 1, 2});
    return x + Conv(out, proj_->weight, proj_->bias, {1, 1}, {0, 0});
  }

  Tensor Forward3d(const Tensor& x) const { return UnfoldTime(Forward2d(FoldTime(x)), x.size(0)); }

 private:
  int64_t dim_;
  std::shared_ptr<ChannelRmsNormImpl> norm_;
  std::shared_ptr<Conv2dImpl> to_qkv_, proj_;
};

// Official Down_ResidualBlock: residual blocks (+ a Resample unless it is the last stage) as the
// children of `downsamples`, plus the parameter-free AvgDown shortcut from the block input.
class DownBlockImpl : public torch::nn::Module {
 public:
  DownBlockImpl(int64_t in, int64_t out, int64_t num_res_blocks, bool temporal, bool spatial)
      : out_(out), ft_(temporal ? 2 : 1), fs_(spatial ? 2 : 1) {
    auto downsamples = register_module("downsamples", std::make_shared<torch::nn::Module>());
    for (int64_t i = 0; i < num_res_blocks; ++i) {
      blocks_.push_back(
          downsamples->register_module(std::to_string(i), std::make_shared<ResidualBlockImpl>(i == 0 ? in : out, out)));
    }
    if (spatial) {
      resample_ =
          downsamples->register_module(std::to_string(num_res_blocks), std::make_shared<ResampleImpl>(out, temporal));
    }
  }

  Tensor Forward2d(const Tensor& x) const {
    Tensor y = x;
    for (const auto& block : blocks_) y = block->Forward2d(y);
    if (resample_) y = resample_->Forward2d(y);
    return y.add_(AvgDown(x.unsqueeze(2), out_, ft_, fs_).squeeze(2));
  }

  Tensor Forward3d(const Tensor& x, FeatureCache& cache) const {
    Tensor y = x;
    for (const auto& block : blocks_) y = block->Forward3d(y, cache);
    if (resample_) y = resample_->Forward3d(y, cache);
    return y.add_(AvgDown(x, out_, ft_, fs_));
  }

 private:
  int64_t out_, ft_, fs_;
  std::vector<std::shared_ptr<ResidualBlockImpl>> blocks_;
  std::shared_ptr<ResampleImpl> resample_;
};

// Official Encoder3d_38: conv1 (12 -> dim), the down blocks, middle (res, attention, res) and
// head (RMS, SiLU, conv to 2*z_dim).
class EncoderBodyImpl : public torch::nn::Module {
 public:
  explicit EncoderBodyImpl(const VaeConfig& config) {
    std::vector<int64_t> dims{config.base_dim};
    for (int m : config.dim_mult) dims.push_back(static_cast<int64_t>(config.base_dim) * m);
    const int64_t out = dims.back();
    const size_t stages = config.dim_mult.size();
    conv1_ = register_module("conv1", std::make_shared<CausalConvImpl>(12, dims[0], 3, 3, 2));
    auto downsamples = register_module("downsamples", std::make_shared<torch::nn::Module>());
    for (size_t i = 0; i < stages; ++i) {
      const bool temporal = i < config.temporal_downsample.size() && config.temporal_downsample[i];
      down_.push_back(downsamples->register_module(
          std::to_string(i), std::make_shared<DownBlockImpl>(dims[i], dims[i + 1], config.num_res_blocks, temporal,
                                                             /*spatial=*/i + 1 != stages)));
    }
    auto middle = register_module("middle", std::make_shared<torch::nn::Module>());
    mid0_ = middle->register_module("0", std::make_shared<ResidualBlockImpl>(out, out));
    attn_ = middle->register_module("1", std::make_shared<AttentionBlockImpl>(out));
    mid2_ = middle->register_module("2", std::make_shared<ResidualBlockImpl>(out, out));
    auto head = register_module("head", std::make_shared<torch::nn::Module>());
    head_norm_ = head->register_module("0", std::make_shared<ChannelRmsNormImpl>(out, 3));
    head_conv_ = head->register_module("2", std::make_shared<CausalConvImpl>(out, 2 * config.z_dim, 3, 3, 2));
  }

  // x [N, 12, H/2, W/2] (patchified) -> [N, 2*z_dim, H/16, W/16].
  Tensor Forward2d(const Tensor& x) const {
    Tensor y = conv1_->Forward2d(x);
    for (const auto& block : down_) y = block->Forward2d(y);
    y = mid2_->Forward2d(attn_->Forward2d(mid0_->Forward2d(y)));
    return head_conv_->Forward2d(head_norm_->ForwardSilu(y));
  }

  // One chunk x [B, 12, T, H/2, W/2]; `cache` carries the state from the previous chunks.
  Tensor Forward3d(const Tensor& x, FeatureCache& cache) const {
    Tensor y = conv1_->Forward3d(x, &cache.Next());
    for (const auto& block : down_) y = block->Forward3d(y, cache);
    y = mid0_->Forward3d(y, cache);
    y = attn_->Forward3d(y);
    y = mid2_->Forward3d(y, cache);
    return head_conv_->Forward3d(head_norm_->ForwardSilu(y), &cache.Next());
  }

 private:
  std::shared_ptr<CausalConvImpl> conv1_, head_conv_;
  std::vector<std::shared_ptr<DownBlockImpl>> down_;
  std::shared_ptr<ResidualBlockImpl> mid0_, mid2_;
  std::shared_ptr<AttentionBlockImpl> attn_;
  std::shared_ptr<ChannelRmsNormImpl> head_norm_;
};

}  // namespace vae_detail

namespace {

void Require(bool ok, const std::string& message) {
  if (!ok) throw std::invalid_argument("VaeConfig: " + message);
}

// Same values as Patchify2x2, laid out channels-last: the 2D convolutions run fastest on CPU in
// that layout, and the rearrangement needs one copy either way.
torch::Tensor PatchifyChannelsLast(const torch::Tensor& x) {
  const int64_t b = x.size(0), c = x.size(1), h = x.size(2) / 2, w = x.size(3) / 2;
  return x.reshape({b, c, h, 2, w, 2})
      .permute({0, 2, 4, 1, 5, 3})  // b, h, w, c, w_off, h_off
      .contiguous()
      .view({b, h, w, 4 * c})
      .permute({0, 3, 1, 2});
}

}  // namespace

torch::Tensor Patchify2x2(const torch::Tensor& x) {
  if (x.dim() == 4) {
    if (x.size(2) % 2 || x.size(3) % 2) throw std::invalid_argument("Patchify2x2: H and W must be even");
    const int64_t b = x.size(0), c = x.size(1), h = x.size(2) / 2, w = x.size(3) / 2;
    return x.reshape({b, c, h, 2, w, 2}).permute({0, 1, 5, 3, 2, 4}).reshape({b, 4 * c, h, w});
  }
  if (x.dim() == 5) {
    if (x.size(3) % 2 || x.size(4) % 2) throw std::invalid_argument("Patchify2x2: H and W must be even");
    const int64_t b = x.size(0), c = x.size(1), t = x.size(2), h = x.size(3) / 2, w = x.size(4) / 2;
    return x.reshape({b, c, t, h, 2, w, 2}).permute({0, 1, 6, 4, 2, 3, 5}).reshape({b, 4 * c, t, h, w});
  }
  throw std::invalid_argument("Patchify2x2: expected a 4D [B,C,H,W] or 5D [B,C,T,H,W] tensor, got " +
                              std::to_string(x.dim()) + "D");
}

VaeEncoderImpl::VaeEncoderImpl(const VaeConfig& config) : config_(config) {
  Require(config.z_dim == kLatentChannels,
          "z_dim must be 48 (the published latent mean/std have 48 channels), got " + std::to_string(config.z_dim));
  Require(config.base_dim > 0, "base_dim must be > 0");
  Require(!config.dim_mult.empty(), "dim_mult must not be empty");
  for (int m : config.dim_mult) Require(m > 0, "dim_mult entries must be > 0");
  Require(config.num_res_blocks > 0, "num_res_blocks must be > 0");
  const size_t stages = config.dim_mult.size();
  for (size_t i = 0; i < config.temporal_downsample.size(); ++i) {
    // The official class would build a temporal shortcut without a temporal main path there.
    Require(!config.temporal_downsample[i] || i + 1 < stages,
            "temporal_downsample[" + std::to_string(i) + "] is true for a stage without downsampling");
  }
  // AvgDown groups in * factor channels into out channels.
  for (size_t i = 0; i < stages; ++i) {
    const int64_t in = static_cast<int64_t>(config.base_dim) * (i == 0 ? 1 : config.dim_mult[i - 1]);
    const int64_t out = static_cast<int64_t>(config.base_dim) * config.dim_mult[i];
    const bool temporal = i < config.temporal_downsample.size() && config.temporal_downsample[i];
    const int64_t factor = (temporal ? 2 : 1) * (i + 1 < stages ? 4 : 1);
    Require((in * factor) % out == 0, "dim_mult[" + std::to_string(i) + "]: the shortcut cannot average " +
                                          std::to_string(in * factor) + " channels into " + std::to_string(out));
  }
  spatial_factor_ = int64_t{2} << (stages - 1);
  temporal_factor_ = 1;
  for (size_t i = 0; i + 1 < stages && i < config.temporal_downsample.size(); ++i) {
    if (config.temporal_downsample[i]) temporal_factor_ *= 2;
  }

  encoder_ = register_module("encoder", std::make_shared<vae_detail::EncoderBodyImpl>(config));
  conv1_ = register_module("conv1",
                           std::make_shared<vae_detail::CausalConvImpl>(2 * config.z_dim, 2 * config.z_dim, 1, 1, 0));
  mean_ = LatentsMean();
  inv_std_ = LatentsStd().reciprocal();  // The official code multiplies by a float32 1/std.
}

torch::Tensor VaeEncoderImpl::LatentsMean() { return ConstantTensor(kLatentsMean); }
torch::Tensor VaeEncoderImpl::LatentsStd() { return ConstantTensor(kLatentsStd); }

void VaeEncoderImpl::to(torch::Device device, torch::Dtype dtype, bool non_blocking) {
  torch::nn::Module::to(device, dtype, non_blocking);
  mean_ = mean_.to(device);
  inv_std_ = inv_std_.to(device);
}
void VaeEncoderImpl::to(torch::Dtype dtype, bool non_blocking) { torch::nn::Module::to(dtype, non_blocking); }
void VaeEncoderImpl::to(torch::Device device, bool non_blocking) {
  torch::nn::Module::to(device, non_blocking);
  mean_ = mean_.to(device);
  inv_std_ = inv_std_.to(device);
}

void VaeEncoderImpl::CheckSpatial(const torch::Tensor& x, const char* what) const {
  const int64_t h = x.size(-2), w = x.size(-1);
  if (h <= 0 || w <= 0 || h % spatial_factor_ || w % spatial_factor_) {
    throw std::invalid_argument(std::string(what) + ": H and W must be positive multiples of " +
                                std::to_string(spatial_factor_) + ", got " + std::to_string(h) + "x" +
                                std::to_string(w));
  }
  if (x.size(1) != 3) {
    throw std::invalid_argument(std::string(what) + ": expected 3 colour channels in dim 1, got " +
                                std::to_string(x.size(1)));
  }
  if (!x.is_floating_point()) throw std::invalid_argument(std::string(what) + ": expected a floating-point tensor");
}

torch::Tensor VaeEncoderImpl::Mu2d(const torch::Tensor& images) const {
  if (images.dim() != 4) {
    throw std::invalid_argument("VaeEncoder::EncodeImages: expected [N,3,H,W], got " + std::to_string(images.dim()) +
                                "D");
  }
  CheckSpatial(images, "VaeEncoder::EncodeImages");
  torch::NoGradGuard no_grad;
  const auto& w = conv1_->weight;
  torch::Tensor x = PatchifyChannelsLast(images.to(w.device(), w.scalar_type()));
  torch::Tensor y = encoder_->Forward2d(x);
  const int64_t z = config_.z_dim;
  torch::Tensor mu = vae_detail::Conv(y, w.narrow(0, 0, z).select(2, 0), conv1_->bias.narrow(0, 0, z), {1, 1}, {0, 0});
  return mu.contiguous();
}

torch::Tensor VaeEncoderImpl::Mu3d(const torch::Tensor& video) const {
  if (video.dim() != 5) {
    throw std::invalid_argument("VaeEncoder::EncodeVideo: expected [B,3,T,H,W], got " + std::to_string(video.dim()) +
                                "D");
  }
  CheckSpatial(video, "VaeEncoder::EncodeVideo");
  const int64_t frames = video.size(2);
  if (frames < 1 || (frames - 1) % temporal_factor_) {
    throw std::invalid_argument("VaeEncoder::EncodeVideo: T must be 1 + " + std::to_string(temporal_factor_) +
                                "*k, got " + std::to_string(frames));
  }
  torch::NoGradGuard no_grad;
  const auto& w = conv1_->weight;
  torch::Tensor x = Patchify2x2(video.to(w.device(), w.scalar_type()));
  vae_detail::FeatureCache cache;
  std::vector<torch::Tensor> outs;
  for (int64_t start = 0; start < frames; start += (start == 0 ? 1 : temporal_factor_)) {
    cache.next = 0;
    outs.push_back(encoder_->Forward3d(x.narrow(2, start, start == 0 ? 1 : temporal_factor_), cache));
  }
  const int64_t z = config_.z_dim;
  return vae_detail::Conv(torch::cat(outs, 2), w.narrow(0, 0, z), conv1_->bias.narrow(0, 0, z), {1, 1, 1}, {0, 0, 0});
}

torch::Tensor VaeEncoderImpl::Normalize(const torch::Tensor& mu) const {
  if ((mu.dim() != 4 && mu.dim() != 5) || mu.size(1) != config_.z_dim) {
    throw std::invalid_argument("VaeEncoder::Normalize: expected [B," + std::to_string(config_.z_dim) +
                                ",(T,)H,W] latents");
  }
  std::vector<int64_t> shape(mu.dim(), 1);
  shape[1] = config_.z_dim;
  auto opts = mu.options();
  return (mu - mean_.to(opts).view(shape)) * inv_std_.to(opts).view(shape);
}

torch::Tensor VaeEncoderImpl::EncodeImages(const torch::Tensor& images) const { return Normalize(Mu2d(images)); }
torch::Tensor VaeEncoderImpl::EncodeImagesMu(const torch::Tensor& images) const { return Mu2d(images); }
torch::Tensor VaeEncoderImpl::EncodeVideo(const torch::Tensor& video) const { return Normalize(Mu3d(video)); }
torch::Tensor VaeEncoderImpl::EncodeVideoMu(const torch::Tensor& video) const { return Mu3d(video); }

void LoadVaeWeights(VaeEncoderImpl& vae, const TensorMap& tensors, const std::string& what) {
  static const std::string kModelPrefix = "model.";
  bool all_prefixed = !tensors.empty();
  for (const auto& item : tensors) all_prefixed = all_prefixed && StartsWith(item.first, kModelPrefix);
  TensorMap encoder_only;
  for (const auto& [key, tensor] : tensors) {
    std::string name = all_prefixed ? key.substr(kModelPrefix.size()) : key;
    if (StartsWith(name, "decoder.") || StartsWith(name, "conv2.")) continue;  // Decoder side: not built.
    encoder_only.emplace(std::move(name), tensor);
  }
  LoadStrict(vae, encoder_only, what);
}

}  // namespace stwam
