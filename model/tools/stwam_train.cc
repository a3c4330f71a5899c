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
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include "model/config.h"
#include "model/cpu_threads.h"
#include "model/param_count.h"
#include "model/stwam_model.h"
#include "model/training/episode_dataset.h"
#include "model/training/trainer.h"

#ifdef STWAM_HAVE_OPENCV
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#endif

namespace {

namespace fs = std::filesystem;

struct Flags {
  std::string data, preset = "demo", init, resume, out, device = "cpu";
  stwam::TrainerOptions trainer;
  int threads = 0, log_every = 10, max_episodes = 0;
  bool all_episodes = false;
  bool keep_stats = false;
  bool plot_only = false;
  std::set<std::string> given;  // Flags set on the command line (a resume keeps the others).
};

[[noreturn]] void Usage(const std::string& error) {
  if (!error.empty()) std::cerr << "stwam-train: " << error << "\n\n";
  std::cerr
      << "usage: stwam-train --data=DIR (--preset=NAME | --init=MODEL_DIR | --resume=MODEL_DIR) [--out=MODEL_DIR]\n"
         "                   [--steps=N] [--batch_size=N] [--lr=X] [--weight_decay=X] [--grad_clip=X]\n"
         "                   [--warmup_steps=N] [--final_lr_ratio=X] [--seed=N] [--checkpoint_every=N]\n"
         "                   [--device=cpu|cuda[:N]] [--threads=N] [--video_frames=9] [--video_stride=4]\n"
         "                   [--max_episodes=N] [--all_episodes] [--log_every=N] [--train_dino]\n"
         "                   [--ema_decay=X] [--keep_stats]\n"
         "       stwam-train --plot_only --out=MODEL_DIR   (redraws loss_curve.png from MODEL_DIR/losses.csv)\n"
         "  --preset   start from random weights of a preset (demo, tiny, ...)\n"
         "  --init     fine-tune an existing model directory (its dataset stats are recomputed)\n"
         "  --resume   continue a run: loads the model, optimizer.pt and trainer_state.json from DIR; settings\n"
         "             not given on the command line (lr, schedule, batch size, ...) are the run's own\n"
         "  --out      where checkpoints go (default: the --resume directory)\n"
         "  --train_dino  train the DINO encoder with the policy (for presets whose encoder starts random, such as\n"
         "             demo); without it every encoder is frozen, as in the paper\n"
         "  --keep_stats  with --init: keep the model's dataset statistics instead of recomputing them (data whose\n"
         "             ranges differ, such as policy-driven recordings, would otherwise renormalise the model)\n"
         "  --ema_decay  keep an exponential moving average of the weights with this decay (e.g. 0.998) and\n"
         "             save the average as the model; 0 (default) saves the last step's weights\n";
  std::exit(error.empty() ? 0 : 2);
}

Flags ParseFlags(int argc, char** argv) {
  Flags f;
  for (int i = 1; i < argc; ++i) {
    std::string arg = argv[i];
    if (arg == "--help" || arg == "-h") Usage("");
    if (arg.rfind("--", 0) != 0) Usage("unexpected argument " + arg);
    const auto eq = arg.find('=');
    const std::string key = arg.substr(2, eq == std::string::npos ? std::string::npos : eq - 2);
    const std::string value = eq == std::string::npos ? "" : arg.substr(eq + 1);
    auto as_int = [&](long long min) -> long long {
      try {
        size_t used = 0;
        long long v = std::stoll(value, &used);
        if (used != value.size() || v < min) throw std::out_of_range("");
        return v;
      } catch (const std::exception&) {
        Usage("--" + key + " needs an integer >= " + std::to_string(min) + ", got '" + value + "'");
      }
    };
    auto as_double = [&](double min) -> double {
      try {
        size_t used = 0;
        double v = std::stod(value, &used);
        if (used != value.size() || v < min) throw std::out_of_range("");
        return v;
      } catch (const std::exception&) {
        Usage("--" + key + " needs a number >= " + std::to_string(min) + ", got '" + value + "'");
      }
    };
    auto& t = f.trainer;
    f.given.insert(key);
    if (key == "data")
      f.data = value;
    else if (key == "preset")
      f.preset = value;
    else if (key == "init")
      f.init = value;
    else if (key == "resume")
      f.resume = value;
    else if (key == "out")
      f.out = value;
    else if (key == "device")
      f.device = value;
    else if (key == "steps")
      t.steps = as_int(1);
    else if (key == "batch_size")
      t.batch_size = as_int(1);
    else if (key == "lr")
      t.lr = as_double(0);
    else if (key == "weight_decay")
      t.weight_decay = as_double(0);
    else if (key == "grad_clip")
      t.grad_clip = as_double(0);
    else if (key == "warmup_steps")
      t.warmup_steps = as_int(0);
    else if (key == "final_lr_ratio")
      t.final_lr_ratio = as_double(0);
    else if (key == "seed")
      t.seed = static_cast<uint64_t>(as_int(0));
    else if (key == "checkpoint_every")
      t.checkpoint_every = as_int(0);
    else if (key == "video_frames")
      t.video_frames = as_int(5);
    else if (key == "video_stride")
      t.video_stride = as_int(1);
    else if (key == "threads")
      f.threads = static_cast<int>(as_int(0));
    else if (key == "log_every")
      f.log_every = static_cast<int>(as_int(1));
    else if (key == "max_episodes")
      f.max_episodes = static_cast<int>(as_int(0));
    else if (key == "all_episodes")
      f.all_episodes = true;
    else if (key == "keep_stats")
      f.keep_stats = true;
    else if (key == "train_dino")
      t.train_dino = value.empty() || value == "true" || value == "1";
    else if (key == "ema_decay") {
      t.ema_decay = as_double(0);
      if (t.ema_decay >= 1) Usage("--ema_decay must be below 1 (0 = off), got '" + value + "'");
    } else if (key == "plot_only")
      f.plot_only = true;
    else
      Usage("unknown flag --" + key);
  }
  if (f.plot_only) {
    if (f.out.empty()) Usage("--plot_only needs --out=MODEL_DIR");
    return f;
  }
  if (f.data.empty()) Usage("--data is required");
  if (!f.init.empty() && !f.resume.empty()) Usage("--init and --resume are exclusive");
  if (f.keep_stats && f.init.empty()) Usage("--keep_stats needs --init (a --resume always keeps them)");
  if (f.out.empty()) f.out = f.resume;
  if (f.out.empty()) Usage("--out is required");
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
    if (f.given.count(key) || !state.contains(key)) return;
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
  if (!restored.empty()) std::cerr << "from " << path.string() << ": " << restored << "\n";
}

int Run(const Flags& f) {
  std::cerr << "CPU threads: " << stwam::Describe(stwam::ConfigureCpuThreads(f.threads)) << "\n";
  const bool tty = isatty(fileno(stderr));
  stwam::TrainerOptions options = f.trainer;
  options.out_dir = f.out;
  options.device = torch::Device(f.device);

  std::cerr << "loading episodes from " << f.data << " ...\n";
  stwam::EpisodeDatasetOptions data_options;
  data_options.successful_only = !f.all_episodes;
  data_options.max_episodes = f.max_episodes;
  const auto data = stwam::EpisodeDataset::Load(f.data, data_options);
  std::cerr << "  " << data.episodes().size() << " episodes, " << data.total_steps() << " steps"
            << (data.skipped() ? " (" + std::to_string(data.skipped()) + " failed episodes skipped)" : "") << "\n";

  std::unique_ptr<stwam::StwamModel> model;
  const std::string source = !f.resume.empty() ? f.resume : f.init;
  if (!source.empty()) {
    model = stwam::StwamModel::Load(source);
  } else {
    model = stwam::StwamModel::Random(stwam::PresetConfig(f.preset), options.seed);
  }
  int64_t trainable = 0;
  for (const auto& c : stwam::CountParameters(model->config())) trainable += c.trainable ? c.count : 0;
  std::cerr << "model " << model->config().name << " (" << (source.empty() ? "preset " + f.preset : source)
            << "), trainable parameters: " << trainable << "\n";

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
  const auto prep_start = std::chrono::steady_clock::now();
  trainer.Prepare(/*keep_stats=*/!f.resume.empty() || f.keep_stats,
                  [&](const std::string& stage, int64_t done, int64_t total) {
                    std::fprintf(stderr, "%sencoding episodes with the frozen encoders: %lld/%lld", tty ? "\r" : "",
                                 static_cast<long long>(done), static_cast<long long>(total));
                    if (!tty || done == total) std::fprintf(stderr, "\n");
                  });
  const double prep_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - prep_start).count();
  std::cerr << "  encoded in " << Duration(prep_s) << "\n";

