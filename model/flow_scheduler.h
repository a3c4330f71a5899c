// Continuous-time flow matching with a shifted time grid, as trained and sampled by ST-WAM
// (the official WanContinuousFlowMatchScheduler). Time t = num_train_timesteps * sigma with
// sigma(u) = shift*u / (1 + (shift-1)*u); sigma = 1 is pure noise, sigma = 0 the clean sample.
#pragma once

#include <torch/torch.h>

#include <optional>

namespace stwam {

// One sampling schedule for N Euler steps. Step i feeds `timesteps[i]` to the model and updates
// x <- x + v * deltas[i]; the deltas are negative and sum to -1.
struct InferenceSchedule {
  torch::Tensor timesteps;  // [N]: num_train_timesteps * sigmas[0..N-1].
  torch::Tensor deltas;     // [N]: sigmas[i+1] - sigmas[i].
  torch::Tensor sigmas;     // [N+1], from 1 down to 0; always float32 on the CPU.
};

// Immutable after construction; every method is thread-safe. All tensors are computed with the
// same LibTorch operations, in the same order and precision, as the official Python code, so on
// the CPU they are bit-identical to it.
class FlowMatchScheduler {
 public:
  // Throws std::invalid_argument unless num_train_timesteps > 0 and shift > 0. `eps` guards the
  // training-weight normalisation (official default 1e-10).
  explicit FlowMatchScheduler(int num_train_timesteps = 1000, double shift = 5.0, double eps = 1e-10);

  int num_train_timesteps() const { return num_train_timesteps_; }
  double shift() const { return shift_; }
  // float64 constants of the training weight: the minimum and the mean of the shifted curve
  // over the 1000-point training grid (e^-0.5 and 0.18949... for shift 5).
  double weight_y_min() const { return y_min_; }
  double weight_norm_const() const { return norm_const_; }

  // sigmas [N+1] from u = linspace(1, 0, N+1), on the CPU in `dtype` (float32 is what sampling
  // uses; float64 gives exact reference values). Throws std::invalid_argument if num_steps <= 0
  // or the shift (override or own) is not positive.
  torch::Tensor InferenceSigmas(int num_steps, std::optional<double> shift_override = std::nullopt,
                                torch::Dtype dtype = torch::kFloat32) const;

  // The float32 schedule, computed on the CPU, with timesteps and deltas then cast to
  // `model_options` (dtype and device of the model: a bf16 model gets bf16-rounded timesteps and
  // deltas, exactly as the official code does). Same errors as InferenceSigmas.
  InferenceSchedule Inference(int num_steps, const torch::TensorOptions& model_options = torch::kFloat32,
                              std::optional<double> shift_override = std::nullopt) const;

  // Training loss weight w(t) = (exp(-2((t-T/2)/T)^2) - y_min) / (norm_const + eps), evaluated in
  // float32 on t's device; same shape as `t` (the official code returns a 0-d tensor for one
  // element). w(0) = w(T) = 0, w(T/2) = 2.0764 for shift 5.
  torch::Tensor TrainingWeight(const torch::Tensor& timestep) const;

  // The training time map t = T * sigma(u) for u in [0, 1], computed in float32 on u's device
  // (u is cast to float32 first), with the scheduler's own shift.
  torch::Tensor TimestepFromUniform(const torch::Tensor& u) const;

  // Draws `batch_size` training timesteps: u ~ U[0,1) in float32 on options' device (from
  // `generator` when given), mapped by TimestepFromUniform, then cast to options' dtype.
  // Throws std::invalid_argument if batch_size <= 0.
  torch::Tensor SampleTrainingT(int64_t batch_size, const torch::TensorOptions& options,
                                std::optional<at::Generator> generator = std::nullopt) const;

  // sigma = t / num_train_timesteps, in t's dtype (the official add_noise does this first).
  torch::Tensor SigmaFromTimestep(const torch::Tensor& timestep) const;

  // (1 - sigma) * x0 + sigma * noise. `sigma` is 0-d (shared) or has one entry per batch
  // element (dim 0 of x0); it is cast to x0's dtype and device.
  static torch::Tensor AddNoise(const torch::Tensor& x0, const torch::Tensor& noise, const torch::Tensor& sigma);

  // The flow-matching velocity target noise - x0.
  static torch::Tensor VelocityTarget(const torch::Tensor& x0, const torch::Tensor& noise);

  // One Euler update sample + velocity * delta; `delta` is 0-d or per batch element and is cast
  // to sample's dtype and device.
  static torch::Tensor EulerStep(const torch::Tensor& velocity, const torch::Tensor& delta,
                                 const torch::Tensor& sample);

 private:
  int num_train_timesteps_;
  double shift_;
  double eps_;
  double y_min_ = 0.0;
  double norm_const_ = 0.0;
};

}  // namespace stwam
