// Wall time per stage of one model call (the whole batch), in milliseconds. Torch-free: the policy
// fills it, the server passes it through its batcher and metrics, and converts it to the API's
// stwam.v1.Timings in one place (server/policy_service.cc).
#pragma once

namespace stwam {

struct StageTimings {
  double vae = 0, dino = 0, vlm = 0, cair = 0, prefill = 0, denoise = 0, total = 0;
};

}  // namespace stwam