  const int64_t first = trainer.step();
  const auto start = std::chrono::steady_clock::now();
  // Every step goes to losses.csv as it happens (appended on resume), so an interrupted run keeps its
  // history; loss_curve.png is drawn from it at the end (or with --plot_only).
  fs::create_directories(f.out);
  const fs::path csv_path = fs::path(f.out) / "losses.csv";
  const bool fresh_csv = !fs::exists(csv_path) || first == 0;
  std::ofstream csv(csv_path, fresh_csv ? std::ios::trunc : std::ios::app);
  if (fresh_csv) csv << "step,total,video,dino,action,lr,grad_norm,seconds\n";
  double window = 0;
  int window_n = 0;
  auto logs = trainer.Train([&](const stwam::TrainStepLog& l) {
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
  const double train_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  csv.close();
  WriteCurves(f.out);

  const size_t n = logs.size(), k = std::min<size_t>(50, n);
  std::cerr << "\n== summary ==\n"
            << "steps           " << first << " -> " << trainer.step() << " (batch " << options.batch_size << ")\n"
            << "time            " << Duration(train_s) << " training, " << Duration(prep_s) << " encoding\n";
  if (options.ema_decay > 0) {
    std::fprintf(stderr, "weights saved   moving average, decay %g (about the last %.0f steps)\n", options.ema_decay,
                 1.0 / (1.0 - options.ema_decay));
  }
  if (n > 0) {
    std::fprintf(stderr, "loss            %.4f (mean of first %zu steps) -> %.4f (mean of last %zu)\n",
                 MeanTotal(logs, 0, k), k, MeanTotal(logs, n - k, n), k);
  }
  std::cerr << "model directory " << f.out << "\n"
            << "loss curve      " << (fs::path(f.out) / "loss_curve.png").string() << "  (every step: losses.csv)\n"
            << "serve it with   stwam-server --model_dir=" << f.out << "\n";
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  const Flags flags = ParseFlags(argc, argv);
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
