#include "model/training/trainer.h"

#include <ATen/CPUGeneratorImpl.h>

#include <chrono>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <limits>
#include <map>
#include <nlohmann/json.hpp>
#include <optional>
#include <stdexcept>

#include "model/training/encode_cache.h"

namespace stwam {

namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

constexpr int64_t kEncodeBatch = 16;  // Frames (DINO) or clips (VAE) per frozen-encoder call.

}  // namespace

Trainer::Trainer(std::unique_ptr<StwamModel> model, const EpisodeDataset& data, TrainerOptions options)
    : model_(std::move(model)),
      data_(data),
      options_(std::move(options)),
      generator_(at::detail::createCPUGenerator(options_.seed)) {
  const auto& config = model_->config();
  if (model_->cair()) {
    throw std::invalid_argument(
        "training with CAIR enabled needs the vision-language encoder's hidden states, which the trainer does not "
        "compute yet; set cair.enabled = false in config.json");
  }
  if (data.state_dim() != config.state_dim || data.action_dim() != config.action_dim) {
    throw std::invalid_argument("dataset has state_dim " + std::to_string(data.state_dim()) + " / action_dim " +
                                std::to_string(data.action_dim()) + " but the model needs " +
                                std::to_string(config.state_dim) + " / " + std::to_string(config.action_dim));
  }
  for (const auto& cam : config.cameras) {
    bool found = false;
    for (const auto& rec : data.cameras()) found = found || rec.name == cam.name;
    if (!found) throw std::invalid_argument("dataset has no camera '" + cam.name + "' that the model needs");
  }
  if (options_.video_frames < 5 || (options_.video_frames - 1) % 4 != 0) {
    throw std::invalid_argument("video_frames must be 1 + 4k with k >= 1, got " +
                                std::to_string(options_.video_frames));
  }
  if (options_.batch_size < 1 || options_.steps < 1 || options_.video_stride < 1) {
    throw std::invalid_argument("batch_size, steps and video_stride must be >= 1");
  }
  if (!model_->text()) throw std::invalid_argument("the model has no text encoder to encode the instructions");
  model_->To(options_.device, torch::kFloat32);
  for (auto* m : model_->AllModules()) m->eval();  // No dropout anywhere; eval keeps the encoders frozen.
  auto modules = model_->TrainableModules();
  if (options_.train_dino) modules.push_back(model_->dino().get());
  for (auto* m : modules) {
    m->train();
    for (auto& p : m->parameters()) {
      p.set_requires_grad(true);
      parameters_.push_back(p);
    }
  }
  model_->SetRtcTrainingMaxDelay(static_cast<int>(options_.rtc_max_delay));
  loss_ =
      std::make_unique<JointFlowLoss>(model_->mot(), FlowMatchScheduler(config.num_train_timesteps, config.sigma_shift),
                                      options_.loss_weights, /*temporal_factor=*/4, options_.rtc_max_delay);
  optimizer_ = std::make_unique<torch::optim::AdamW>(
      parameters_, torch::optim::AdamWOptions(options_.lr).weight_decay(options_.weight_decay));
  if (options_.ema_decay < 0 || options_.ema_decay >= 1) {
    throw std::invalid_argument("ema_decay must be 0 (off) or in (0, 1), got " + std::to_string(options_.ema_decay));
  }
  if (!(options_.sample_within >= 0)) {
    throw std::invalid_argument("sample_within must be 0 (off) or positive, got " +
                                std::to_string(options_.sample_within));
  }
  if (options_.first_steps < 0 || options_.first_steps_weight < 1) {
    throw std::invalid_argument("first_steps must be >= 0 and first_steps_weight >= 1, got " +
                                std::to_string(options_.first_steps) + " and " +
                                std::to_string(options_.first_steps_weight));
  }
  if (options_.ema_decay > 0) ema_ = std::make_unique<ParameterEma>(parameters_, options_.ema_decay);
}

