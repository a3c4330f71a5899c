#include "server/policy_backend.h"

#include <torch/torch.h>

#include <chrono>
#include <stdexcept>

#include "model/cpu_threads.h"
#include "model/policy.h"

namespace stwam::server {

namespace {

std::string DtypeName(torch::ScalarType t) {
  switch (t) {
    case torch::kBFloat16:
      return "bfloat16";
    case torch::kFloat16:
      return "float16";
    default:
      return "float32";
  }
}

// Exceptions from the model to statuses: its invalid_argument names the query and field.
absl::Status FromException(const std::exception& e, const char* what) {
  if (dynamic_cast<const std::invalid_argument*>(&e)) return absl::InvalidArgumentError(e.what());
  return absl::InternalError(std::string(what) + ": " + e.what());
}

// A float buffer as a CPU tensor of `sizes` (copied, so the tensor owns its memory).
torch::Tensor ToTensor(const std::vector<float>& v, torch::IntArrayRef sizes) {
  return torch::from_blob(const_cast<float*>(v.data()), sizes, torch::kFloat32).clone();
}

std::shared_ptr<const Latent> ToLatent(const torch::Tensor& t) {
  torch::Tensor c = t.to(torch::kCPU, torch::kFloat32).contiguous();
  return std::make_shared<Latent>(c.data_ptr<float>(), c.data_ptr<float>() + c.numel());
}

class PolicyBackend final : public ModelBackend {
 public:
  PolicyBackend(std::unique_ptr<Policy> policy, std::string device, std::string dtype)
      : policy_(std::move(policy)), device_(std::move(device)), dtype_(std::move(dtype)) {
    const ModelConfig& c = policy_->config();
    latent_sizes_ = {c.dino.embed_dim, c.DinoGridHeight(), c.DinoGridWidth()};
  }

  const ModelConfig& config() const override { return policy_->config(); }
  std::string device() const override { return device_; }
  std::string dtype() const override { return dtype_; }

  absl::StatusOr<std::shared_ptr<const TextContext>> EncodeInstruction(const std::string& instruction) override {
    try {
      torch::NoGradGuard no_grad;
      return policy_->EncodeInstruction(instruction);
    } catch (const std::exception& e) {
      return FromException(e, "text encoder failed");
    }
  }

  absl::StatusOr<std::vector<std::shared_ptr<const Latent>>> EncodeFrames(
      const std::vector<const std::vector<float>*>& images) override {
    try {
      torch::NoGradGuard no_grad;
      torch::Tensor latents = policy_->EncodeHistoryFrames(StackImages(images));
      std::vector<std::shared_ptr<const Latent>> out;
      out.reserve(images.size());
      for (int64_t i = 0; i < latents.size(0); ++i) out.push_back(ToLatent(latents[i]));
      return out;
    } catch (const std::exception& e) {
      return FromException(e, "history encoder failed");
    }
  }

