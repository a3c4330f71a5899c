// stwam-train: trains ST-WAM on recorded episodes (stwam-sim --record) with the joint
// flow-matching objective, and writes a model directory that stwam-server serves.
//
//   stwam-train --data=episodes --preset=demo --out=models/mine --steps=3000
//   stwam-train --data=episodes --init=models/default --out=models/finetuned --steps=500
//   stwam-train --data=episodes --resume=models/mine --steps=6000
#include <torch/torch.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/flags/reflection.h"
#include "absl/strings/str_cat.h"
#include "common/flags.h"
#include "model/config.h"
#include "model/cpu_threads.h"
#include "model/param_count.h"
#include "model/stwam_model.h"
#include "model/training/encode_cache.h"
#include "model/training/episode_dataset.h"
#include "model/training/trainer.h"

#ifdef STWAM_HAVE_OPENCV
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#endif

ABSL_FLAG(std::string, data, "", "recorded episodes to train on (stwam-sim --record); required");
ABSL_FLAG(std::string, preset, "demo", "start from random weights of this preset (demo, tiny, ...)");
ABSL_FLAG(std::string, config_patch, "",
          "with --preset: a JSON merge patch (RFC 7386) of the preset's config.json, inline ({...}) or a file, e.g. "
          "larger cameras");
ABSL_FLAG(std::string, init, "", "fine-tune this model directory (its dataset stats are recomputed)");
ABSL_FLAG(std::string, resume, "",
          "continue the run in this model directory: loads the model, optimizer.pt and trainer_state.json; "
          "settings not given on the command line (lr, schedule, batch size, ...) are the run's own");
ABSL_FLAG(std::string, out, "", "where checkpoints go (default: the --resume directory)");
ABSL_FLAG(std::string, device, "cpu", "torch device: cpu, cuda or cuda:N");
ABSL_FLAG(int64_t, steps, stwam::TrainerOptions().steps, "optimizer steps in all (>= 1)");
ABSL_FLAG(int64_t, batch_size, stwam::TrainerOptions().batch_size, "samples per step (>= 1)");
ABSL_FLAG(double, lr, stwam::TrainerOptions().lr, "peak learning rate (>= 0)");
ABSL_FLAG(double, weight_decay, stwam::TrainerOptions().weight_decay, "AdamW weight decay (>= 0)");
ABSL_FLAG(double, grad_clip, stwam::TrainerOptions().grad_clip, "gradient-norm clip (>= 0)");
ABSL_FLAG(int64_t, warmup_steps, stwam::TrainerOptions().warmup_steps,
          "linear warm-up steps before the cosine decay (>= 0)");
ABSL_FLAG(double, final_lr_ratio, stwam::TrainerOptions().final_lr_ratio,
          "the cosine ends at lr * final_lr_ratio (>= 0)");
ABSL_FLAG(uint64_t, seed, stwam::TrainerOptions().seed, "seed of the weights (--preset), sampling and noise");
ABSL_FLAG(int64_t, checkpoint_every, stwam::TrainerOptions().checkpoint_every,
          "steps between checkpoints into --out (0: only at the end)");
ABSL_FLAG(int64_t, video_frames, stwam::TrainerOptions().video_frames,
          "clip frames per sample, 1 + 4k: the current frame and its futures (>= 5)");
ABSL_FLAG(int64_t, video_stride, stwam::TrainerOptions().video_stride, "control steps between clip frames (>= 1)");
ABSL_FLAG(double, video_loss_weight, stwam::JointLossWeights().video,
          "weight of the video (VAE latent) flow loss in the total (>= 0; the paper's lambda)");
ABSL_FLAG(double, dino_loss_weight, stwam::JointLossWeights().dino,
          "weight of the DINO feature flow loss in the total (>= 0; the paper's lambda)");
ABSL_FLAG(double, action_loss_weight, stwam::JointLossWeights().action,
          "weight of the action flow loss in the total (>= 0; the paper's lambda)");