void Trainer::Prepare(bool keep_stats, const std::function<void(const std::string&, int64_t, int64_t)>& progress) {
  torch::NoGradGuard no_grad;
  const auto& config = model_->config();
  const auto& episodes = data_.episodes();
  if (!keep_stats) {
    std::vector<torch::Tensor> actions, states;
    for (const auto& ep : episodes) {
      actions.push_back(ep.actions);
      states.push_back(ep.states);
    }
    auto stats = ActionStateNormalizer::ComputeStats(actions, states, config.action_horizon);
    model_->SetNormalizer(ActionStateNormalizer::FromStats(stats, config.normalization), options_.device);
  }
  std::optional<EncodeCache> cache;
  if (!options_.encode_cache_dir.empty()) cache.emplace(options_.encode_cache_dir, EncodeSetupKey());
  std::map<std::string, int64_t> text_index;
  encoded_.clear();
  cumulative_steps_.clear();
  encode_cache_hits_ = 0;
  int64_t total = 0;
  for (size_t e = 0; e < episodes.size(); ++e) {
    const auto& ep = episodes[e];
    EncodedEpisode enc;
    auto [it, inserted] = text_index.emplace(ep.instruction, static_cast<int64_t>(text_contexts_.size()));
    if (inserted) text_contexts_.push_back(model_->text()->Encode(ep.instruction).to(options_.device));
    enc.text = it->second;
    const std::string key = cache ? EpisodeDigest(ep) : std::string();
    if (!(cache && FromCache(*cache, key, ep.steps(), &enc))) {
      EncodeEpisode(ep, &enc);
      if (cache) {
        TensorMap entry = {{"vae_clips", enc.vae_clips}};
        if (!options_.train_dino) entry["dino"] = enc.dino;
        try {
          cache->Store(key, entry);
        } catch (const std::exception& e) {  // A read-only or full disk costs the cache, not the training.
          std::cerr << e.what() << "; continuing without the encode cache\n";
          cache.reset();
        }
      }
    } else if (options_.train_dino) {
      enc.images = ComposeAllFrames(ep).to(torch::kHalf);
    }
    enc.actions = model_->normalizer().NormalizeAction(ep.actions.to(options_.device));
    enc.states = model_->normalizer().NormalizeState(ep.states.to(options_.device));
    if (DrawsSelectedSteps()) SelectDrawableSteps(&enc);
    total += DrawsSelectedSteps() ? static_cast<int64_t>(enc.drawable.size()) : ep.steps();
    encoded_.push_back(std::move(enc));
    cumulative_steps_.push_back(total);
    if (progress) progress("encode", static_cast<int64_t>(e + 1), static_cast<int64_t>(episodes.size()));
  }
  if (total == 0) {
    throw std::invalid_argument("no step's normalised state and action chunk lie within sample_within " +
                                std::to_string(options_.sample_within));
  }
}

bool Trainer::DrawsSelectedSteps() const {
  return options_.sample_within > 0 || (options_.first_steps > 0 && options_.first_steps_weight > 1);
}

void Trainer::SelectDrawableSteps(EncodedEpisode* enc) const {
  const double m = options_.sample_within > 0 ? options_.sample_within : std::numeric_limits<double>::infinity();
  const int64_t steps = enc->states.size(0), horizon = model_->config().action_horizon;
  const auto state_ok = (enc->states.abs().amax(1) <= m).to(torch::kCPU);
  // bad_before[t]: actions outside the bound among steps [0, t), so a chunk's count is one difference.
  const auto action_bad = (enc->actions.abs().amax(1) > m).to(torch::kCPU, torch::kLong);
  const auto bad_before = torch::cat({torch::zeros({1}, torch::kLong), action_bad.cumsum(0)});
  const auto* bad = bad_before.data_ptr<int64_t>();
  const auto* ok = state_ok.data_ptr<bool>();
  enc->drawable.clear();
  for (int64_t t = 0; t < steps; ++t) {
    if (!ok[t] || bad[std::min(t + horizon, steps)] != bad[t]) continue;
    const int64_t copies = t < options_.first_steps ? options_.first_steps_weight : 1;
    enc->drawable.insert(enc->drawable.end(), static_cast<size_t>(copies), t);
  }
}

std::string Trainer::EncodeSetupKey() const {
  const auto& config = model_->config();
  const auto full = nlohmann::json::parse(ConfigToJson(config));
  nlohmann::json setup = {{"format", "stwam-encode-cache-v1"},
                          {"image_height", config.image_height},
                          {"image_width", config.image_width},
                          {"cameras", full.at("cameras")},
                          {"vae", full.at("vae")},
                          {"video_frames", options_.video_frames},
                          {"video_stride", options_.video_stride},
                          {"train_dino", options_.train_dino},
                          {"device", options_.device.str()}};
  if (!options_.train_dino) setup["dino"] = full.at("dino");
  ContentDigest d;
  d.Add(setup.dump());
  d.Add(*model_->vae());
  if (!options_.train_dino) d.Add(*model_->dino());
  return d.Hex();
}

