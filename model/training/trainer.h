// Trains an ST-WAM model on recorded episodes with the joint flow-matching objective: AdamW,
// cosine learning-rate decay, gradient clipping, periodic checkpoints in the official payload
// layout, and resumption. The frozen encoders (VAE, DINO, text) run once over the dataset; their
// latents are cached in memory. With TrainerOptions::train_dino the DINO encoder is trained too and
// runs on every batch instead (the composed frames are kept in memory, float16).
#pragma once

#include <torch/torch.h>

#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "model/stwam_model.h"
#include "model/training/encode_cache.h"
#include "model/training/episode_dataset.h"
#include "model/training/joint_flow_loss.h"
#include "model/training/parameter_ema.h"

namespace stwam {

struct TrainerOptions {
  int64_t steps = 2000;
  int64_t batch_size = 8;
  double lr = 1e-4;
  double weight_decay = 0.01;
  double grad_clip = 1.0;
  int64_t warmup_steps = 0;     // Linear warm-up before the cosine decay.
  double final_lr_ratio = 0.0;  // The cosine ends at lr * final_lr_ratio.
  JointLossWeights loss_weights;
  int64_t video_frames = 9;  // Clip frames per sample (1 + 4k): the current frame and its futures.
  int64_t video_stride = 4;  // Control steps between clip frames (the official action_video_freq_ratio).
  uint64_t seed = 0;
  int64_t checkpoint_every = 0;  // Steps between checkpoints into out_dir (0 = only at the end).
  // Train the DINO encoder with the policy (the demo preset's encoder starts random): the current
  // frame's latents carry gradients, the future frames' latents (targets) are encoded with the same
  // weights without them. Costs a DINO pass per step instead of a one-off cache.
  bool train_dino = false;
  // Decay of an exponential moving average of the trained weights (0 = none). With it the model
  // directory holds the average (what gets served) and training_weights.pt the optimiser's own
  // weights, from which --resume continues.
  double ema_decay = 0.0;
  // Training-time RTC: each sample's first d ~ U{0..rtc_max_delay} actions are given clean and left out
  // of the loss, and the saved config records rtc.training_max_delay = rtc_max_delay (0 = off).
  int64_t rtc_max_delay = 0;
  // When > 0, only steps whose normalised state and (unpadded) action chunk lie within
  // [-sample_within, sample_within] are drawn: policy-driven recordings (DAgger) keep the states near
  // the demonstrated range and drop the far excursions, which the normaliser would clamp. 0 draws all.
  double sample_within = 0.0;
  // Each episode's first `first_steps` steps are drawn `first_steps_weight` times as often as its other
  // steps: they are the only ones whose chunk the image alone decides (every demonstration starts from
  // about the same state), and a model needs tens of visits of them per scene to read the scene there.
  int64_t first_steps = 0;
  int64_t first_steps_weight = 1;
  // On-disk cache of the frozen encoders' outputs (model/training/encode_cache.h); empty = none. A
  // second Prepare over the same episodes, encoders and clip settings reads them instead of encoding.
  std::string encode_cache_dir;
  std::string out_dir;  // Model directory written by SaveCheckpoint.
  torch::Device device = torch::kCPU;
};

struct TrainStepLog {
  int64_t step = 0;                                   // 1-based.
  double total = 0, video = 0, dino = 0, action = 0;  // Weighted terms (as the official log dict).
  double lr = 0, grad_norm = 0, seconds = 0;
};

// Single-threaded; the callbacks run on the calling thread.
class Trainer {
 public:
  // Takes the model to train (fresh from StwamModel::Random or loaded for fine-tuning). Throws
  // std::invalid_argument if the dataset does not fit the model (state/action dims, cameras) or the
  // model has CAIR enabled (its vision-language encoder is not available for training yet).
  Trainer(std::unique_ptr<StwamModel> model, const EpisodeDataset& data, TrainerOptions options);

  // Computes the dataset statistics into the model's normaliser (official layout) unless `keep_stats`,
  // then encodes every episode with the frozen encoders, or reads it from options.encode_cache_dir.
  // `progress(stage, done, total)` is called as work completes. A cache that cannot be written is
  // dropped with a warning on stderr.
  void Prepare(bool keep_stats, const std::function<void(const std::string&, int64_t, int64_t)>& progress);

