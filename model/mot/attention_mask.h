// The joint self-attention mask of ST-WAM's three-branch Mixture-of-Transformers
// (official FastWAMVAEDinoMoT._build_tribranch_attention_mask with both video experts in
// first_frame_causal mode).
#pragma once

#include <torch/torch.h>

#include <cstdint>

namespace stwam {

// Token layout of the joint sequence, in the fixed order VAE | DINO | action. Frame 0 of each
// video branch is the current (clean, t = 0) observation; later frames are noisy futures.
struct MaskLayout {
  int64_t vae_frames = 1;            // Latent frames (a 9-frame clip gives 3).
  int64_t vae_tokens_per_frame = 0;  // After the 1x2x2 patchify.
  int64_t dino_frames = 1;           // DINO frames (one per video frame: 9 in training).
  int64_t dino_tokens_per_frame = 0;
  int64_t action_tokens = 0;

  int64_t VaeLen() const { return vae_frames * vae_tokens_per_frame; }
  int64_t DinoLen() const { return dino_frames * dino_tokens_per_frame; }
  int64_t TotalLen() const { return VaeLen() + DinoLen() + action_tokens; }
};

// BOOL [S, S] with S = layout.TotalLen(); row = query, column = key, true = may attend (pass it
// to SDPA as a boolean mask). Rules:
//  * current-frame VAE/DINO tokens see the current frame of both video branches, nothing else;
//  * future VAE/DINO tokens see every VAE and DINO token (no per-frame alignment between the
//    3 VAE latent frames and the 9 DINO frames);
//  * action tokens see all action tokens and the current frame of both video branches;
//  * no video token sees an action token.
// With one frame per branch (inference) the video rows are true over the video columns and
// false over the action columns, and the action rows are all true (the fixture README's
// "all True" holds only for the static video prefix). Built on the CPU, then moved to
// `device`. Throws std::invalid_argument if a frame or token count is not positive (action_tokens
// may be 0). Thread-safe.
torch::Tensor TriBranchAttentionMask(const MaskLayout& layout, const torch::Device& device = torch::kCPU);

}  // namespace stwam
