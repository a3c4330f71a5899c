// Real-time chunking (Black, Galliker, Levine 2025, "Real-Time Execution of Action Chunking Flow
// Policies", arXiv 2506.07339): while chunk k executes, chunk k+1 is sampled so that its first d actions
// equal what will already have run and the rest stays consistent with chunk k. These are the pieces the
// sampler and the policy share; the sampling loop itself is ActionDenoiser::DenoiseGuided.
#pragma once

#include <torch/torch.h>

#include <string>
#include <vector>

#include "model/rtc_limits.h"

namespace stwam {

// One query's real-time-chunking request, in the policy's action units (what Act returns).
struct RtcRequest {
  // [n, action_dim] float: the executing chunk's remaining actions, aligned to the new chunk's steps
  // 0..n-1, with delay <= n <= action_horizon.
  torch::Tensor prefix;
  // d: control steps that run before the new chunk arrives; its steps 0..d-1 are frozen to the prefix.
  int64_t delay = 0;
  // s: steps of the new chunk executed before the next switch; the guidance weights reach 0 at H - s.
  int64_t execution_horizon = 0;
};

// The paper's soft mask over the H steps of a chunk (its eq. 5): 1 for i < d, then
// c_i (e^c_i - 1) / (e - 1) with c_i = (H - s - i) / (H - s - d + 1) down to step H - s, 0 from there,
// and 0 from `prefix_length` on (steps the executing chunk does not cover). float32 [H] on the CPU.
// Requires 0 <= d <= s <= H - d and d <= prefix_length (RtcRequestError checks them).
torch::Tensor RtcPrefixWeights(int64_t horizon, int64_t delay, int64_t execution_horizon, int64_t prefix_length);

// The guidance weight at noise level `sigma` (1 = noise, 0 = clean) for this flow's convention,
// x_sigma = (1 - sigma) x0 + sigma noise: min(beta, ((1 - sigma)^2 + sigma^2) / ((1 - sigma) sigma)),
// which is the paper's min(beta, (1 - tau) / (tau r_tau^2)) at tau = 1 - sigma; beta at sigma = 1.
double RtcGuidanceWeight(double sigma, double beta);

// Empty when `request` is valid for chunks of `horizon` x `action_dim` (RtcLimitsError, a [n, action_dim]
// prefix, finite values), else what is wrong, naming the field and the limit.
std::string RtcRequestError(const RtcRequest& request, int64_t horizon, int64_t action_dim);

}  // namespace stwam
