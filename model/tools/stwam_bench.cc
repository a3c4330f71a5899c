// stwam-bench: per-stage latency of the ST-WAM action path, and parameter counts.
//
//   stwam-bench --preset=demo --batch=4 --iters=20
//   stwam-bench --model_dir=models/default --device=cuda --dtype=bf16 --json
//   stwam-bench --preset=paper-libero --count_params
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <iostream>
#include <map>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "common/flags.h"
#include "model/config.h"
#include "model/cpu_threads.h"
#include "model/param_count.h"
#include "model/policy.h"

ABSL_FLAG(std::string, preset, "",
          "preset with random weights: paper-libero, paper-robotwin, tiny, demo (tiny when neither --model_dir nor "
          "--config is given)");
ABSL_FLAG(std::string, model_dir, "", "model directory to load (config.json, dataset stats, weights)");
ABSL_FLAG(std::string, config, "", "config.json to run with random weights (any size, no weight files)");
ABSL_FLAG(std::string, device, "cpu", "torch device: cpu, cuda or cuda:N");
ABSL_FLAG(std::string, dtype, "fp32", "compute dtype: fp32, bf16 or fp16 (or float32, bfloat16, float16)");
ABSL_FLAG(int, batch, 1, "queries per Act call (>= 1)");
ABSL_FLAG(int, iters, 20, "timed Act calls (>= 1)");
ABSL_FLAG(int, warmup, 3, "untimed Act calls before them (>= 0)");
ABSL_FLAG(int, threads, 0, "LibTorch intra-op threads (0: the CPUs this process may use)");
ABSL_FLAG(bool, no_static_cache, false, "recompute the prefix K/V at every denoising step");
ABSL_FLAG(bool, json, false, "print one JSON report instead of the table");
ABSL_FLAG(bool, count_params, false, "print the parameter counts of the config (nothing allocated) and exit");
ABSL_FLAG(bool, cair, false, "turn CAIR (and its Qwen3-VL) on for a preset or --config that has it off (tiny, demo)");