ABSL_FLAG(int, threads, 0, "LibTorch intra-op threads (0: the CPUs this process may use)");
ABSL_FLAG(int, log_every, 10, "steps between progress lines (>= 1)");
ABSL_FLAG(int, max_episodes, 0, "use at most this many episodes (0: all)");
ABSL_FLAG(bool, all_episodes, false, "train on failed episodes too (default: successful ones only)");
ABSL_FLAG(bool, keep_stats, false,
          "with --init: keep the model's dataset statistics instead of recomputing them (data whose ranges differ, "
          "such as policy-driven recordings, would otherwise renormalise the model)");
ABSL_FLAG(bool, train_dino, stwam::TrainerOptions().train_dino,
          "train the DINO encoder with the policy (for presets whose encoder starts random, such as demo); without "
          "it every encoder is frozen, as in the paper");
ABSL_FLAG(double, ema_decay, stwam::TrainerOptions().ema_decay,
          "keep an exponential moving average of the weights with this decay (e.g. 0.998, below 1) and save the "
          "average as the model; 0 saves the last step's weights");
ABSL_FLAG(int64_t, rtc_max_delay, 0,
          "training-time real-time chunking: each sample's first d ~ U{0..N} actions are given clean and left out "
          "of the loss; the model then takes RTC prefixes with delay <= N without a backward pass (0 = off)");
ABSL_FLAG(double, sample_within, 0,
          "draw only the steps whose normalised state and action chunk lie within +-X (demonstrations fill +-1); "
          "for policy-driven recordings (stwam-sim --record_labels=expert) with --init and --keep_stats, to drop the "
          "excursions far outside the demonstrated range (0 = every step)");
ABSL_FLAG(int64_t, first_steps, 0,
          "with --first_steps_weight: each episode's first N steps are drawn more often than the rest (0 = off)");
ABSL_FLAG(int64_t, first_steps_weight, 1,
          "how many times as often as the other steps each episode's first --first_steps steps are drawn; they are "
          "the steps whose chunk only the image decides when every demonstration starts from the same pose");
ABSL_FLAG(std::string, encode_cache, "auto",
          "directory caching the frozen encoders' outputs, so a second training on the same episodes, encoders and "
          "clip settings skips the encoder pass (auto: DATA/.encode-cache; none: off)");
ABSL_FLAG(bool, plot_only, false, "only redraw --out's loss_curve.png from its losses.csv");