bool Trainer::FromCache(const EncodeCache& cache, const std::string& key, int64_t steps, EncodedEpisode* enc) {
  auto entry = cache.Load(key);
  if (!entry) return false;
  auto vae = entry->find("vae_clips"), dino = entry->find("dino");
  if (vae == entry->end() || vae->second.size(0) != steps) return false;
  if (!options_.train_dino && (dino == entry->end() || dino->second.size(0) != steps)) return false;
  enc->vae_clips = vae->second.to(options_.device);
  if (!options_.train_dino) enc->dino = dino->second.to(options_.device);
  ++encode_cache_hits_;
  return true;
}

torch::Tensor Trainer::ComposeAllFrames(const RecordedEpisode& ep) const {
  std::vector<int64_t> all(static_cast<size_t>(ep.steps()));
  for (int64_t t = 0; t < ep.steps(); ++t) all[static_cast<size_t>(t)] = t;
  return ComposeModelImages(model_->config(), ep, all).to(options_.device);
}

void Trainer::EncodeEpisode(const RecordedEpisode& ep, EncodedEpisode* enc) {
  const int64_t steps = ep.steps();
  auto images = ComposeAllFrames(ep);
  std::vector<torch::Tensor> dino, vae;
  if (options_.train_dino) {
    enc->images = images.to(torch::kHalf);  // Encoded per batch: the weights change every step.
  } else {
    for (int64_t s = 0; s < steps; s += kEncodeBatch) {
      dino.push_back(model_->dino()->EncodeFrames(images.slice(0, s, std::min(steps, s + kEncodeBatch))));
    }
    enc->dino = torch::cat(dino);
  }
  // Every step's clip: frames t, t + stride, ... clamped to the last frame (padding is masked in the loss).
  for (int64_t s = 0; s < steps; s += kEncodeBatch) {
    std::vector<torch::Tensor> clips;
    for (int64_t t = s; t < std::min(steps, s + kEncodeBatch); ++t) {
      std::vector<int64_t> idx;
      for (int64_t k = 0; k < options_.video_frames; ++k)
        idx.push_back(std::min(steps - 1, t + k * options_.video_stride));
      clips.push_back(images.index_select(0, torch::tensor(idx, torch::kLong).to(options_.device)).transpose(0, 1));
    }
    vae.push_back(model_->vae()->EncodeVideo(torch::stack(clips)));
  }
  enc->vae_clips = torch::cat(vae);
}

TrainingBatch Trainer::SampleBatch() {
  if (encoded_.empty()) throw std::logic_error("Trainer::Prepare must run before sampling");
  const auto& config = model_->config();
  const int64_t horizon = config.action_horizon, frames = options_.video_frames;
  std::vector<torch::Tensor> vae, dino, frames_for_dino, actions, action_pad, image_pad, states, texts;
  auto picks = torch::randint(cumulative_steps_.back(), {options_.batch_size}, generator_, torch::kLong);
  for (int64_t i = 0; i < options_.batch_size; ++i) {
    const int64_t flat = picks[i].item<int64_t>();
    const size_t e = static_cast<size_t>(std::upper_bound(cumulative_steps_.begin(), cumulative_steps_.end(), flat) -
                                         cumulative_steps_.begin());
    const auto& enc = encoded_[e];
    const int64_t local = flat - (e == 0 ? 0 : cumulative_steps_[e - 1]);
    const int64_t t = enc.drawable.empty() ? local : enc.drawable[static_cast<size_t>(local)];
    const int64_t steps = enc.states.size(0);
    std::vector<int64_t> frame_idx, action_idx;
    std::vector<uint8_t> frame_is_pad, step_is_pad;
    for (int64_t k = 0; k < frames; ++k) {
      const int64_t s = t + k * options_.video_stride;
      frame_idx.push_back(std::min(s, steps - 1));
      frame_is_pad.push_back(s > steps - 1);
    }
    for (int64_t k = 0; k < horizon; ++k) {
      action_idx.push_back(std::min(t + k, steps - 1));
      step_is_pad.push_back(t + k > steps - 1);
    }
    const auto device = options_.device;
    vae.push_back(enc.vae_clips[t]);
    const auto frame_index = torch::tensor(frame_idx, torch::kLong).to(device);
    if (options_.train_dino) {
      frames_for_dino.push_back(enc.images.index_select(0, frame_index));
    } else {
      dino.push_back(enc.dino.index_select(0, frame_index).transpose(0, 1));
    }
    actions.push_back(enc.actions.index_select(0, torch::tensor(action_idx, torch::kLong).to(device)));
    image_pad.push_back(torch::tensor(std::vector<int64_t>(frame_is_pad.begin(), frame_is_pad.end())).to(torch::kBool));
    action_pad.push_back(torch::tensor(std::vector<int64_t>(step_is_pad.begin(), step_is_pad.end())).to(torch::kBool));
    states.push_back(enc.states[t]);
    texts.push_back(text_contexts_[static_cast<size_t>(enc.text)]);
  }
  TrainingBatch b;
  b.vae_latents = torch::stack(vae);
  b.dino_latents = options_.train_dino ? EncodeDinoClips(torch::stack(frames_for_dino)) : torch::stack(dino);
  b.actions = torch::stack(actions);
  b.image_is_pad = torch::stack(image_pad).to(options_.device);
  b.action_is_pad = torch::stack(action_pad).to(options_.device);
  // The proprio token is trainable: the context is rebuilt with autograd on every step.
  b.context_video_dino = model_->VideoDinoContext(torch::stack(texts), torch::stack(states));
  b.context_action = b.context_video_dino;
  return b;
}