namespace {

constexpr char kUsage[] =
    "Per-stage latency of the ST-WAM action path, and parameter counts.\n"
    "  stwam-bench --preset=demo --batch=4 --iters=20\n"
    "  stwam-bench --model_dir=models/default --device=cuda --dtype=bf16 --json\n"
    "  stwam-bench --preset=paper-libero --count_params";

// The settings of one timed run, from the flags (checked by FlagsOrExit).
struct RunSettings {
  std::string device, dtype;
  int batch = 1, iters = 20, warmup = 3, threads = 0;
  bool static_cache = true, json = false;
};

// Checks the flags that go together and the numeric limits; exits 2 naming the problem.
RunSettings FlagsOrExit() {
  const bool model_dir = !absl::GetFlag(FLAGS_model_dir).empty();
  if (model_dir + !absl::GetFlag(FLAGS_config).empty() + !absl::GetFlag(FLAGS_preset).empty() > 1) {
    stwam::FlagError("give one of --preset, --model_dir and --config");
  }
  if (absl::GetFlag(FLAGS_cair) && model_dir) stwam::FlagError("--cair applies to presets and --config only");
  RunSettings r;
  r.device = absl::GetFlag(FLAGS_device);
  r.dtype = absl::GetFlag(FLAGS_dtype);
  try {
    stwam::ParseDtype(r.dtype);
  } catch (const std::invalid_argument& e) {
    stwam::FlagError(std::string("--") + e.what());
  }
  r.batch = stwam::GetFlagAtLeast(FLAGS_batch, 1);
  r.iters = stwam::GetFlagAtLeast(FLAGS_iters, 1);
  r.warmup = stwam::GetFlagAtLeast(FLAGS_warmup, 0);
  r.threads = stwam::GetFlagAtLeast(FLAGS_threads, 0);
  r.static_cache = !absl::GetFlag(FLAGS_no_static_cache);
  r.json = absl::GetFlag(FLAGS_json);
  return r;
}

// --model_dir's config, --config's or the preset's (tiny by default), with CAIR on for --cair.
// Throws what loading the config throws.
stwam::ModelConfig ConfigFromFlags() {
  const std::string model_dir = absl::GetFlag(FLAGS_model_dir), file = absl::GetFlag(FLAGS_config),
                    preset = absl::GetFlag(FLAGS_preset);
  stwam::ModelConfig config = !model_dir.empty() ? stwam::LoadConfigFile(model_dir + "/config.json")
                              : !file.empty()    ? stwam::LoadConfigFile(file)
                                                 : stwam::PresetConfig(preset.empty() ? "tiny" : preset);
  if (absl::GetFlag(FLAGS_cair)) {
    config.cair.enabled = true;
    config.Validate();
  }
  return config;
}

struct Summary {
  double mean = 0, median = 0, p90 = 0;
};

Summary Summarize(std::vector<double> v) {
  Summary s;
  if (v.empty()) return s;
  std::sort(v.begin(), v.end());
  for (double x : v) s.mean += x;
  s.mean /= static_cast<double>(v.size());
  s.median = v[v.size() / 2];
  s.p90 = v[std::min(v.size() - 1, static_cast<size_t>(0.9 * static_cast<double>(v.size())))];
  return s;
}

std::string Human(int64_t n) {
  char buf[32];
  if (n >= 1000000000)
    std::snprintf(buf, sizeof(buf), "%.3fB", static_cast<double>(n) / 1e9);
  else if (n >= 1000000)
    std::snprintf(buf, sizeof(buf), "%.2fM", static_cast<double>(n) / 1e6);
  else
    std::snprintf(buf, sizeof(buf), "%.1fK", static_cast<double>(n) / 1e3);
  return buf;
}

int CountParams(const stwam::ModelConfig& config, bool json) {
  auto counts = stwam::CountParameters(config);
  if (json) {
    nlohmann::json out = nlohmann::json::object();
    for (const auto& c : counts) out[c.name] = c.count;
    std::cout << out.dump(2) << "\n";
    return 0;
  }
  std::printf("parameters of %s (from the config; nothing allocated)\n", config.name.c_str());
  int64_t trainable = 0;
  for (const auto& c : counts) {
    std::printf("  %-26s %15lld  (%s)\n", c.name.c_str(), static_cast<long long>(c.count), Human(c.count).c_str());
    if (c.trainable) trainable += c.count;
  }
  std::printf("  %-26s %15lld  (%s)\n", "trainable total", static_cast<long long>(trainable), Human(trainable).c_str());
  std::printf("  (the Wan2.2 VAE encoder is frozen and not counted)\n");
  return 0;
}

using StageTimes = std::map<std::string, std::vector<double>>;

// Milliseconds of each stage over r.iters Act calls on r.batch random queries after r.warmup
// untimed ones, and of encoding an instruction ("text"); progress on stderr unless r.json.
StageTimes TimeStages(stwam::Policy& policy, const stwam::ModelConfig& config, const RunSettings& r) {
  // Text is encoded once per instruction (cached by the server), so it is timed on its own.
  std::vector<double> text_ms;
  std::shared_ptr<const stwam::TextContext> text;
  for (int i = 0; i < std::max(3, r.warmup); ++i) {
    auto t0 = std::chrono::steady_clock::now();
    text = policy.EncodeInstruction("put the red block on the green plate " + std::to_string(i));
    text_ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
  }

  torch::manual_seed(1);
  std::vector<stwam::PolicyQuery> batch(static_cast<size_t>(r.batch));
  for (size_t i = 0; i < batch.size(); ++i) {
    auto& q = batch[i];
    q.image = torch::rand({3, config.image_height, config.image_width}) * 2 - 1;
    q.state = torch::randn({config.state_dim}) * 0.1;
    q.history_dino =
        torch::randn({config.dino.embed_dim, config.HistoryFrames(), config.DinoGridHeight(), config.DinoGridWidth()});
    q.text = text;
    q.noise_seed = i;
    // With CAIR the policy runs its Qwen3-VL on the image and instruction (the `vlm` stage).
  }

  std::map<std::string, std::vector<double>> stages;
  const int total = r.warmup + r.iters;
  for (int it = 0; it < total; ++it) {
    auto out = policy.Act(batch);
    if (it < r.warmup) continue;
    const auto& t = out.timings;
    stages["vae"].push_back(t.vae);
    stages["dino"].push_back(t.dino);
    stages["vlm"].push_back(t.vlm);
    stages["cair"].push_back(t.cair);
    stages["prefill"].push_back(t.prefill);
    stages["denoise"].push_back(t.denoise);
    stages["total"].push_back(t.total);
    if (!r.json) std::fprintf(stderr, "\r  iteration %d/%d: %.1f ms", it - r.warmup + 1, r.iters, t.total);
  }
  if (!r.json) std::fprintf(stderr, "\n");
  stages["text"] = std::vector<double>(text_ms.begin() + 1, text_ms.end());
  return stages;
}

// Prints the table (or with r.json one JSON report) of the stage times.
void Report(const stwam::ModelConfig& config, const RunSettings& r, const stwam::CpuThreads& cpu_threads,
            const StageTimes& stages) {
  const std::vector<std::string> order = {"text", "vae", "dino", "vlm", "cair", "prefill", "denoise", "total"};
  nlohmann::json report = {
      {"model", config.name},
      {"device", r.device},
      {"dtype", r.dtype},
      {"batch", r.batch},
      {"iters", r.iters},
      {"static_cache", r.static_cache},
      {"threads", cpu_threads.intra_op},
      {"blas",
       {{"kind", cpu_threads.blas_kind}, {"threads", cpu_threads.blas}, {"library", cpu_threads.blas_library}}}};
  for (const auto& name : order) {
    auto s = Summarize(stages.at(name));
    report["stages_ms"][name] = {{"mean", s.mean}, {"median", s.median}, {"p90", s.p90}};
  }
  const double total_median = Summarize(stages.at("total")).median;
  report["chunks_per_second"] = total_median > 0 ? 1000.0 * r.batch / total_median : 0.0;
  if (r.json) {
    std::cout << report.dump(2) << "\n";
    return;
  }
  std::printf("%s  device=%s dtype=%s batch=%d static_cache=%s threads=%d iters=%d (after %d warm-up)\n",
              config.name.c_str(), r.device.c_str(), r.dtype.c_str(), r.batch, r.static_cache ? "on" : "off",
              cpu_threads.intra_op, r.iters, r.warmup);
  std::printf("  CPU threads: %s\n", stwam::Describe(cpu_threads).c_str());
  std::printf("  %-8s %10s %10s %10s\n", "stage", "mean ms", "median ms", "p90 ms");
  for (const auto& name : order) {
    auto s = Summarize(stages.at(name));
    std::printf("  %-8s %10.2f %10.2f %10.2f\n", name.c_str(), s.mean, s.median, s.p90);
  }
  std::printf("  throughput: %.2f chunks/s (text encoded once per instruction, not in total)\n",
              report["chunks_per_second"].get<double>());
}

}  // namespace

int main(int argc, char** argv) {
  stwam::ParseFlags(argc, argv, kUsage);
  const RunSettings r = FlagsOrExit();
  try {
    const stwam::ModelConfig config = ConfigFromFlags();
    if (absl::GetFlag(FLAGS_count_params)) return CountParams(config, r.json);
    stwam::PolicyOptions options;
    options.device = torch::Device(r.device);
    options.dtype = stwam::ParseDtype(r.dtype);
    options.static_cache = r.static_cache;
    const stwam::CpuThreads cpu_threads = stwam::ConfigureCpuThreads(r.threads);
    if (!r.json)
      std::fprintf(stderr, "loading %s on %s (%s)...\n", config.name.c_str(), r.device.c_str(), r.dtype.c_str());
    const std::string model_dir = absl::GetFlag(FLAGS_model_dir);
    auto policy = model_dir.empty() ? stwam::Policy::Random(config, /*seed=*/0, options)
                                    : stwam::Policy::Load(model_dir, options);
    Report(config, r, cpu_threads, TimeStages(*policy, config, r));
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "stwam-bench: %s\n", e.what());
    return 1;
  }
}