namespace {

namespace fs = std::filesystem;

struct Flags {
  std::string data, preset, config_patch, init, resume, out, device;
  std::optional<stwam::ModelConfig> patched_preset;  // --preset with --config_patch applied, when one is given.
  stwam::TrainerOptions trainer;
  int threads = 0, log_every = 10, max_episodes = 0;
  bool all_episodes = false;
  bool keep_stats = false;
  bool plot_only = false;
};

constexpr char kUsage[] =
    "Trains ST-WAM on recorded episodes (stwam-sim --record) and writes a model directory.\n"
    "  stwam-train --data=DIR (--preset=NAME | --init=MODEL_DIR | --resume=MODEL_DIR) [--out=MODEL_DIR] ...\n"
    "  stwam-train --plot_only --out=MODEL_DIR   (redraws loss_curve.png from MODEL_DIR/losses.csv)";

// The trainer's settings, each checked against its lower limit.
stwam::TrainerOptions TrainerOptionsFromFlags() {
  stwam::TrainerOptions t;
  t.steps = stwam::GetFlagAtLeast<int64_t>(FLAGS_steps, 1);
  t.batch_size = stwam::GetFlagAtLeast<int64_t>(FLAGS_batch_size, 1);
  t.lr = stwam::GetFlagAtLeast(FLAGS_lr, 0.0);
  t.weight_decay = stwam::GetFlagAtLeast(FLAGS_weight_decay, 0.0);
  t.grad_clip = stwam::GetFlagAtLeast(FLAGS_grad_clip, 0.0);
  t.warmup_steps = stwam::GetFlagAtLeast<int64_t>(FLAGS_warmup_steps, 0);
  t.final_lr_ratio = stwam::GetFlagAtLeast(FLAGS_final_lr_ratio, 0.0);
  t.seed = absl::GetFlag(FLAGS_seed);
  t.checkpoint_every = stwam::GetFlagAtLeast<int64_t>(FLAGS_checkpoint_every, 0);
  t.video_frames = stwam::GetFlagAtLeast<int64_t>(FLAGS_video_frames, 5);
  t.video_stride = stwam::GetFlagAtLeast<int64_t>(FLAGS_video_stride, 1);
  t.train_dino = absl::GetFlag(FLAGS_train_dino);
  t.ema_decay = stwam::GetFlagAtLeast(FLAGS_ema_decay, 0.0);
  t.rtc_max_delay = stwam::GetFlagAtLeast<int64_t>(FLAGS_rtc_max_delay, 0);
  t.sample_within = stwam::GetFlagAtLeast(FLAGS_sample_within, 0.0);
  t.first_steps = stwam::GetFlagAtLeast<int64_t>(FLAGS_first_steps, 0);
  t.first_steps_weight = stwam::GetFlagAtLeast<int64_t>(FLAGS_first_steps_weight, 1);
  t.loss_weights.video = stwam::GetFlagAtLeast(FLAGS_video_loss_weight, 0.0);
  t.loss_weights.dino = stwam::GetFlagAtLeast(FLAGS_dino_loss_weight, 0.0);
  t.loss_weights.action = stwam::GetFlagAtLeast(FLAGS_action_loss_weight, 0.0);
  if (t.ema_decay >= 1) {
    stwam::FlagError("--ema_decay must be below 1 (0 = off), got '" + absl::StrCat(t.ema_decay) + "'");
  }
  return t;
}

// The --preset's config with the --config_patch (inline JSON or a file) applied; a bad patch ends the run.
stwam::ModelConfig PresetWithPatch(const Flags& f) {
  stwam::ModelConfig config;
  try {
    config = stwam::PresetConfig(f.preset);
  } catch (const std::invalid_argument& e) {
    stwam::FlagError(std::string("--preset: ") + e.what());
  }
  std::string text = f.config_patch;
  const auto first = text.find_first_not_of(" \t\n");
  if (first == std::string::npos || text[first] != '{') {
    std::ifstream in(text);
    if (!in) stwam::FlagError("--config_patch: cannot read the file '" + text + "'");
    std::stringstream buffer;
    buffer << in.rdbuf();
    text = buffer.str();
  }
  try {
    return stwam::PatchConfig(config, text);
  } catch (const std::invalid_argument& e) {
    stwam::FlagError(std::string("--config_patch: ") + e.what());
  }
}

Flags FlagsFromCommandLine(int argc, char** argv) {
  stwam::ParseFlags(argc, argv, kUsage);
  Flags f;
  f.data = absl::GetFlag(FLAGS_data);
  f.preset = absl::GetFlag(FLAGS_preset);
  f.config_patch = absl::GetFlag(FLAGS_config_patch);
  f.init = absl::GetFlag(FLAGS_init);
  f.resume = absl::GetFlag(FLAGS_resume);
  f.out = absl::GetFlag(FLAGS_out);
  f.device = absl::GetFlag(FLAGS_device);
  f.trainer = TrainerOptionsFromFlags();
  f.threads = stwam::GetFlagAtLeast(FLAGS_threads, 0);
  f.log_every = stwam::GetFlagAtLeast(FLAGS_log_every, 1);
  f.max_episodes = stwam::GetFlagAtLeast(FLAGS_max_episodes, 0);
  f.all_episodes = absl::GetFlag(FLAGS_all_episodes);
  f.keep_stats = absl::GetFlag(FLAGS_keep_stats);
  f.plot_only = absl::GetFlag(FLAGS_plot_only);
  if (f.plot_only) {
    if (f.out.empty()) stwam::FlagError("--plot_only needs --out=MODEL_DIR");
    return f;
  }
  if (f.data.empty()) stwam::FlagError("--data is required");
  const std::string cache = absl::GetFlag(FLAGS_encode_cache);
  f.trainer.encode_cache_dir = cache == "none" ? "" : cache == "auto" ? f.data + "/.encode-cache" : cache;
  if (!f.trainer.encode_cache_dir.empty() && !stwam::EncodeCacheAvailable()) {
    std::cerr << "(built without OpenSSL: no encode cache; install libssl-dev and rebuild)\n";
    f.trainer.encode_cache_dir.clear();
  }
  if (!f.init.empty() && !f.resume.empty()) stwam::FlagError("--init and --resume are exclusive");
  if (!f.config_patch.empty() && !(f.init.empty() && f.resume.empty())) {
    stwam::FlagError("--config_patch changes a --preset; a --init or --resume model keeps its own config.json");
  }
  if (!f.config_patch.empty()) f.patched_preset = PresetWithPatch(f);  // A bad patch ends the run here.
  if (f.keep_stats && f.init.empty()) stwam::FlagError("--keep_stats needs --init (a --resume always keeps them)");
  if (f.out.empty()) f.out = f.resume;
  if (f.out.empty()) stwam::FlagError("--out is required");
  return f;
}

std::string Duration(double seconds) {
  char buf[32];
  const int s = static_cast<int>(seconds + 0.5);
  if (s >= 3600)
    std::snprintf(buf, sizeof(buf), "%dh%02dm", s / 3600, (s / 60) % 60);
  else if (s >= 60)
    std::snprintf(buf, sizeof(buf), "%dm%02ds", s / 60, s % 60);
  else
    std::snprintf(buf, sizeof(buf), "%ds", s);
  return buf;
}

double MeanTotal(const std::vector<stwam::TrainStepLog>& logs, size_t from, size_t to) {
  double sum = 0;
  for (size_t i = from; i < to; ++i) sum += logs[i].total;
  return to > from ? sum / static_cast<double>(to - from) : 0.0;
}

// loss_curve.png from losses.csv: the smoothed total and its three terms on a log scale.
void WriteCurves(const std::string& out_dir) {
  const fs::path csv = fs::path(out_dir) / "losses.csv";
#ifdef STWAM_HAVE_OPENCV
  // Re-read the whole history so a resumed run plots from step 1.
  std::vector<std::array<double, 5>> rows;
  std::ifstream in(csv);
  std::string line;
  std::getline(in, line);
  while (std::getline(in, line)) {
    std::array<double, 5> r{};
    if (std::sscanf(line.c_str(), "%lf,%lf,%lf,%lf,%lf", &r[0], &r[1], &r[2], &r[3], &r[4]) == 5) rows.push_back(r);
  }
  if (rows.size() < 2) return;
  const int w = 900, h = 500, left = 70, right = 20, top = 40, bottom = 50;
  cv::Mat img(h, w, CV_8UC3, cv::Scalar(255, 255, 255));
  const size_t window = std::max<size_t>(1, rows.size() / 50);
  std::array<std::vector<double>, 4> smooth;
  double lo = 1e30, hi = -1e30;
  for (int c = 0; c < 4; ++c) {
    double acc = 0;
    for (size_t i = 0; i < rows.size(); ++i) {
      acc += rows[i][c + 1];
      if (i >= window) acc -= rows[i - window][c + 1];
      const double v = std::max(1e-6, acc / static_cast<double>(std::min(i + 1, window)));
      smooth[c].push_back(std::log10(v));
      lo = std::min(lo, smooth[c].back());
      hi = std::max(hi, smooth[c].back());
    }
  }
  lo = std::floor(lo);
  hi = std::ceil(hi);
  if (hi <= lo) hi = lo + 1;
  const double max_step = rows.back()[0];
  auto px = [&](double step, double logv) {
    return cv::Point(left + static_cast<int>((w - left - right) * step / max_step),
                     h - bottom - static_cast<int>((h - top - bottom) * (logv - lo) / (hi - lo)));
  };
  for (double d = lo; d <= hi + 1e-9; d += 1) {
    cv::line(img, px(0, d), px(max_step, d), cv::Scalar(225, 225, 225));
    char label[16];
    std::snprintf(label, sizeof(label), "1e%d", static_cast<int>(d));
    cv::putText(img, label, px(0, d) + cv::Point(-60, 5), cv::FONT_HERSHEY_SIMPLEX, 0.45, cv::Scalar(80, 80, 80));
  }
  const cv::Scalar colors[4] = {{0, 0, 0}, {200, 80, 0}, {0, 150, 0}, {0, 0, 220}};
  const char* names[4] = {"total", "video", "dino (x0.02)", "action"};
  for (int c = 0; c < 4; ++c) {
    for (size_t i = 1; i < rows.size(); ++i) {
      cv::line(img, px(rows[i - 1][0], smooth[c][i - 1]), px(rows[i][0], smooth[c][i]), colors[c], c == 0 ? 2 : 1,
               cv::LINE_AA);
    }
    cv::putText(img, names[c], cv::Point(w - 170, top + 18 * c), cv::FONT_HERSHEY_SIMPLEX, 0.5, colors[c], 1,
                cv::LINE_AA);
  }
  cv::putText(img, "ST-WAM joint flow-matching loss (smoothed, log scale)", cv::Point(left, 25),
              cv::FONT_HERSHEY_SIMPLEX, 0.6, cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  cv::putText(img, "step " + std::to_string(static_cast<int64_t>(max_step)), cv::Point(w - 150, h - 15),
              cv::FONT_HERSHEY_SIMPLEX, 0.5, cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  cv::imwrite((fs::path(out_dir) / "loss_curve.png").string(), img);
#else
  std::cerr << "(built without OpenCV: no loss_curve.png; the losses are in " << csv.string() << ")\n";
#endif
}

// A resumed run continues the schedule it was started with: every optimiser and schedule setting
// not given on the command line comes from the run's trainer_state.json.
void ResumeSettings(const Flags& f, stwam::TrainerOptions* o) {
  const fs::path path = fs::path(f.resume) / "trainer_state.json";
  std::ifstream in(path);
  if (!in) return;  // Trainer::RestoreOptimizer reports the missing file.
  const auto state = nlohmann::json::parse(in);
  std::string restored;
  auto take = [&](const char* key, auto* field) {
    const absl::CommandLineFlag* flag = absl::FindCommandLineFlag(key);
    if ((flag != nullptr && stwam::GivenOnCommandLine(*flag)) || !state.contains(key)) return;
    *field = state.at(key).get<std::decay_t<decltype(*field)>>();
    std::ostringstream v;
    v << *field;
    restored += std::string(restored.empty() ? "" : ", ") + key + "=" + v.str();
  };
  take("steps", &o->steps);
  take("batch_size", &o->batch_size);
  take("lr", &o->lr);
  take("weight_decay", &o->weight_decay);
  take("grad_clip", &o->grad_clip);
  take("warmup_steps", &o->warmup_steps);
  take("final_lr_ratio", &o->final_lr_ratio);
  take("video_frames", &o->video_frames);
  take("video_stride", &o->video_stride);
  take("checkpoint_every", &o->checkpoint_every);
  take("seed", &o->seed);
  take("train_dino", &o->train_dino);
  take("ema_decay", &o->ema_decay);
  take("rtc_max_delay", &o->rtc_max_delay);
  take("sample_within", &o->sample_within);
  take("first_steps", &o->first_steps);
  take("first_steps_weight", &o->first_steps_weight);
  take("video_loss_weight", &o->loss_weights.video);
  take("dino_loss_weight", &o->loss_weights.dino);
  take("action_loss_weight", &o->loss_weights.action);
  if (!restored.empty()) std::cerr << "from " << path.string() << ": " << restored << "\n";
}

stwam::EpisodeDataset LoadEpisodes(const Flags& f) {
  std::cerr << "loading episodes from " << f.data << " ...\n";
  stwam::EpisodeDatasetOptions data_options;
  data_options.successful_only = !f.all_episodes;
  data_options.max_episodes = f.max_episodes;
  auto data = stwam::EpisodeDataset::Load(f.data, data_options);
  std::cerr << "  " << data.episodes().size() << " episodes, " << data.total_steps() << " steps"
            << (data.skipped() ? " (" + std::to_string(data.skipped()) + " failed episodes skipped)" : "") << "\n";
  return data;
}

// The model to train: the --resume or --init directory's, else random weights of --preset drawn with `seed`.
std::unique_ptr<stwam::StwamModel> LoadModel(const Flags& f, uint64_t seed) {
  std::unique_ptr<stwam::StwamModel> model;
  const std::string source = !f.resume.empty() ? f.resume : f.init;
  if (!source.empty()) {
    model = stwam::StwamModel::Load(source);
  } else {
    model = stwam::StwamModel::Random(f.patched_preset ? *f.patched_preset : stwam::PresetConfig(f.preset), seed);
  }
  int64_t trainable = 0;
  for (const auto& c : stwam::CountParameters(model->config())) trainable += c.trainable ? c.count : 0;
  std::cerr << "model " << model->config().name << " (" << (source.empty() ? "preset " + f.preset : source)
            << "), trainable parameters: " << trainable << "\n";
  return model;
}

// Encodes the episodes with the frozen encoders, with a progress line; returns the seconds it took.
// The pass uses every CPU whatever --threads says: the VAE latents are bit for bit the same on any thread
// count and the frozen DINO's the same to the last float bits, so only the time changes.
double PrepareTrainer(const Flags& f, bool tty, stwam::Trainer* trainer) {
  const auto prep_start = std::chrono::steady_clock::now();
  const bool widen = f.threads != 0 && f.threads < stwam::AvailableCpus();
  if (widen) {
    stwam::ConfigureCpuThreads(0);
    std::cerr << "encoding on " << torch::get_num_threads() << " threads (training on " << f.threads << ")\n";
  }
  trainer->Prepare(/*keep_stats=*/!f.resume.empty() || f.keep_stats,
                   [&](const std::string& stage, int64_t done, int64_t total) {
                     std::fprintf(stderr, "%sencoding episodes with the frozen encoders: %lld/%lld", tty ? "\r" : "",
                                  static_cast<long long>(done), static_cast<long long>(total));
                     if (!tty || done == total) std::fprintf(stderr, "\n");
                   });
  if (widen) stwam::ConfigureCpuThreads(f.threads);
  const double prep_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - prep_start).count();
  std::cerr << "  encoded in " << Duration(prep_s);
  if (!f.trainer.encode_cache_dir.empty()) {
    std::cerr << " (" << trainer->encode_cache_hits() << " episodes read from the encode cache "
              << f.trainer.encode_cache_dir << ")";
  }
  std::cerr << "\n";
  if (f.trainer.sample_within > 0 || f.trainer.first_steps_weight > 1) {
    std::cerr << "  " << trainer->drawable_steps() << " draws per pass over " << trainer->total_steps() << " steps";
    if (f.trainer.sample_within > 0) {
      std::cerr << " (normalised state and action chunk within +-" << f.trainer.sample_within << ")";
    }
    if (f.trainer.first_steps > 0 && f.trainer.first_steps_weight > 1) {
      std::cerr << " (each episode's first " << f.trainer.first_steps << " steps " << f.trainer.first_steps_weight
                << "x)";
    }
    std::cerr << "\n";
  }
  return prep_s;
}

struct TrainOutcome {
  std::vector<stwam::TrainStepLog> logs;
  double seconds = 0;
};

// Trains from the trainer's current step (`first`) to options.steps, with a progress line every
// --log_every steps, then draws loss_curve.png. Every step goes to losses.csv as it happens
// (appended on resume), so an interrupted run keeps its history.
TrainOutcome TrainAndLog(const Flags& f, const stwam::TrainerOptions& options, bool tty, int64_t first,
                         stwam::Trainer* trainer) {
  const auto start = std::chrono::steady_clock::now();
  fs::create_directories(f.out);
  const fs::path csv_path = fs::path(f.out) / "losses.csv";
  const bool fresh_csv = !fs::exists(csv_path) || first == 0;
  std::ofstream csv(csv_path, fresh_csv ? std::ios::trunc : std::ios::app);
  if (fresh_csv) csv << "step,total,video,dino,action,lr,grad_norm,seconds\n";
  double window = 0;
  int window_n = 0;
  TrainOutcome outcome;
  outcome.logs = trainer->Train([&](const stwam::TrainStepLog& l) {
    csv << l.step << ',' << l.total << ',' << l.video << ',' << l.dino << ',' << l.action << ',' << l.lr << ','
        << l.grad_norm << ',' << l.seconds << '\n';
    if (l.step % f.log_every == 0) csv.flush();
    window += l.total;
    ++window_n;
    const bool show = l.step % f.log_every == 0 || l.step == options.steps;
    if (!show) return;
    const double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    const double per_step = elapsed / static_cast<double>(l.step - first);
    const double eta = per_step * static_cast<double>(options.steps - l.step);
    const int width = 24;
    const int filled = static_cast<int>(width * l.step / options.steps);
    std::string bar(static_cast<size_t>(filled), '#');
    bar += std::string(static_cast<size_t>(width - filled), '.');
    std::fprintf(
        stderr, "%s[%s] step %lld/%lld  loss %.4f (video %.4f dino %.4f action %.4f)  lr %.2e  %.2f s/step  ETA %s%s",
        tty ? "\r" : "", bar.c_str(), static_cast<long long>(l.step), static_cast<long long>(options.steps),
        window / window_n, l.video, l.dino, l.action, l.lr, per_step, Duration(eta).c_str(), tty ? "   " : "\n");
    window = 0;
    window_n = 0;
  });
  if (tty) std::fprintf(stderr, "\n");
  outcome.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  csv.close();
  WriteCurves(f.out);
  return outcome;
}

void PrintSummary(const Flags& f, const stwam::TrainerOptions& options, int64_t first, int64_t last,
                  const TrainOutcome& trained, double prep_s) {
  const auto& logs = trained.logs;
  const size_t n = logs.size(), k = std::min<size_t>(50, n);
  std::cerr << "\n== summary ==\n"
            << "steps           " << first << " -> " << last << " (batch " << options.batch_size << ")\n"
            << "time            " << Duration(trained.seconds) << " training, " << Duration(prep_s) << " encoding\n";
  if (options.ema_decay > 0) {
    std::fprintf(stderr, "weights saved   moving average, decay %g (about the last %.0f steps)\n", options.ema_decay,
                 1.0 / (1.0 - options.ema_decay));
  }
  if (options.rtc_max_delay > 0) {
    std::fprintf(stderr, "rtc             training-time, delays 0..%lld (config.json rtc.training_max_delay)\n",
                 static_cast<long long>(options.rtc_max_delay));
  }
  if (n > 0) {
    std::fprintf(stderr, "loss            %.4f (mean of first %zu steps) -> %.4f (mean of last %zu)\n",
                 MeanTotal(logs, 0, k), k, MeanTotal(logs, n - k, n), k);
  }
  std::cerr << "model directory " << f.out << "\n"
            << "loss curve      " << (fs::path(f.out) / "loss_curve.png").string() << "  (every step: losses.csv)\n"
            << "serve it with   stwam-server --model_dir=" << f.out << "\n";
}

int Run(const Flags& f) {
  std::cerr << "CPU threads: " << stwam::Describe(stwam::ConfigureCpuThreads(f.threads)) << "\n";
  const bool tty = isatty(fileno(stderr));
  stwam::TrainerOptions options = f.trainer;
  options.out_dir = f.out;
  options.device = torch::Device(f.device);

  const stwam::EpisodeDataset data = LoadEpisodes(f);  // Outlives the trainer, which refers to it.
  std::unique_ptr<stwam::StwamModel> model = LoadModel(f, options.seed);
  if (!f.resume.empty()) ResumeSettings(f, &options);
  if (options.train_dino) {
    int64_t dino = 0;
    for (const auto& p : model->dino()->parameters()) dino += p.numel();
    std::cerr << "the DINO encoder is trained too: " << dino << " more parameters\n";
  }
  stwam::Trainer trainer(std::move(model), data, options);
  if (!f.resume.empty()) {
    trainer.RestoreOptimizer(f.resume);
    std::cerr << "resuming at step " << trainer.step() << "\n";
  }
  const double prep_s = PrepareTrainer(f, tty, &trainer);
  const int64_t first = trainer.step();
  const TrainOutcome trained = TrainAndLog(f, options, tty, first, &trainer);
  PrintSummary(f, options, first, trainer.step(), trained, prep_s);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  const Flags flags = FlagsFromCommandLine(argc, argv);
  if (flags.plot_only) {
    WriteCurves(flags.out);
    std::cerr << "drew " << (fs::path(flags.out) / "loss_curve.png").string() << "\n";
    return 0;
  }
  try {
    return Run(flags);
  } catch (const std::exception& e) {
    std::cerr << "stwam-train: " << e.what() << "\n";
    return 1;
  }
}
