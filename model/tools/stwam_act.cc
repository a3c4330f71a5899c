// stwam-act: runs Policy::Act once on queries read from a safetensors file and writes the chunks,
// so that another implementation (scripts/bench-official.py, the official Python code) can be
// compared with this one on the same inputs and the same initial noise.
//
//   stwam-act --model_dir=DIR --inputs=IN.safetensors --out=OUT.safetensors [--threads=N]
//             [--no_static_cache] [--one_by_one]
//
// IN (float32 unless noted; B queries):
//   image [B, 3, H, W] in [-1, 1]    state [B, state_dim] (raw; normalized with the dataset stats)
//   context [B, max_length, text_dim] (precomputed text context; the text encoder is not run)
//   noise_seed [B] int64              history_dino [B, dino_dim, T, h, w] (optional; CAIR only)
// OUT: actions [B, horizon, action_dim] (un-normalized) and current_dino [B, dino_dim, h, w] from one
// batched Act call; with --one_by_one also actions_one_by_one (B separate Act calls).
#include <torch/torch.h>

#include <cstdio>
#include <iostream>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "model/cpu_threads.h"
#include "model/io/safetensors.h"
#include "model/policy.h"

namespace {

struct Flags {
  std::string model_dir;
  std::string inputs;
  std::string out;
  int threads = 0;
  bool static_cache = true;
  bool one_by_one = false;
};

[[noreturn]] void Usage(const std::string& error) {
  if (!error.empty()) std::cerr << "stwam-act: " << error << "\n\n";
  std::cerr << "usage: stwam-act --model_dir=DIR --inputs=IN.safetensors --out=OUT.safetensors [--threads=N]\n"
               "                 [--no_static_cache] [--one_by_one]\n"
               "IN holds image [B,3,H,W], state [B,S], context [B,L,D], noise_seed [B] (int64) and optionally\n"
               "history_dino [B,D,T,h,w]; OUT gets actions [B,horizon,action_dim] and current_dino [B,D,h,w].\n";
  std::exit(error.empty() ? 0 : 2);
}

Flags ParseFlags(int argc, char** argv) {
  Flags f;
  for (int i = 1; i < argc; ++i) {
    std::string arg = argv[i];
    if (arg == "--help" || arg == "-h") Usage("");
    if (arg.rfind("--", 0) != 0) Usage("unexpected argument " + arg);
    auto eq = arg.find('=');
    std::string key = arg.substr(2, eq == std::string::npos ? std::string::npos : eq - 2);
    std::string value = eq == std::string::npos ? "" : arg.substr(eq + 1);
    if (key == "model_dir")
      f.model_dir = value;
    else if (key == "inputs")
      f.inputs = value;
    else if (key == "out")
      f.out = value;
    else if (key == "threads")
      try {
        f.threads = std::stoi(value);
      } catch (const std::exception&) {
        Usage("--threads needs an integer, got '" + value + "'");
      }
    else if (key == "no_static_cache")
      f.static_cache = false;
    else if (key == "one_by_one")
      f.one_by_one = true;
    else
      Usage("unknown flag --" + key);
  }
  if (f.model_dir.empty() || f.inputs.empty() || f.out.empty()) Usage("--model_dir, --inputs and --out are required");
  return f;
}

const torch::Tensor& Need(const stwam::TensorMap& m, const std::string& name, const std::string& file) {
  auto it = m.find(name);
  if (it == m.end()) throw std::runtime_error(file + ": no tensor '" + name + "'");
  return it->second;
}

}  // namespace

int main(int argc, char** argv) {
  Flags flags = ParseFlags(argc, argv);
  try {
    torch::NoGradGuard no_grad;
    stwam::ConfigureCpuThreads(flags.threads);
    stwam::PolicyOptions options;
    options.static_cache = flags.static_cache;
    auto policy = stwam::Policy::Load(flags.model_dir, options);

    const auto in = stwam::ReadSafetensors(flags.inputs).tensors;
    const auto image = Need(in, "image", flags.inputs).to(torch::kFloat32);
    const auto state = Need(in, "state", flags.inputs).to(torch::kFloat32);
    const auto context = Need(in, "context", flags.inputs).to(torch::kFloat32);
    const auto seeds = Need(in, "noise_seed", flags.inputs).to(torch::kInt64);
    const bool has_history = in.count("history_dino") > 0;
    const int64_t b = image.size(0);
    if (state.size(0) != b || context.size(0) != b || seeds.numel() != b)
      throw std::runtime_error(flags.inputs + ": image, state, context and noise_seed must have the same batch size");

    std::vector<stwam::PolicyQuery> batch(static_cast<size_t>(b));
    for (int64_t i = 0; i < b; ++i) {
      auto& q = batch[static_cast<size_t>(i)];
      q.image = image[i].contiguous();
      q.state = state[i].contiguous();
      if (has_history) q.history_dino = in.at("history_dino")[i].to(torch::kFloat32).contiguous();
      auto text = std::make_shared<stwam::TextContext>();
      text->instruction = "(precomputed context " + std::to_string(i) + ")";
      text->context = context[i].contiguous();
      q.text = text;
      q.noise_seed = static_cast<uint64_t>(seeds[i].item<int64_t>());
    }

    auto out = policy->Act(batch);
    stwam::TensorMap result = {{"actions", out.actions}, {"current_dino", out.current_dino}};
    std::map<std::string, std::string> meta = {{"batch_total_ms", std::to_string(out.timings.total)}};
    if (flags.one_by_one) {
      std::vector<torch::Tensor> single;
      for (const auto& q : batch) single.push_back(policy->Act({q}).actions);
      result["actions_one_by_one"] = torch::cat(single);
      const double diff = (result["actions_one_by_one"] - out.actions).abs().max().item<double>();
      meta["batched_vs_one_by_one_max_abs"] = std::to_string(diff);
    }
    stwam::WriteSafetensors(flags.out, result, meta);
    std::string shape;
    for (auto d : out.actions.sizes()) shape += (shape.empty() ? "" : "x") + std::to_string(d);
    std::printf("stwam-act: %lld queries, actions %s, batched Act %.1f ms -> %s\n", static_cast<long long>(b),
                shape.c_str(), out.timings.total, flags.out.c_str());
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "stwam-act: %s\n", e.what());
    return 1;
  }
}
