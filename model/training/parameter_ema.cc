#include "model/training/parameter_ema.h"

#include <cmath>
#include <stdexcept>
#include <string>

namespace stwam {

ParameterEma::ParameterEma(std::vector<torch::Tensor> parameters, double decay)
    : parameters_(std::move(parameters)), decay_(decay) {
  if (!(decay > 0.0 && decay < 1.0)) {
    throw std::invalid_argument("EMA decay must be in (0, 1), got " + std::to_string(decay));
  }
  torch::NoGradGuard no_grad;
  for (const auto& p : parameters_) average_.push_back(p.detach().clone());
}

void ParameterEma::Update() {
  torch::NoGradGuard no_grad;
  // With W_n = decay * W_{n-1} + 1, avg_n = (decay * W_{n-1} * avg_{n-1} + p_n) / W_n.
  const double previous = decay_ * weight_sum_;
  weight_sum_ = previous + 1.0;
  const double keep = previous / weight_sum_;
  for (size_t i = 0; i < parameters_.size(); ++i) {
    average_[i].mul_(keep).add_(parameters_[i].detach(), 1.0 - keep);
  }
  ++updates_;
}

void ParameterEma::Swap() {
  torch::NoGradGuard no_grad;
  for (size_t i = 0; i < parameters_.size(); ++i) {
    auto live = parameters_[i].detach().clone();
    parameters_[i].copy_(average_[i]);
    average_[i] = live;
  }
}

void ParameterEma::Restore(const std::vector<torch::Tensor>& average, int64_t updates) {
  if (average.size() != parameters_.size()) {
    throw std::invalid_argument("EMA state has " + std::to_string(average.size()) + " tensors, the model " +
                                std::to_string(parameters_.size()));
  }
  torch::NoGradGuard no_grad;
  for (size_t i = 0; i < average.size(); ++i) {
    if (!average[i].sizes().equals(parameters_[i].sizes())) {
      throw std::invalid_argument("EMA state tensor " + std::to_string(i) + " does not match the model's shape");
    }
    average_[i] = average[i].to(parameters_[i].options()).clone();
  }
  updates_ = updates;
  weight_sum_ = (1.0 - std::pow(decay_, static_cast<double>(updates))) / (1.0 - decay_);
}

}  // namespace stwam