torch::Tensor Trainer::EncodeDinoClips(const torch::Tensor& frames) {
  const int64_t b = frames.size(0), t = frames.size(1);
  auto pixels = frames.to(torch::kFloat32);
  // The current frame conditions the policy: the encoder learns from it. The future frames are the
  // DINO stream's targets; gradients through them would reward features that are easy to predict
  // (collapse), so they are detached.
  auto current = model_->dino()->EncodeFrames(pixels.select(1, 0)).unsqueeze(2);  // [B, D, 1, h, w]
  torch::Tensor future;
  {
    torch::NoGradGuard no_grad;
    future = model_->dino()->EncodeFrames(pixels.slice(1, 1).flatten(0, 1));  // [B*(T-1), D, h, w]
  }
  future = future.unflatten(0, {b, t - 1}).transpose(1, 2);  // [B, D, T-1, h, w]
  return torch::cat({current, future}, 2);
}

double Trainer::LearningRate(int64_t step) const {
  const double base = options_.lr;
  if (options_.warmup_steps > 0 && step < options_.warmup_steps) {
    return base * static_cast<double>(step + 1) / static_cast<double>(options_.warmup_steps);
  }
  const double span = std::max<int64_t>(1, options_.steps - options_.warmup_steps);
  const double progress = std::min(1.0, static_cast<double>(step - options_.warmup_steps) / span);
  const double cosine = 0.5 * (1.0 + std::cos(M_PI * progress));
  return base * (options_.final_lr_ratio + (1.0 - options_.final_lr_ratio) * cosine);
}

TrainStepLog Trainer::Step() {
  const auto start = Clock::now();
  const double lr = LearningRate(step_);
  for (auto& group : optimizer_->param_groups()) static_cast<torch::optim::AdamWOptions&>(group.options()).lr(lr);
  auto batch = SampleBatch();
  auto loss = loss_->Compute(batch, {}, generator_);
  optimizer_->zero_grad();
  loss.total.backward();
  const double grad_norm = torch::nn::utils::clip_grad_norm_(parameters_, options_.grad_clip);
  optimizer_->step();
  if (ema_) ema_->Update();
  ++step_;
  TrainStepLog log;
  log.step = step_;
  log.total = loss.total.item<double>();
  log.video = options_.loss_weights.video * loss.video.item<double>();
  log.dino = options_.loss_weights.dino * loss.dino.item<double>();
  log.action = options_.loss_weights.action * loss.action.item<double>();
  log.lr = lr;
  log.grad_norm = grad_norm;
  log.seconds = std::chrono::duration<double>(Clock::now() - start).count();
  return log;
}

std::vector<TrainStepLog> Trainer::Train(const std::function<void(const TrainStepLog&)>& on_step) {
  std::vector<TrainStepLog> logs;
  while (step_ < options_.steps) {
    logs.push_back(Step());
    if (on_step) on_step(logs.back());
    const bool last = step_ == options_.steps;
    if (!options_.out_dir.empty() &&
        (last || (options_.checkpoint_every > 0 && step_ % options_.checkpoint_every == 0))) {
      SaveCheckpoint(options_.out_dir);
    }
  }
  return logs;
}

