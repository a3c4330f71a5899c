#include "model/flow_scheduler.h"

#include <stdexcept>
#include <string>
#include <vector>

namespace stwam {
namespace {

// sigma(u) = s*u / (1 + (s-1)*u), evaluated in u's dtype. The operation order (two scalar
// multiplies, a scalar add, one tensor division) is the official one, which keeps float32
// results bit-identical.
torch::Tensor ShiftedSigma(const torch::Tensor& u, double shift) { return (u * shift) / ((u * (shift - 1.0)) + 1.0); }

// Broadcastable view of a per-batch (or 0-d) coefficient against `like`.
torch::Tensor PerBatch(const torch::Tensor& coeff, const torch::Tensor& like) {
  auto c = coeff.to(like.device(), like.scalar_type());
  if (c.dim() == 0) return c;
  std::vector<int64_t> shape(static_cast<size_t>(like.dim()), 1);
  shape[0] = -1;
  return c.view(shape);
}

double CheckShift(double shift) {
  if (!(shift > 0.0))
    throw std::invalid_argument("flow scheduler: shift must be positive, got " + std::to_string(shift));
  return shift;
}

}  // namespace

FlowMatchScheduler::FlowMatchScheduler(int num_train_timesteps, double shift, double eps)
    : num_train_timesteps_(num_train_timesteps), shift_(shift), eps_(eps) {
  if (num_train_timesteps <= 0) {
    throw std::invalid_argument("flow scheduler: num_train_timesteps must be positive, got " +
                                std::to_string(num_train_timesteps));
  }
  CheckShift(shift);
  // The normalisation constants are taken over the training grid u = 1, 1-1/T, ..., 1/T
  // (u = 0 left out) in float64, as the official code precomputes them.
  const double steps = static_cast<double>(num_train_timesteps_);
  auto u = torch::linspace(1.0, 0.0, num_train_timesteps_ + 1, torch::kFloat64).slice(0, 0, num_train_timesteps_);
  auto t = ShiftedSigma(u, shift_) * steps;
  auto y = torch::exp(((t - steps / 2.0) / steps).pow(2) * -2.0);
  y_min_ = y.min().item<double>();
  norm_const_ = (y - y_min_).mean().item<double>();
}

torch::Tensor FlowMatchScheduler::InferenceSigmas(int num_steps, std::optional<double> shift_override,
                                                  torch::Dtype dtype) const {
  if (num_steps <= 0) {
    throw std::invalid_argument("flow scheduler: num_inference_steps must be positive, got " +
                                std::to_string(num_steps));
  }
  const double shift = CheckShift(shift_override.value_or(shift_));
  auto u = torch::linspace(1.0, 0.0, num_steps + 1, torch::TensorOptions().dtype(dtype));
  return ShiftedSigma(u, shift);
}

InferenceSchedule FlowMatchScheduler::Inference(int num_steps, const torch::TensorOptions& model_options,
                                                std::optional<double> shift_override) const {
  auto sigmas = InferenceSigmas(num_steps, shift_override, torch::kFloat32);
  auto head = sigmas.slice(0, 0, num_steps);
  auto tail = sigmas.slice(0, 1, num_steps + 1);
  auto timesteps = head * static_cast<double>(num_train_timesteps_);
  auto deltas = tail - head;
  const auto device = model_options.device();
  const auto dtype = model_options.dtype().toScalarType();
  return InferenceSchedule{timesteps.to(device, dtype), deltas.to(device, dtype), sigmas};
}

torch::Tensor FlowMatchScheduler::TrainingWeight(const torch::Tensor& timestep) const {
  const double steps = static_cast<double>(num_train_timesteps_);
  auto t = timestep.to(torch::kFloat32);
  auto y = torch::exp(((t - steps / 2.0) / steps).pow(2) * -2.0);
  return (y - y_min_) / (norm_const_ + eps_);
}

torch::Tensor FlowMatchScheduler::TimestepFromUniform(const torch::Tensor& u) const {
  return ShiftedSigma(u.to(torch::kFloat32), shift_) * static_cast<double>(num_train_timesteps_);
}

torch::Tensor FlowMatchScheduler::SampleTrainingT(int64_t batch_size, const torch::TensorOptions& options,
                                                  std::optional<at::Generator> generator) const {
  if (batch_size <= 0) {
    throw std::invalid_argument("flow scheduler: batch_size must be positive, got " + std::to_string(batch_size));
  }
  auto u_options = torch::TensorOptions().dtype(torch::kFloat32).device(options.device());
  auto u = generator ? torch::rand({batch_size}, *generator, u_options) : torch::rand({batch_size}, u_options);
  return TimestepFromUniform(u).to(options.dtype().toScalarType());
}

torch::Tensor FlowMatchScheduler::SigmaFromTimestep(const torch::Tensor& timestep) const {
  return timestep / static_cast<double>(num_train_timesteps_);
}

torch::Tensor FlowMatchScheduler::AddNoise(const torch::Tensor& x0, const torch::Tensor& noise,
                                           const torch::Tensor& sigma) {
  auto s = PerBatch(sigma, x0);
  return (1 - s) * x0 + s * noise;
}

torch::Tensor FlowMatchScheduler::VelocityTarget(const torch::Tensor& x0, const torch::Tensor& noise) {
  return noise - x0;
}

torch::Tensor FlowMatchScheduler::EulerStep(const torch::Tensor& velocity, const torch::Tensor& delta,
                                            const torch::Tensor& sample) {
  return sample + velocity * PerBatch(delta, sample);
}

}  // namespace stwam
