#include "model/mot/attention_mask.h"

#include <stdexcept>
#include <string>

namespace stwam {
namespace {

void RequirePositive(int64_t value, const char* field) {
  if (value <= 0) {
    throw std::invalid_argument(std::string("attention mask: ") + field + " must be positive, got " +
                                std::to_string(value));
  }
}

}  // namespace

torch::Tensor TriBranchAttentionMask(const MaskLayout& layout, const torch::Device& device) {
  RequirePositive(layout.vae_frames, "vae_frames");
  RequirePositive(layout.vae_tokens_per_frame, "vae_tokens_per_frame");
  RequirePositive(layout.dino_frames, "dino_frames");
  RequirePositive(layout.dino_tokens_per_frame, "dino_tokens_per_frame");
  if (layout.action_tokens < 0) {
    throw std::invalid_argument("attention mask: action_tokens must be non-negative, got " +
                                std::to_string(layout.action_tokens));
  }
  const int64_t vae_len = layout.VaeLen();
  const int64_t dino_len = layout.DinoLen();
  const int64_t total = layout.TotalLen();

  // Per-token role flags; the mask is then a boolean outer combination of query and key roles,
  // which is equivalent to the official block-by-block assignment.
  auto is_video = torch::zeros({total}, torch::kBool);
  auto is_current = torch::zeros({total}, torch::kBool);
  is_video.slice(0, 0, vae_len + dino_len).fill_(true);
  is_current.slice(0, 0, layout.vae_tokens_per_frame).fill_(true);
  is_current.slice(0, vae_len, vae_len + layout.dino_tokens_per_frame).fill_(true);
  auto is_action = is_video.logical_not();

  auto q_video = is_video.unsqueeze(1), q_current = is_current.unsqueeze(1), q_action = is_action.unsqueeze(1);
  auto k_video = is_video.unsqueeze(0), k_current = is_current.unsqueeze(0), k_action = is_action.unsqueeze(0);
  auto k_video_current = k_video.logical_and(k_current);

  auto current_rows = q_current.logical_and(k_video_current);
  auto future_rows = q_video.logical_and(q_current.logical_not()).logical_and(k_video);
  auto action_rows = q_action.logical_and(k_action.logical_or(k_video_current));
  auto mask = current_rows.logical_or(future_rows).logical_or(action_rows);
  return mask.to(device);
}

}  // namespace stwam