void Trainer::SaveCheckpoint(const std::string& dir) const {
  // Write into a sibling directory first, then swap, so an interrupted save never leaves a
  // half-written model behind.
  const fs::path target(dir);
  const fs::path staging = target.string() + ".saving";
  fs::remove_all(staging);
  if (ema_) {
    // Serve the average: swap it in for the save, then back (logically const).
    ema_->Swap();
    try {
      model_->Save(staging.string());
    } catch (...) {
      ema_->Swap();
      throw;
    }
    ema_->Swap();
    std::vector<torch::Tensor> live;
    for (const auto& p : parameters_) live.push_back(p.detach().cpu());
    torch::save(live, (staging / "training_weights.pt").string());
  } else {
    model_->Save(staging.string());
  }
  torch::save(*optimizer_, (staging / "optimizer.pt").string());
  nlohmann::ordered_json state = {{"step", step_},
                                  {"steps", options_.steps},
                                  {"batch_size", options_.batch_size},
                                  {"lr", options_.lr},
                                  {"weight_decay", options_.weight_decay},
                                  {"grad_clip", options_.grad_clip},
                                  {"warmup_steps", options_.warmup_steps},
                                  {"final_lr_ratio", options_.final_lr_ratio},
                                  {"video_frames", options_.video_frames},
                                  {"video_stride", options_.video_stride},
                                  {"checkpoint_every", options_.checkpoint_every},
                                  {"train_dino", options_.train_dino},
                                  {"ema_decay", options_.ema_decay},
                                  {"rtc_max_delay", options_.rtc_max_delay},
                                  {"sample_within", options_.sample_within},
                                  {"first_steps", options_.first_steps},
                                  {"first_steps_weight", options_.first_steps_weight},
                                  {"video_loss_weight", options_.loss_weights.video},
                                  {"dino_loss_weight", options_.loss_weights.dino},
                                  {"action_loss_weight", options_.loss_weights.action},
                                  {"ema_updates", ema_ ? ema_->updates() : 0},
                                  {"seed", options_.seed}};
  std::ofstream(staging / "trainer_state.json") << state.dump(2) << "\n";
  // Keep anything else the user put into the directory (loss curves, logs).
  if (fs::exists(target)) {
    for (const auto& entry : fs::directory_iterator(staging)) {
      fs::rename(entry.path(), target / entry.path().filename());
    }
    fs::remove_all(staging);
  } else {
    fs::rename(staging, target);
  }
  // A run without an EMA resumed from one must not leave the old live weights for a later --resume.
  if (!ema_) fs::remove(target / "training_weights.pt");
}

void Trainer::RestoreOptimizer(const std::string& dir) {
  const fs::path root(dir);
  const auto state_path = root / "trainer_state.json";
  const auto optimizer_path = root / "optimizer.pt";
  if (!fs::exists(state_path) || !fs::exists(optimizer_path)) {
    throw std::runtime_error(dir + " has no trainer_state.json / optimizer.pt to resume from");
  }
  std::ifstream in(state_path);
  const auto state = nlohmann::json::parse(in);
  torch::load(*optimizer_, optimizer_path.string());
  step_ = state.at("step").get<int64_t>();
  // A run with an EMA saved the average as the model (now loaded) and its live weights beside it.
  const auto live_path = root / "training_weights.pt";
  const bool saved_average = fs::exists(live_path);
  std::vector<torch::Tensor> average;
  if (saved_average) {
    torch::NoGradGuard no_grad;
    std::vector<torch::Tensor> live;
    torch::load(live, live_path.string());
    if (live.size() != parameters_.size()) {
      throw std::runtime_error(live_path.string() + " has " + std::to_string(live.size()) +
                               " tensors but the run trains " + std::to_string(parameters_.size()) +
                               " (was it saved with another --train_dino setting?)");
    }
    for (size_t i = 0; i < live.size(); ++i) {
      if (!live[i].sizes().equals(parameters_[i].sizes())) {
        throw std::runtime_error(live_path.string() + ": tensor " + std::to_string(i) + " does not fit the model");
      }
      average.push_back(parameters_[i].detach().clone());
      parameters_[i].copy_(live[i]);
    }
  }
  if (ema_) {
    if (saved_average) {
      ema_->Restore(average, state.value("ema_updates", int64_t{0}));
    } else {
      ema_->Restore(std::vector<torch::Tensor>(parameters_.begin(), parameters_.end()), 0);
    }
  }
}

}  // namespace stwam
