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

#include "model/config.h"
#include "model/cpu_threads.h"
#include "model/param_count.h"
#include "model/policy.h"

namespace {

struct Flags {
  std::string preset;  // Default: tiny.
  std::string model_dir;
  std::string config;
  std::string device = "cpu";
  std::string dtype = "fp32";
  int batch = 1;
  int iters = 20;
  int warmup = 3;
  int threads = 0;
  bool no_static_cache = false;
  bool json = false;
  bool count_params = false;
  bool cair = false;
};

[[noreturn]] void Usage(const std::string& error) {
  if (!error.empty()) std::cerr << "stwam-bench: " << error << "\n\n";
  std::cerr << "usage: stwam-bench [--preset=NAME | --model_dir=DIR | --config=FILE] [--device=cpu|cuda[:N]] "
               "[--dtype=fp32|bf16|fp16]\n"
               "                   [--batch=N] [--iters=N] [--warmup=N] [--threads=N] [--no_static_cache] [--json]\n"
               "                   [--count_params] [--cair]\n"
               "--config runs a config.json with random weights (any size, no weight files)\n"
               "--cair turns CAIR (and its Qwen3-VL) on for a preset that has it off (tiny, demo)\n"
               "presets: paper-libero, paper-robotwin, tiny, demo\n";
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
    auto as_int = [&](int min) {
      try {
        int v = std::stoi(value);
        if (v < min) throw std::out_of_range("");
        return v;
      } catch (const std::exception&) {
        Usage("--" + key + " needs an integer >= " + std::to_string(min) + ", got '" + value + "'");
      }
    };
    if (key == "preset")
      f.preset = value;
    else if (key == "model_dir")
      f.model_dir = value;
    else if (key == "config")
      f.config = value;
    else if (key == "device")
      f.device = value;
    else if (key == "dtype")
      f.dtype = value;
    else if (key == "batch")
      f.batch = as_int(1);
    else if (key == "iters")
      f.iters = as_int(1);
    else if (key == "warmup")
      f.warmup = as_int(0);
    else if (key == "threads")
      f.threads = as_int(0);
    else if (key == "no_static_cache")
      f.no_static_cache = true;
    else if (key == "json")
      f.json = true;
    else if (key == "count_params")
      f.count_params = true;
    else if (key == "cair")
      f.cair = true;
    else
      Usage("unknown flag --" + key);
  }
  return f;
}

torch::ScalarType ParseDtype(const std::string& s) {
  if (s == "fp32" || s == "float32") return torch::kFloat32;
  if (s == "bf16" || s == "bfloat16") return torch::kBFloat16;
  if (s == "fp16" || s == "float16") return torch::kFloat16;
  Usage("unknown --dtype " + s);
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

}  // namespace

