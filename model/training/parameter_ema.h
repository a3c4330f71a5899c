// An exponential moving average of a model's parameters (Polyak averaging). A short CPU run ends
// on the last step's weights, which carry that step's gradient noise; the average over the last
// ~1/(1 - decay) steps is the usual remedy in diffusion and flow policies.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <vector>

namespace stwam {

class ParameterEma {
 public:
  // Tracks `parameters` (shared tensors, not copied: the live values are read on every Update).
  // Throws std::invalid_argument unless 0 < decay < 1.
  ParameterEma(std::vector<torch::Tensor> parameters, double decay);

  // Folds the parameters' current values into the average. The average is bias-corrected, as
  // Adam's moments are: after n updates it is sum_k decay^(n-k) p_k / sum_k decay^(n-k), so
  // the first update is the parameters themselves rather than a pull towards zero.
  void Update();

  // Exchanges the average and the live values in place; a second call undoes it. The trainer
  // swaps around a save so the written weights are the average.
  void Swap();

  // Restarts the average from `average` (one tensor per parameter, same shapes) after `updates`
  // updates, as on resume. Throws std::invalid_argument if the shapes do not match.
  void Restore(const std::vector<torch::Tensor>& average, int64_t updates);

  const std::vector<torch::Tensor>& average() const { return average_; }
  int64_t updates() const { return updates_; }
  double decay() const { return decay_; }

 private:
  std::vector<torch::Tensor> parameters_;
  std::vector<torch::Tensor> average_;
  double decay_;
  double weight_sum_ = 0;  // sum_k decay^(n-k): the bias correction.
  int64_t updates_ = 0;
};

}  // namespace stwam
