// stwam-bench: per-stage latency of the ST-WAM action path, and parameter counts.
//
//   stwam-bench --preset=demo --batch=4 --iters=20
//   stwam-bench --model_dir=models/default --device=cuda --dtype=bf16 --json
//   stwam-bench --preset=paper-libero --count_params
//   stwam-bench --preset=paper-libero --print_config > paper-libero.json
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
#include "absl/strings/numbers.h"
#include "absl/strings/str_split.h"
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
ABSL_FLAG(std::string, batch, "1",
          "queries per Act call, or a list such as 1,4,8: each size on the one loaded model (--json then prints "
          "an array)");
ABSL_FLAG(int, iters, 20, "timed Act calls (>= 1)");
ABSL_FLAG(int, warmup, 3, "untimed Act calls before them (>= 0)");
ABSL_FLAG(int, threads, 0, "LibTorch intra-op threads (0: the CPUs this process may use)");
ABSL_FLAG(bool, no_static_cache, false, "recompute the prefix K/V at every denoising step");
ABSL_FLAG(bool, json, false, "print one JSON report instead of the table");
ABSL_FLAG(bool, count_params, false, "print the parameter counts of the config (nothing allocated) and exit");
ABSL_FLAG(bool, print_config, false,
          "write the resolved config.json to stdout and exit (what another implementation needs to build the same "
          "model; scripts/bench-official.py --config)");
ABSL_FLAG(bool, rtc, false,
          "also time every chunk with real-time chunking (a prefix of the whole horizon, delay --rtc_delay, execution "
          "horizon replan_steps; training-time for a model trained for that delay, else guided), alternating with "
          "plain sampling; reports both and their ratio");
ABSL_FLAG(int, rtc_delay, 4, "with --rtc: the delay d in control steps (>= 0)");
ABSL_FLAG(bool, cair, false, "turn CAIR (and its Qwen3-VL) on for a preset or --config that has it off (tiny, demo)");