int main(int argc, char** argv) {
  Flags flags = ParseFlags(argc, argv);
  try {
    if (!flags.model_dir.empty() + !flags.config.empty() + !flags.preset.empty() > 1)
      Usage("give one of --preset, --model_dir and --config");
    stwam::ModelConfig config = !flags.model_dir.empty() ? stwam::LoadConfigFile(flags.model_dir + "/config.json")
                                : !flags.config.empty()
                                    ? stwam::LoadConfigFile(flags.config)
                                    : stwam::PresetConfig(flags.preset.empty() ? "tiny" : flags.preset);
    if (flags.cair) {
      if (!flags.model_dir.empty()) Usage("--cair applies to presets and --config only");
      config.cair.enabled = true;
      config.Validate();
    }
    if (flags.count_params) return CountParams(config, flags.json);

    stwam::PolicyOptions options;
    options.device = torch::Device(flags.device);
    options.dtype = ParseDtype(flags.dtype);
    options.static_cache = !flags.no_static_cache;
    const stwam::CpuThreads cpu_threads = stwam::ConfigureCpuThreads(flags.threads);
    if (!flags.json)
      std::fprintf(stderr, "loading %s on %s (%s)...\n", config.name.c_str(), flags.device.c_str(),
                   flags.dtype.c_str());
    auto policy = flags.model_dir.empty() ? stwam::Policy::Random(config, /*seed=*/0, options)
                                          : stwam::Policy::Load(flags.model_dir, options);

    // Text is encoded once per instruction (cached by the server), so it is timed on its own.
    std::vector<double> text_ms;
    std::shared_ptr<const stwam::TextContext> text;
    for (int i = 0; i < std::max(3, flags.warmup); ++i) {
      auto t0 = std::chrono::steady_clock::now();
      text = policy->EncodeInstruction("put the red block on the green plate " + std::to_string(i));
      text_ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
    }

    torch::manual_seed(1);
    std::vector<stwam::PolicyQuery> batch(static_cast<size_t>(flags.batch));
    for (size_t i = 0; i < batch.size(); ++i) {
      auto& q = batch[i];
      q.image = torch::rand({3, config.image_height, config.image_width}) * 2 - 1;
      q.state = torch::randn({config.state_dim}) * 0.1;
      q.history_dino = torch::randn(
          {config.dino.embed_dim, config.HistoryFrames(), config.DinoGridHeight(), config.DinoGridWidth()});
      q.text = text;
      q.noise_seed = i;
      // With CAIR the policy runs its Qwen3-VL on the image and instruction (the `vlm` stage).
    }

    std::map<std::string, std::vector<double>> stages;
    const int total = flags.warmup + flags.iters;
    for (int it = 0; it < total; ++it) {
      auto out = policy->Act(batch);
      if (it < flags.warmup) continue;
      const auto& t = out.timings;
      stages["vae"].push_back(t.vae);
      stages["dino"].push_back(t.dino);
      stages["vlm"].push_back(t.vlm);
      stages["cair"].push_back(t.cair);
      stages["prefill"].push_back(t.prefill);
      stages["denoise"].push_back(t.denoise);
      stages["total"].push_back(t.total);
      if (!flags.json)
        std::fprintf(stderr, "\r  iteration %d/%d: %.1f ms", it - flags.warmup + 1, flags.iters, t.total);
    }
    if (!flags.json) std::fprintf(stderr, "\n");
    stages["text"] = std::vector<double>(text_ms.begin() + 1, text_ms.end());

    const std::vector<std::string> order = {"text", "vae", "dino", "vlm", "cair", "prefill", "denoise", "total"};
    nlohmann::json report = {
        {"model", config.name},
        {"device", flags.device},
        {"dtype", flags.dtype},
        {"batch", flags.batch},
        {"iters", flags.iters},
        {"static_cache", !flags.no_static_cache},
        {"threads", cpu_threads.intra_op},
        {"blas",
         {{"kind", cpu_threads.blas_kind}, {"threads", cpu_threads.blas}, {"library", cpu_threads.blas_library}}}};
    for (const auto& name : order) {
      auto s = Summarize(stages[name]);
      report["stages_ms"][name] = {{"mean", s.mean}, {"median", s.median}, {"p90", s.p90}};
    }
    const double total_median = Summarize(stages["total"]).median;
    report["chunks_per_second"] = total_median > 0 ? 1000.0 * flags.batch / total_median : 0.0;
    if (flags.json) {
      std::cout << report.dump(2) << "\n";
      return 0;
    }
    std::printf("%s  device=%s dtype=%s batch=%d static_cache=%s threads=%d iters=%d (after %d warm-up)\n",
                config.name.c_str(), flags.device.c_str(), flags.dtype.c_str(), flags.batch,
                flags.no_static_cache ? "off" : "on", cpu_threads.intra_op, flags.iters, flags.warmup);
    std::printf("  CPU threads: %s\n", stwam::Describe(cpu_threads).c_str());
    std::printf("  %-8s %10s %10s %10s\n", "stage", "mean ms", "median ms", "p90 ms");
    for (const auto& name : order) {
      auto s = Summarize(stages[name]);
      std::printf("  %-8s %10.2f %10.2f %10.2f\n", name.c_str(), s.mean, s.median, s.p90);
    }
    std::printf("  throughput: %.2f chunks/s (text encoded once per instruction, not in total)\n",
                report["chunks_per_second"].get<double>());
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "stwam-bench: %s\n", e.what());
    return 1;
  }
}