  absl::StatusOr<BatchOutput> Act(const std::vector<QueryInput>& batch) override {
    try {
      torch::NoGradGuard no_grad;
      const auto start = std::chrono::steady_clock::now();
      const ModelConfig& c = policy_->config();
      // Slots that point at the current frame (only with offsets >= 0, or gaps after a failed
      // encode) need its DINO latent before the call; the first step of an episode, where every
      // slot is current, is what an undefined history means to the policy.
      std::vector<const std::vector<float>*> need_current;
      std::vector<size_t> need_index;
      for (size_t i = 0; i < batch.size(); ++i) {
        bool any_current = false, all_current = true;
        for (const auto& h : batch[i].history) {
          if (h) {
            all_current = false;
          } else {
            any_current = true;
          }
        }
        if (any_current && !all_current) {
          need_current.push_back(batch[i].image);
          need_index.push_back(i);
        }
      }
      std::vector<std::shared_ptr<const Latent>> current_latents(batch.size());
      double extra_dino_ms = 0;
      if (!need_current.empty()) {
        const auto t0 = std::chrono::steady_clock::now();
        torch::Tensor l = policy_->EncodeHistoryFrames(StackImages(need_current));
        for (size_t k = 0; k < need_index.size(); ++k) current_latents[need_index[k]] = ToLatent(l[k]);
        extra_dino_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
      }

      std::vector<PolicyQuery> queries(batch.size());
      for (size_t i = 0; i < batch.size(); ++i) {
        const QueryInput& in = batch[i];
        PolicyQuery& q = queries[i];
        q.image = ToTensor(*in.image, {3, c.image_height, c.image_width});
        q.state = ToTensor(*in.state, {static_cast<int64_t>(in.state->size())});
        q.text = in.text;
        q.noise_seed = in.noise_seed;
        if (in.rtc) {
          q.rtc = RtcRequest{ToTensor(in.rtc->prefix, {in.rtc->prefix_steps, c.action_dim}), in.rtc->delay,
                             in.rtc->execution_horizon};
        }
        bool all_current = true;
        for (const auto& h : in.history) all_current = all_current && !h;
        if (!in.history.empty() && !all_current) {
          std::vector<torch::Tensor> slots;
          slots.reserve(in.history.size());
          for (const auto& h : in.history) {
            const Latent& l = h ? *h : *current_latents[i];
            slots.push_back(ToTensor(l, latent_sizes_));
          }
          q.history_dino = torch::stack(slots, /*dim=*/1);  // [dino_dim, T, h, w], oldest first.
        }
      }
      PolicyOutput out = policy_->Act(queries);
      BatchOutput result;
      torch::Tensor actions = out.actions.to(torch::kCPU, torch::kFloat32).contiguous();
      result.outputs.resize(batch.size());
      for (size_t i = 0; i < batch.size(); ++i) {
        torch::Tensor a = actions[static_cast<int64_t>(i)];
        result.outputs[i].actions.assign(a.data_ptr<float>(), a.data_ptr<float>() + a.numel());
        if (out.current_dino.defined()) result.outputs[i].current = ToLatent(out.current_dino[static_cast<int64_t>(i)]);
      }
      result.timings = out.timings;
      result.timings.dino += extra_dino_ms;
      result.timings.total =
          std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start).count();
      return result;
    } catch (const std::exception& e) {
      return FromException(e, "model call failed");
    }
  }

 private:
  torch::Tensor StackImages(const std::vector<const std::vector<float>*>& images) const {
    const ModelConfig& c = policy_->config();
    torch::Tensor t = torch::empty({static_cast<int64_t>(images.size()), 3, c.image_height, c.image_width});
    const int64_t n = 3LL * c.image_height * c.image_width;
    for (size_t i = 0; i < images.size(); ++i) {
      if (static_cast<int64_t>(images[i]->size()) != n) throw std::invalid_argument("image buffer has the wrong size");
      std::copy(images[i]->begin(), images[i]->end(), t.data_ptr<float>() + static_cast<int64_t>(i) * n);
    }
    return t;
  }

  std::unique_ptr<Policy> policy_;
  std::string device_, dtype_;
  std::vector<int64_t> latent_sizes_;
};

}  // namespace

absl::StatusOr<std::unique_ptr<ModelBackend>> CreatePolicyBackend(const PolicyBackendOptions& options) {
  if (options.model_dir.empty() == options.preset.empty()) {
    return absl::InvalidArgumentError("give exactly one of --model_dir and --preset");
  }
  PolicyOptions po;
  try {
    po.dtype = ParseDtype(options.dtype);
  } catch (const std::invalid_argument& e) {
    return absl::InvalidArgumentError(std::string("--") + e.what());
  }
  try {
    po.device = torch::Device(options.device);
  } catch (const std::exception& e) {
    return absl::InvalidArgumentError("--device '" + options.device + "' is not a torch device: " + e.what());
  }
  if (po.device.is_cuda() && !torch::cuda::is_available()) {
    return absl::InvalidArgumentError("--device " + options.device + " requested but CUDA is not available");
  }
  try {
    std::unique_ptr<Policy> policy = options.preset.empty()
                                         ? Policy::Load(options.model_dir, po)
                                         : Policy::Random(PresetConfig(options.preset), options.seed, po);
    return std::unique_ptr<ModelBackend>(
        std::make_unique<PolicyBackend>(std::move(policy), po.device.str(), DtypeName(po.dtype)));
  } catch (const std::invalid_argument& e) {
    return absl::InvalidArgumentError(e.what());
  } catch (const std::exception& e) {
    return absl::InternalError(std::string("loading the model failed: ") + e.what());
  }
}

std::string ConfigureServingThreads(int num_threads) { return Describe(ConfigureCpuThreads(num_threads)); }

}  // namespace stwam::server
