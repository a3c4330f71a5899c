// stwam-act: runs Policy::Act once on queries read from a safetensors file and writes the chunks,
// so that another implementation (scripts/bench-official.py, the official Python code) can be
// compared with this one on the same inputs and the same initial noise.
//
//   stwam-act --model_dir=DIR --inputs=IN.safetensors --out=OUT.safetensors [--threads=N]
//             [--no_static_cache] [--one_by_one] [--instruction=TEXT]
//
// IN (float32 unless noted; B queries):
//   image [B, 3, H, W] in [-1, 1]    state [B, state_dim] (raw; normalized with the dataset stats)
//   context [B, max_length, text_dim] (precomputed text context; not read with --instruction, which
//   runs the model's text encoder once and gives every query that instruction, as the server does)
//   noise_seed [B] int64              history_dino [B, dino_dim, T, h, w] (optional; CAIR only)
// OUT: actions [B, horizon, action_dim] (un-normalized) and current_dino [B, dino_dim, h, w] from one
// batched Act call; with --one_by_one also actions_one_by_one (B separate Act calls).
#include <torch/torch.h>

#include <cstdio>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "common/flags.h"
#include "model/cpu_threads.h"
#include "model/io/safetensors.h"
#include "model/policy.h"

ABSL_FLAG(std::string, model_dir, "", "model directory to load (required)");
ABSL_FLAG(std::string, inputs, "",
          "safetensors file of the queries (required): image [B,3,H,W], state [B,S], context [B,L,D], noise_seed [B] "
          "(int64) and optionally history_dino [B,D,T,h,w]");
ABSL_FLAG(std::string, out, "",
          "safetensors file to write (required): actions [B,horizon,action_dim] and current_dino [B,D,h,w]");
ABSL_FLAG(int, threads, 0, "LibTorch intra-op threads (0: the CPUs this process may use)");
ABSL_FLAG(bool, no_static_cache, false, "recompute the prefix K/V at every denoising step");
ABSL_FLAG(bool, one_by_one, false, "also run the queries one Act call each (actions_one_by_one)");
ABSL_FLAG(std::string, instruction, "",
          "encode this instruction with the model's text encoder for every query instead of reading 'context'");

namespace {

const torch::Tensor& Need(const stwam::TensorMap& m, const std::string& name, const std::string& file) {
  auto it = m.find(name);
  if (it == m.end()) throw std::runtime_error(file + ": no tensor '" + name + "'");
  return it->second;
}

}  // namespace

int main(int argc, char** argv) {
  stwam::ParseFlags(argc, argv,
                    "Runs Policy::Act once on queries from a safetensors file and writes the chunks.\n"
                    "  stwam-act --model_dir=DIR --inputs=IN.safetensors --out=OUT.safetensors");
  const std::string model_dir = absl::GetFlag(FLAGS_model_dir);
  const std::string inputs = absl::GetFlag(FLAGS_inputs);
  const std::string out_path = absl::GetFlag(FLAGS_out);
  if (model_dir.empty() || inputs.empty() || out_path.empty()) {
    stwam::FlagError("--model_dir, --inputs and --out are required");
  }
  const int threads = stwam::GetFlagAtLeast(FLAGS_threads, 0);
  try {
    torch::NoGradGuard no_grad;
    stwam::ConfigureCpuThreads(threads);
    stwam::PolicyOptions options;
    options.static_cache = !absl::GetFlag(FLAGS_no_static_cache);
    auto policy = stwam::Policy::Load(model_dir, options);

    const auto in = stwam::ReadSafetensors(inputs).tensors;
    const auto image = Need(in, "image", inputs).to(torch::kFloat32);
    const auto state = Need(in, "state", inputs).to(torch::kFloat32);
    const std::string instruction = absl::GetFlag(FLAGS_instruction);
    const auto context = instruction.empty() ? Need(in, "context", inputs).to(torch::kFloat32) : torch::Tensor();
    const auto encoded = instruction.empty() ? nullptr : policy->EncodeInstruction(instruction);
    const auto seeds = Need(in, "noise_seed", inputs).to(torch::kInt64);
    const bool has_history = in.count("history_dino") > 0;
    const int64_t b = image.size(0);
    if (state.size(0) != b || (context.defined() && context.size(0) != b) || seeds.numel() != b)
      throw std::runtime_error(inputs + ": image, state, context and noise_seed must have the same batch size");

    std::vector<stwam::PolicyQuery> batch(static_cast<size_t>(b));
    for (int64_t i = 0; i < b; ++i) {
      auto& q = batch[static_cast<size_t>(i)];
      q.image = image[i].contiguous();
      q.state = state[i].contiguous();
      if (has_history) q.history_dino = in.at("history_dino")[i].to(torch::kFloat32).contiguous();
      if (encoded) {
        q.text = encoded;
      } else {
        auto text = std::make_shared<stwam::TextContext>();
        text->instruction = "(precomputed context " + std::to_string(i) + ")";
        text->context = context[i].contiguous();
        q.text = text;
      }
      q.noise_seed = static_cast<uint64_t>(seeds[i].item<int64_t>());
    }

    auto out = policy->Act(batch);
    stwam::TensorMap result = {{"actions", out.actions}, {"current_dino", out.current_dino}};
    std::map<std::string, std::string> meta = {{"batch_total_ms", std::to_string(out.timings.total)}};
    if (absl::GetFlag(FLAGS_one_by_one)) {
      std::vector<torch::Tensor> single;
      for (const auto& q : batch) single.push_back(policy->Act({q}).actions);
      result["actions_one_by_one"] = torch::cat(single);
      const double diff = (result["actions_one_by_one"] - out.actions).abs().max().item<double>();
      meta["batched_vs_one_by_one_max_abs"] = std::to_string(diff);
    }
    stwam::WriteSafetensors(out_path, result, meta);
    std::string shape;
    for (auto d : out.actions.sizes()) shape += (shape.empty() ? "" : "x") + std::to_string(d);
    std::printf("stwam-act: %lld queries, actions %s, batched Act %.1f ms -> %s\n", static_cast<long long>(b),
                shape.c_str(), out.timings.total, out_path.c_str());
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "stwam-act: %s\n", e.what());
    return 1;
  }
}