  // Runs from the current step to options.steps; `on_step` sees every step's log. Checkpoints every
  // options.checkpoint_every steps and at the end. Returns the logs of this call.
  std::vector<TrainStepLog> Train(const std::function<void(const TrainStepLog&)>& on_step);

  // One optimisation step on a random batch; returns its log. Prepare must have run.
  TrainStepLog Step();

  // Writes the model directory (weights, stats, config) plus optimizer.pt and trainer_state.json;
  // with an EMA the weights written are the average, and training_weights.pt the live ones. The
  // model's weights are unchanged when it returns.
  void SaveCheckpoint(const std::string& dir) const;
  // Restores the optimizer moments, the step counter and (with an EMA) the live weights and the
  // average written by SaveCheckpoint; the model itself is loaded by the caller with
  // StwamModel::Load. Throws std::runtime_error if the files are missing.
  void RestoreOptimizer(const std::string& dir);

  int64_t step() const { return step_; }
  // Episodes the last Prepare read from the encode cache.
  int64_t encode_cache_hits() const { return encode_cache_hits_; }
  // Draws per pass over the data after the last Prepare: the steps inside options.sample_within (all
  // without it), each of the first options.first_steps counted options.first_steps_weight times.
  int64_t drawable_steps() const { return cumulative_steps_.empty() ? 0 : cumulative_steps_.back(); }
  // Steps of the dataset's episodes.
  int64_t total_steps() const { return data_.total_steps(); }
  double LearningRate(int64_t step) const;
  // The model with its live (not averaged) weights.
  StwamModel& model() { return *model_; }
  // The weight average, or null without options.ema_decay.
  const ParameterEma* ema() const { return ema_.get(); }
  // Draws a batch (exposed for tests).
  TrainingBatch SampleBatch();

 private:
  // DINO latents [B, D, T, h, w] of `frames` [B, T, 3, H, W]: frame 0 with autograd, the rest without.
  torch::Tensor EncodeDinoClips(const torch::Tensor& frames);

  struct EncodedEpisode {
    torch::Tensor dino;       // [T, D, h, w] on the device (frozen DINO only).
    torch::Tensor images;     // [T, 3, H, W] float16 composed frames (trained DINO only).
    torch::Tensor vae_clips;  // [T, z, F, h, w]: the VAE latents of the clip starting at each step.
    torch::Tensor actions;    // [T, A] normalised.
    torch::Tensor states;     // [T, S] normalised.
    int64_t text = 0;         // Index into text_contexts_.
    // With sample_within or first_steps_weight, the steps SampleBatch may draw (a step once per unit of
    // weight); empty otherwise, when every step is drawn alike.
    std::vector<int64_t> drawable;
  };

  // Whether Prepare fills EncodedEpisode::drawable.
  bool DrawsSelectedSteps() const;
  // Fills enc->drawable with the steps inside options_.sample_within (all without it), repeating
  // each of the first options_.first_steps options_.first_steps_weight times.
  void SelectDrawableSteps(EncodedEpisode* enc) const;

  // What the cached encodings depend on besides the episode: encoder weights and config, clip settings.
  std::string EncodeSetupKey() const;
  // Fills enc's latents from the cache entry `key` when it is there and fits `steps`.
  bool FromCache(const EncodeCache& cache, const std::string& key, int64_t steps, EncodedEpisode* enc);
  // Every step's model input [T, 3, H, W] on the device.
  torch::Tensor ComposeAllFrames(const RecordedEpisode& episode) const;
  // Runs the frozen encoders over the episode (or keeps its frames, with train_dino) into enc.
  void EncodeEpisode(const RecordedEpisode& episode, EncodedEpisode* enc);

  std::unique_ptr<StwamModel> model_;
  const EpisodeDataset& data_;
  TrainerOptions options_;
  std::unique_ptr<JointFlowLoss> loss_;
  std::unique_ptr<torch::optim::AdamW> optimizer_;
  std::vector<torch::Tensor> parameters_;
  std::unique_ptr<ParameterEma> ema_;
  std::vector<EncodedEpisode> encoded_;
  std::vector<torch::Tensor> text_contexts_;  // [L, text_dim] per distinct instruction.
  std::vector<int64_t> cumulative_steps_;     // Drawable steps up to each episode, for uniform sampling.
  at::Generator generator_;
  int64_t step_ = 0;
  int64_t encode_cache_hits_ = 0;
};

}  // namespace stwam