namespace {

struct Flags {
  std::string preset;  // Default: tiny.
  std::string model_dir;
  std::string config;
  std::string device;
  std::string dtype;
  std::vector<int> batches;  // --batch=1,4,8: each size on the one loaded model.
  int iters = 20;
  int warmup = 3;
  int threads = 0;
  bool no_static_cache = false;
  bool json = false;
  bool count_params = false;
  bool print_config = false;
  bool cair = false;
  bool rtc = false;
  int rtc_delay = 4;
};

constexpr char kUsage[] =
    "Per-stage latency of the ST-WAM action path, and parameter counts.\n"
    "  stwam-bench --preset=demo --batch=4 --iters=20\n"
    "  stwam-bench --model_dir=models/default --device=cuda --dtype=bf16 --json\n"
    "  stwam-bench --preset=paper-libero --count_params\n"
    "  stwam-bench --preset=paper-libero --print_config > paper-libero.json\n"
    "  stwam-bench --model_dir=models/default --batch=1,4 --rtc";

// The sizes of --batch (a comma list); exits 2 unless each is an integer >= 1.
std::vector<int> ParseBatches(const std::string& value) {
  std::vector<int> out;
  for (absl::string_view item : absl::StrSplit(value, ',')) {
    int v = 0;
    if (!absl::SimpleAtoi(item, &v) || v < 1) {
      stwam::FlagError("--batch needs integers >= 1 separated by commas, got '" + value + "'");
    }
    out.push_back(v);
  }
  return out;
}

// The flags, each checked on its own; exits 2 naming the first bad one.
Flags FlagsFromCommandLine(int argc, char** argv) {
  stwam::ParseFlags(argc, argv, kUsage);
  Flags f;
  f.preset = absl::GetFlag(FLAGS_preset);
  f.model_dir = absl::GetFlag(FLAGS_model_dir);
  f.config = absl::GetFlag(FLAGS_config);
  f.device = absl::GetFlag(FLAGS_device);
  f.dtype = absl::GetFlag(FLAGS_dtype);
  f.batches = ParseBatches(absl::GetFlag(FLAGS_batch));
  f.iters = stwam::GetFlagAtLeast(FLAGS_iters, 1);
  f.warmup = stwam::GetFlagAtLeast(FLAGS_warmup, 0);
  f.threads = stwam::GetFlagAtLeast(FLAGS_threads, 0);
  f.no_static_cache = absl::GetFlag(FLAGS_no_static_cache);
  f.json = absl::GetFlag(FLAGS_json);
  f.count_params = absl::GetFlag(FLAGS_count_params);
  f.print_config = absl::GetFlag(FLAGS_print_config);
  f.cair = absl::GetFlag(FLAGS_cair);
  f.rtc = absl::GetFlag(FLAGS_rtc);
  f.rtc_delay = stwam::GetFlagAtLeast(FLAGS_rtc_delay, 0);
  try {
    stwam::ParseDtype(f.dtype);
  } catch (const std::invalid_argument& e) {
    stwam::FlagError(std::string("--") + e.what());
  }
  return f;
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

// The queries stwam-bench times: random images, states and DINO histories, one instruction.
std::vector<stwam::PolicyQuery> MakeBatch(const stwam::ModelConfig& config, int size,
                                          const std::shared_ptr<const stwam::TextContext>& text) {
  torch::manual_seed(1);
  std::vector<stwam::PolicyQuery> batch(static_cast<size_t>(size));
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
  return batch;
}

const std::vector<std::string> kStageOrder = {"text", "vae", "dino", "vlm", "cair", "prefill", "denoise", "total"};

// `batch` with a real-time-chunking request on every query: a random prefix over the whole horizon,
// delay `delay` and the config's replan steps as the execution horizon (kept within d <= s <= H - d).
std::vector<stwam::PolicyQuery> WithRtc(std::vector<stwam::PolicyQuery> batch, const stwam::ModelConfig& config,
                                        int delay) {
  const int64_t h = config.action_horizon;
  if (delay > h / 2) stwam::FlagError("--rtc_delay " + std::to_string(delay) + " must be <= action_horizon / 2");
  const int64_t s = std::clamp<int64_t>(config.replan_steps, delay, h - delay);
  for (auto& q : batch) q.rtc = stwam::RtcRequest{torch::randn({h, config.action_dim}) * 0.1, delay, s};
  return batch;
}

void Record(const stwam::StageTimings& t, std::map<std::string, std::vector<double>>* stages) {
  (*stages)["vae"].push_back(t.vae);
  (*stages)["dino"].push_back(t.dino);
  (*stages)["vlm"].push_back(t.vlm);
  (*stages)["cair"].push_back(t.cair);
  (*stages)["prefill"].push_back(t.prefill);
  (*stages)["denoise"].push_back(t.denoise);
  (*stages)["total"].push_back(t.total);
}

nlohmann::json StageSummaries(std::map<std::string, std::vector<double>>& stages) {
  nlohmann::json out = nlohmann::json::object();
  for (const auto& name : kStageOrder) {
    auto s = Summarize(stages[name]);
    out[name] = {{"mean", s.mean}, {"median", s.median}, {"p90", s.p90}};
  }
  return out;
}

// Times --iters chunks of `batch_size` queries after --warmup; the report of one batch size
// (stages_ms: mean/median/p90 per stage; `text` is the instruction encoding, timed apart).
nlohmann::json BenchBatch(stwam::Policy& policy, const stwam::ModelConfig& config, const Flags& flags,
                          const stwam::CpuThreads& cpu_threads, int batch_size,
                          const std::shared_ptr<const stwam::TextContext>& text, const std::vector<double>& text_ms) {
  const auto batch = MakeBatch(config, batch_size, text);
  const auto rtc_batch = flags.rtc ? WithRtc(batch, config, flags.rtc_delay) : std::vector<stwam::PolicyQuery>{};
  std::map<std::string, std::vector<double>> stages, rtc_stages;
  const int total = flags.warmup + flags.iters;
  for (int it = 0; it < total; ++it) {
    auto out = policy.Act(batch);
    const auto rtc_out = flags.rtc ? policy.Act(rtc_batch) : stwam::PolicyOutput{};
    if (it < flags.warmup) continue;
    const auto& t = out.timings;
    Record(t, &stages);
    if (flags.rtc) Record(rtc_out.timings, &rtc_stages);
    if (!flags.json)
      std::fprintf(stderr, "\r  batch %d iteration %d/%d: %.1f ms", batch_size, it - flags.warmup + 1, flags.iters,
                   t.total);
  }
  if (!flags.json) std::fprintf(stderr, "\n");
  stages["text"] = std::vector<double>(text_ms.begin() + 1, text_ms.end());

  nlohmann::json report = {
      {"model", config.name},
      {"device", flags.device},
      {"dtype", flags.dtype},
      {"batch", batch_size},
      {"iters", flags.iters},
      {"static_cache", !flags.no_static_cache},
      {"threads", cpu_threads.intra_op},
      {"blas",
       {{"kind", cpu_threads.blas_kind}, {"threads", cpu_threads.blas}, {"library", cpu_threads.blas_library}}}};
  report["stages_ms"] = StageSummaries(stages);
  const double total_median = Summarize(stages["total"]).median;
  report["chunks_per_second"] = total_median > 0 ? 1000.0 * batch_size / total_median : 0.0;
  if (flags.rtc) {
    rtc_stages["text"] = stages["text"];
    const auto& q = *rtc_batch[0].rtc;
    const double plain_denoise = Summarize(stages["denoise"]).median;
    const double rtc_total = Summarize(rtc_stages["total"]).median,
                 rtc_denoise = Summarize(rtc_stages["denoise"]).median;
    const int trained = policy.config().rtc.training_max_delay;
    report["rtc"] = {{"delay", q.delay},
                     {"execution_horizon", q.execution_horizon},
                     {"method", trained > 0 && q.delay <= trained ? "training-time" : "guided"},
                     {"stages_ms", StageSummaries(rtc_stages)},
                     {"total_ratio", total_median > 0 ? rtc_total / total_median : 0.0},
                     {"denoise_ratio", plain_denoise > 0 ? rtc_denoise / plain_denoise : 0.0}};
  }
  return report;
}

void PrintReport(const nlohmann::json& report, const stwam::ModelConfig& config, const Flags& flags,
                 const stwam::CpuThreads& cpu_threads) {
  std::printf("%s  device=%s dtype=%s batch=%d static_cache=%s threads=%d iters=%d (after %d warm-up)\n",
              config.name.c_str(), flags.device.c_str(), flags.dtype.c_str(), report["batch"].get<int>(),
              flags.no_static_cache ? "off" : "on", cpu_threads.intra_op, flags.iters, flags.warmup);
  std::printf("  CPU threads: %s\n", stwam::Describe(cpu_threads).c_str());
  std::printf("  %-8s %10s %10s %10s\n", "stage", "mean ms", "median ms", "p90 ms");
  for (const auto& name : kStageOrder) {
    const auto& s = report["stages_ms"][name];
    std::printf("  %-8s %10.2f %10.2f %10.2f\n", name.c_str(), s["mean"].get<double>(), s["median"].get<double>(),
                s["p90"].get<double>());
  }
  std::printf("  throughput: %.2f chunks/s (text encoded once per instruction, not in total)\n",
              report["chunks_per_second"].get<double>());
  if (report.contains("rtc")) {
    const auto& r = report["rtc"];
    std::printf(
        "  %s RTC (d=%d, s=%d), alternating with plain sampling: total %.2f ms median (%.2fx plain), "
        "denoise %.2f ms (%.2fx)\n",
        r["method"].get<std::string>().c_str(), r["delay"].get<int>(), r["execution_horizon"].get<int>(),
        r["stages_ms"]["total"]["median"].get<double>(), r["total_ratio"].get<double>(),
        r["stages_ms"]["denoise"]["median"].get<double>(), r["denoise_ratio"].get<double>());
  }
}

// The model config of --model_dir, --config or --preset (default tiny), with --cair applied.
stwam::ModelConfig ResolveConfig(const Flags& flags) {
  if (!flags.model_dir.empty() + !flags.config.empty() + !flags.preset.empty() > 1)
    stwam::FlagError("give one of --preset, --model_dir and --config");
  stwam::ModelConfig config = !flags.model_dir.empty() ? stwam::LoadConfigFile(flags.model_dir + "/config.json")
                              : !flags.config.empty()
                                  ? stwam::LoadConfigFile(flags.config)
                                  : stwam::PresetConfig(flags.preset.empty() ? "tiny" : flags.preset);
  if (flags.cair) {
    if (!flags.model_dir.empty()) stwam::FlagError("--cair applies to presets and --config only");
    config.cair.enabled = true;
    config.Validate();
  }
  return config;
}

}  // namespace

int main(int argc, char** argv) {
  const Flags flags = FlagsFromCommandLine(argc, argv);
  try {
    const stwam::ModelConfig config = ResolveConfig(flags);
    if (flags.count_params) return CountParams(config, flags.json);
    if (flags.print_config) {
      std::cout << stwam::ConfigToJson(config) << "\n";
      return 0;
    }

    stwam::PolicyOptions options;
    options.device = torch::Device(flags.device);
    options.dtype = stwam::ParseDtype(flags.dtype);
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

    nlohmann::json reports = nlohmann::json::array();
    for (int batch_size : flags.batches) {
      auto report = BenchBatch(*policy, config, flags, cpu_threads, batch_size, text, text_ms);
      if (!flags.json) PrintReport(report, config, flags, cpu_threads);
      reports.push_back(std::move(report));
    }
    // One batch size: its report object; several: an array of the reports, in --batch order.
    if (flags.json) std::cout << (reports.size() == 1 ? reports[0] : reports).dump(2) << "\n";
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "stwam-bench: %s\n", e.what());
    return 1;
  }
}
