#include "model/training/trainer.h"

#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

#include "model/config.h"
#include "model/cpu_threads.h"
#include "model/normalizer.h"
#include "model/policy.h"
#include "model/stwam_model.h"
#include "test_util.h"

namespace stwam {
namespace {

namespace fs = std::filesystem;

void WriteRaw(const fs::path& path, const torch::Tensor& t) {
  auto c = t.contiguous();
  std::ofstream out(path, std::ios::binary);
  out.write(static_cast<const char*>(c.data_ptr()), static_cast<std::streamsize>(c.numel() * c.element_size()));
}

// A small recorded dataset in the stwam-episodes-v1 layout: a bright square moves across the front
// camera; the action points at it, so the actions are predictable from image and state.
std::string WriteDataset(const std::string& tag, int episodes, int64_t steps, int cam_h, int cam_w) {
  const fs::path root = testing::MakeTempDir(tag);
  nlohmann::json meta = {{"format", "stwam-episodes-v1"},
                         {"control_hz", 20},
                         {"action_mode", "eef_delta"},
                         {"state_dim", 8},
                         {"action_dim", 7},
                         {"episodes", episodes}};
  meta["cameras"] = {{{"name", "front"}, {"height", cam_h}, {"width", cam_w}},
                     {{"name", "wrist"}, {"height", cam_h}, {"width", cam_w}}};
  std::ofstream(root / "dataset.json") << meta.dump(2);
  torch::manual_seed(99);
  for (int e = 0; e < episodes; ++e) {
    char name[32];
    std::snprintf(name, sizeof(name), "episode_%06d", e);
    const fs::path dir = root / name;
    fs::create_directories(dir);
    auto states = torch::zeros({steps, 8});
    auto actions = torch::zeros({steps, 7});
    auto front = torch::zeros({steps, cam_h, cam_w, 3}, torch::kUInt8);
    auto wrist = torch::full({steps, cam_h, cam_w, 3}, 40, torch::kUInt8);
    const double target = (e % 2 == 0) ? 0.3 : -0.3;
    for (int64_t t = 0; t < steps; ++t) {
      const double x = target * static_cast<double>(t) / static_cast<double>(steps);
      states[t][0] = x;
      actions[t][0] = target - x;
      actions[t][6] = e % 2 == 0 ? 1.0 : -1.0;
      const int col = static_cast<int>((0.5 + x) * (cam_w - 8));
      front[t].slice(0, cam_h / 2 - 4, cam_h / 2 + 4).slice(1, col, col + 8).fill_(230);
    }
    WriteRaw(dir / "states.f32", states);
    WriteRaw(dir / "actions.f32", actions);
    WriteRaw(dir / "front.rgb", front);
    WriteRaw(dir / "wrist.rgb", wrist);
    nlohmann::json ep = {{"task", "reach"},    {"instruction", e % 2 == 0 ? "go right" : "go left"},
                         {"seed", e},          {"success", true},
                         {"num_steps", steps}, {"shift", "none"}};
    std::ofstream(dir / "meta.json") << ep.dump(2);
  }
  return root.string();
}

TrainerOptions SmallRun(int64_t steps) {
  TrainerOptions o;
  o.steps = steps;
  o.batch_size = 4;
  o.lr = 1e-3;
  o.seed = 1;
  return o;
}

TEST(EpisodeDataset, LoadsAndComposesTheCameraLayout) {
  const auto dir = WriteDataset("episodes_load", 2, 12, 32, 24);  // Recorded at half the tiny size.
  const auto data = EpisodeDataset::Load(dir);
  ASSERT_EQ(data.episodes().size(), 2u);
  EXPECT_EQ(data.total_steps(), 24);
  EXPECT_EQ(data.episodes()[1].instruction, "go left");
  const auto config = PresetConfig("tiny");
  auto images = ComposeModelImages(config, data.episodes()[0], {0, 5});
  ASSERT_EQ(images.sizes(), (std::vector<int64_t>{2, 3, config.image_height, config.image_width}));
  // The wrist camera (uniform 40) is resized into the right half: 40 / 127.5 - 1.
  const auto& wrist = config.cameras[1];
  auto right = images.select(0, 0).slice(2, wrist.x, wrist.x + wrist.width);
  EXPECT_NEAR(right.mean().item<double>(), 40 / 127.5 - 1, 1e-5);
  EXPECT_LE(images.max().item<double>(), 1.0);
  EXPECT_GE(images.min().item<double>(), -1.0);
}

TEST(EpisodeDataset, TruncatedFileIsNamed) {
  const auto dir = WriteDataset("episodes_truncated", 1, 6, 64, 48);
  fs::resize_file(fs::path(dir) / "episode_000000" / "actions.f32", 10);
  try {
    EpisodeDataset::Load(dir);
    FAIL() << "expected std::runtime_error";
  } catch (const std::runtime_error& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find("actions.f32: 10 bytes, expected 168"), std::string::npos) << msg;
  }
}

TEST(Trainer, LossFallsOnATinyDataset) {
  const auto dir = WriteDataset("episodes_train", 2, 24, 64, 48);
  const auto data = EpisodeDataset::Load(dir);
  Trainer trainer(StwamModel::Random(PresetConfig("tiny"), 3), data, SmallRun(40));
  trainer.Prepare(false, nullptr);
  // A fixed batch and fixed draws before and after training.
  auto batch = trainer.SampleBatch();
  batch.context_video_dino = batch.context_video_dino.detach();
  batch.context_action = batch.context_video_dino;
  JointFlowLoss probe(trainer.model().mot(), FlowMatchScheduler(1000, 5.0));
  auto eval = [&] {
    torch::NoGradGuard no_grad;
    auto gen = at::detail::createCPUGenerator(17);
    double sum = 0;
    for (int i = 0; i < 4; ++i) sum += probe.Compute(batch, {}, gen).total.item<double>();
    return sum / 4;
  };
  const double before = eval();
  auto logs = trainer.Train(nullptr);
  ASSERT_EQ(logs.size(), 40u);
  EXPECT_EQ(trainer.step(), 40);
  for (const auto& l : logs) {
    EXPECT_TRUE(std::isfinite(l.total));
    EXPECT_LE(l.lr, 1e-3 + 1e-12);
  }
  const double after = eval();
  std::cout << "[Trainer] fixed-batch loss " << before << " -> " << after << "\n";
  EXPECT_LT(after, 0.8 * before);
}

TEST(Trainer, CheckpointLoadsAsAModelAndResumes) {
  const auto dir = WriteDataset("episodes_ckpt", 2, 16, 64, 48);
  const auto data = EpisodeDataset::Load(dir);
  const auto out = testing::MakeTempDir("trained_model");
  auto options = SmallRun(3);
  options.out_dir = out;
  Trainer trainer(StwamModel::Random(PresetConfig("tiny"), 4), data, options);
  trainer.Prepare(false, nullptr);
  trainer.Train(nullptr);
  ASSERT_TRUE(fs::exists(fs::path(out) / "config.json"));
  ASSERT_TRUE(fs::exists(fs::path(out) / "optimizer.pt"));

  // The saved directory is a servable model with the trained weights and the computed statistics.
  auto loaded = StwamModel::Load(out);
  auto trained = StateDict(*trainer.model().mot());
  auto reloaded = StateDict(*loaded->mot());
  for (const auto& [name, t] : trained) EXPECT_TRUE(t.equal(reloaded.at(name))) << name;
  const auto& stats = loaded->normalizer().stats();
  EXPECT_NEAR(stats.action.max.defined() ? stats.action.max[6].item<double>() : 0.0, 1.0, 1e-6);
  auto policy = Policy::FromModel(std::move(loaded));
  PolicyQuery q;
  q.image = torch::zeros({3, 64, 96});
  q.state = torch::zeros({8});
  q.text = policy->EncodeInstruction("go right");
  auto actions = policy->Act({q}).actions;
  EXPECT_TRUE(torch::isfinite(actions).all().item<bool>());

  // Resume: a new trainer over the saved model continues at step 3 to step 5.
  auto resume_options = options;
  resume_options.steps = 5;
  Trainer resumed(StwamModel::Load(out), data, resume_options);
  resumed.RestoreOptimizer(out);
  EXPECT_EQ(resumed.step(), 3);
  resumed.Prepare(true, nullptr);
  EXPECT_EQ(resumed.Train(nullptr).size(), 2u);
}

// Training-time RTC: the saved config records the delays the model was trained with, and a policy over
// it serves such prefixes by conditioning.
TEST(Trainer, RtcMaxDelayIsRecordedInTheSavedConfig) {
  const auto dir = WriteDataset("episodes_rtc", 2, 16, 64, 48);
  const auto data = EpisodeDataset::Load(dir);
  const auto out = testing::MakeTempDir("trained_rtc_model");
  auto options = SmallRun(2);
  options.out_dir = out;
  options.rtc_max_delay = 4;
  Trainer trainer(StwamModel::Random(PresetConfig("tiny"), 4), data, options);
  trainer.Prepare(false, nullptr);
  for (const auto& l : trainer.Train(nullptr)) EXPECT_TRUE(std::isfinite(l.total));
  auto loaded = StwamModel::Load(out);
  EXPECT_EQ(loaded->config().rtc.training_max_delay, 4);
  std::ifstream state(fs::path(out) / "trainer_state.json");
  EXPECT_EQ(nlohmann::json::parse(state).at("rtc_max_delay").get<int64_t>(), 4);
  // More than half the horizon cannot satisfy d <= s <= H - d.
  options.rtc_max_delay = PresetConfig("tiny").action_horizon / 2 + 1;
  EXPECT_THROW(Trainer(StwamModel::Random(PresetConfig("tiny"), 4), data, options), std::invalid_argument);
}

// Loss weights: the same first step (same weights, batch and draws) under other weights logs each raw
// term scaled by its own weight, sums them into the total, and records the weights for a resume.
TEST(Trainer, LossWeightsScaleEachTermAndAreSaved) {
  const auto dir = WriteDataset("episodes_weights", 2, 16, 64, 48);
  const auto data = EpisodeDataset::Load(dir);
  auto first_step = [&](const JointLossWeights& weights, const std::string& out) {
    auto options = SmallRun(1);
    options.loss_weights = weights;
    options.out_dir = out;
    Trainer trainer(StwamModel::Random(PresetConfig("tiny"), 4), data, options);
    trainer.Prepare(false, nullptr);
    const auto logs = trainer.Train(nullptr);
    EXPECT_EQ(logs.size(), 1u);
    return logs.front();
  };
  const auto paper = first_step({}, "");
  const auto out = testing::MakeTempDir("weighted_model");
  const auto weighted = first_step({0.5, 0.0, 4.0}, out);
  ASSERT_GT(paper.action, 0);
  EXPECT_NEAR(weighted.video, 0.5 * paper.video, 1e-5 * paper.video);
  EXPECT_EQ(weighted.dino, 0);
  EXPECT_NEAR(weighted.action, 4.0 * paper.action, 1e-5 * paper.action);
  EXPECT_NEAR(weighted.total, weighted.video + weighted.action, 1e-5 * weighted.total);
  std::ifstream state_file(fs::path(out) / "trainer_state.json");
  const auto state = nlohmann::json::parse(state_file);
  EXPECT_EQ(state.at("video_loss_weight").get<double>(), 0.5);
  EXPECT_EQ(state.at("dino_loss_weight").get<double>(), 0.0);
  EXPECT_EQ(state.at("action_loss_weight").get<double>(), 4.0);
}

// sample_within: with the clean episodes' statistics kept, a policy-driven recording's excursions (a state
// or an action far outside the demonstrated range) are never drawn; the other steps still are.
TEST(Trainer, SampleWithinDrawsOnlyStepsInsideTheBound) {
  constexpr int64_t kSteps = 40;
  const auto clean = EpisodeDataset::Load(WriteDataset("episodes_clean", 2, kSteps, 64, 48));
  const auto dir = WriteDataset("episodes_excursion", 2, kSteps, 64, 48);
  {
    auto ep = EpisodeDataset::Load(dir).episodes()[1];
    auto states = ep.states.clone(), actions = ep.actions.clone();
    states[30][0] = 5.0;
    states[31][0] = -5.0;
    actions[20][3] = 2.0;
    WriteRaw(fs::path(dir) / "episode_000001" / "states.f32", states);
    WriteRaw(fs::path(dir) / "episode_000001" / "actions.f32", actions);
  }
  const auto data = EpisodeDataset::Load(dir);
  std::vector<torch::Tensor> actions, states;
  for (const auto& ep : clean.episodes()) {
    actions.push_back(ep.actions);
    states.push_back(ep.states);
  }
  const ModelConfig config = PresetConfig("tiny");
  auto with_clean_stats = [&] {
    auto model = StwamModel::Random(config, 4);
    model->SetNormalizer(ActionStateNormalizer::FromStats(
        ActionStateNormalizer::ComputeStats(actions, states, config.action_horizon), config.normalization));
    return model;
  };
  auto options = SmallRun(1);
  options.sample_within = 1.5;
  Trainer filtered(with_clean_stats(), data, options);
  filtered.Prepare(/*keep_stats=*/true, nullptr);
  // Out: the two far states (after step 20), and every chunk that contains step 20's action.
  const int64_t h = config.action_horizon;
  const int64_t chunks_with_20 = 20 - std::max<int64_t>(0, 21 - h) + 1;
  EXPECT_EQ(filtered.total_steps(), 2 * kSteps);
  EXPECT_EQ(filtered.drawable_steps(), 2 * kSteps - 2 - chunks_with_20);
  auto max_action = [](Trainer* t) {
    double m = 0;
    for (int i = 0; i < 100; ++i) m = std::max(m, t->SampleBatch().actions.abs().max().item<double>());
    return m;
  };
  EXPECT_LE(max_action(&filtered), 1.5);
  // Without the bound the excursion is drawn (400 samples of 80 steps, 1 - (1 - 16/80)^400 ~ 1).
  options.sample_within = 0;
  Trainer all(with_clean_stats(), data, options);
  all.Prepare(/*keep_stats=*/true, nullptr);
  EXPECT_EQ(all.drawable_steps(), 2 * kSteps);
  EXPECT_GT(max_action(&all), 1.5);
  // Nothing inside the bound is an error, as is a negative bound.
  options.sample_within = 1e-9;
  Trainer none(with_clean_stats(), data, options);
  EXPECT_THROW(none.Prepare(true, nullptr), std::invalid_argument);
  options.sample_within = -1;
  EXPECT_THROW(Trainer(with_clean_stats(), data, options), std::invalid_argument);
}

// first_steps_weight: each episode's first steps are drawn that many times as often as the rest.
TEST(Trainer, FirstStepsWeightDrawsTheFirstStepsMoreOften) {
  constexpr int64_t kSteps = 40, kFirst = 5, kWeight = 4, kSamples = 800;
  const auto data = EpisodeDataset::Load(WriteDataset("episodes_first_steps", 2, kSteps, 64, 48));
  const ModelConfig config = PresetConfig("tiny");
  // The share of draws among the first kFirst steps, read off each sample's first action (unique per step).
  auto first_share = [&](Trainer* t) {
    std::vector<torch::Tensor> normalised;
    for (const auto& ep : data.episodes()) normalised.push_back(t->model().normalizer().NormalizeAction(ep.actions));
    int64_t first = 0;
    for (int64_t i = 0; i < kSamples / 4; ++i) {
      const auto rows = t->SampleBatch().actions.select(1, 0);
      for (int64_t b = 0; b < rows.size(0); ++b) {
        for (const auto& ep : normalised) {
          const auto step = (ep - rows[b]).abs().amax(1).argmin().item<int64_t>();
          if ((ep[step] - rows[b]).abs().max().item<double>() < 1e-6 && step < kFirst) ++first;
        }
      }
    }
    return static_cast<double>(first) / kSamples;
  };
  auto options = SmallRun(1);
  options.first_steps = kFirst;
  options.first_steps_weight = kWeight;
  Trainer weighted(StwamModel::Random(config, 4), data, options);
  weighted.Prepare(/*keep_stats=*/false, nullptr);
  EXPECT_EQ(weighted.total_steps(), 2 * kSteps);
  EXPECT_EQ(weighted.drawable_steps(), 2 * (kSteps + kFirst * (kWeight - 1)));
  // Expected 40/110 = 0.36 of the draws (standard error 0.017 over 800), against 10/80 = 0.125 unweighted.
  const double share = first_share(&weighted);
  EXPECT_GT(share, 0.28);
  EXPECT_LT(share, 0.45);
  options.first_steps_weight = 1;
  Trainer plain(StwamModel::Random(config, 4), data, options);
  plain.Prepare(false, nullptr);
  EXPECT_EQ(plain.drawable_steps(), 2 * kSteps);
  EXPECT_LT(first_share(&plain), 0.2);
  options.first_steps_weight = 0;
  EXPECT_THROW(Trainer(StwamModel::Random(config, 4), data, options), std::invalid_argument);
  options.first_steps_weight = 2;
  options.first_steps = -1;
  EXPECT_THROW(Trainer(StwamModel::Random(config, 4), data, options), std::invalid_argument);
}

// stwam-train encodes on every CPU and trains on --threads. The VAE latents (all that is encoded with
// --train_dino, as for the bundled model) are bit for bit the same on any thread count, so such a run's result
// does not depend on the machine; the frozen DINO's may differ in the last float bits (its GEMMs split the
// work differently).
TEST(Trainer, EncodingOnMoreThreadsKeepsTheLatents) {
  const auto dir = WriteDataset("episodes_threads", 2, 24, 64, 64);
  const auto data = EpisodeDataset::Load(dir);
  const int before = at::get_num_threads();
  auto encode = [&](int threads) {
    ConfigureCpuThreads(threads);
    Trainer t(StwamModel::Random(PresetConfig("demo"), 4), data, SmallRun(1));
    t.Prepare(false, nullptr);
    return t.SampleBatch();  // Same seed: the same samples.
  };
  const auto one = encode(1);
  const auto two = encode(2);
  ConfigureCpuThreads(before);
  EXPECT_TRUE(torch::equal(one.vae_latents, two.vae_latents));
  EXPECT_TRUE(torch::allclose(one.dino_latents, two.dino_latents, /*rtol=*/0, /*atol=*/1e-5))
      << (one.dino_latents - two.dino_latents).abs().max().item<float>();
  EXPECT_GT(one.vae_latents.abs().sum().item<double>(), 0);
}

// The encode cache: a second Prepare over the same episodes reads every episode's latents instead of
// encoding, and gets exactly the same ones; changed frames or another clip setting miss.
TEST(Trainer, EncodeCacheServesASecondPrepareExactly) {
  if (!EncodeCacheAvailable()) GTEST_SKIP() << "built without OpenSSL: no encode cache";
  const auto dir = WriteDataset("episodes_cache", 3, 16, 64, 48);
  const auto data = EpisodeDataset::Load(dir);
  auto options = SmallRun(1);
  options.encode_cache_dir = testing::MakeTempDir("encode_cache");
  Trainer first(StwamModel::Random(PresetConfig("tiny"), 4), data, options);
  first.Prepare(false, nullptr);
  EXPECT_EQ(first.encode_cache_hits(), 1);  // Episode 2 has episode 0's content (WriteDataset alternates).
  const auto fresh = first.SampleBatch();

  Trainer second(StwamModel::Random(PresetConfig("tiny"), 4), data, options);
  second.Prepare(false, nullptr);
  EXPECT_EQ(second.encode_cache_hits(), 3);
  const auto cached = second.SampleBatch();  // Same seed: the same samples.
  EXPECT_TRUE(torch::equal(cached.vae_latents, fresh.vae_latents));
  EXPECT_TRUE(torch::equal(cached.dino_latents, fresh.dino_latents));

  // Other encoder weights, or another clip stride, are another setup: a new folder, nothing read from the
  // first one (the one hit is episode 2 reading episode 0's fresh entry again).
  auto setups = [&] {
    return std::distance(fs::directory_iterator(options.encode_cache_dir), fs::directory_iterator());
  };
  Trainer other_weights(StwamModel::Random(PresetConfig("tiny"), 5), data, options);
  other_weights.Prepare(false, nullptr);
  EXPECT_EQ(other_weights.encode_cache_hits(), 1);
  EXPECT_EQ(setups(), 2);
  auto strided = options;
  strided.video_stride = 2;
  Trainer other_stride(StwamModel::Random(PresetConfig("tiny"), 4), data, strided);
  other_stride.Prepare(false, nullptr);
  EXPECT_EQ(other_stride.encode_cache_hits(), 1);
  EXPECT_EQ(setups(), 3);

  // One episode's frames changed on disk: that episode alone is encoded again.
  {
    std::fstream f(fs::path(dir) / "episode_000001" / "front.rgb", std::ios::in | std::ios::out | std::ios::binary);
    f.seekp(100);
    f.put(static_cast<char>(123));
  }
  const auto changed = EpisodeDataset::Load(dir);
  Trainer third(StwamModel::Random(PresetConfig("tiny"), 4), changed, options);
  third.Prepare(false, nullptr);
  EXPECT_EQ(third.encode_cache_hits(), 2);
}

TEST(ContentDigest, IsSha256AndSeesDtypeShapeAndBytes) {
  if (!EncodeCacheAvailable()) GTEST_SKIP() << "built without OpenSSL";
  ContentDigest empty;
  // SHA-256 of the 8-byte length prefix 0 of an empty string.
  empty.Add(std::string());
  EXPECT_EQ(empty.Hex(), "af5570f5a1810b7af78caf4bc70a660f0df51e42baf91d4de5b2328de0e83dfc");
  auto digest = [](const torch::Tensor& t) {
    ContentDigest d;
    d.Add(t);
    return d.Hex();
  };
  const auto a = torch::arange(6, torch::kFloat32);
  EXPECT_EQ(digest(a), digest(a.clone()));
  EXPECT_NE(digest(a), digest(a.view({2, 3})));
  EXPECT_NE(digest(a), digest(a.to(torch::kFloat64)));
  auto b = a.clone();
  b[5] = 5.5f;
  EXPECT_NE(digest(a), digest(b));
}

// --train_dino: the encoder learns from the current frame (its latent carries gradients, the future
// targets do not), its weights change, and the checkpoint carries them; without it DINO stays frozen.
TEST(Trainer, TrainDinoUpdatesTheEncoderAndSavesIt) {
  const auto dir = WriteDataset("episodes_dino", 2, 16, 64, 48);
  const auto data = EpisodeDataset::Load(dir);
  auto options = SmallRun(4);
  options.video_frames = 5;

  Trainer frozen(StwamModel::Random(PresetConfig("tiny"), 6), data, options);
  frozen.Prepare(false, nullptr);
  auto initial = StateDict(*frozen.model().dino());
  for (auto& [name, t] : initial) t = t.clone();
  frozen.Train(nullptr);
  for (const auto& [name, t] : StateDict(*frozen.model().dino())) EXPECT_TRUE(t.equal(initial.at(name))) << name;

  const auto out = testing::MakeTempDir("trained_dino");
  options.train_dino = true;
  options.out_dir = out;
  Trainer trainer(StwamModel::Random(PresetConfig("tiny"), 6), data, options);
  trainer.Prepare(false, nullptr);
  auto batch = trainer.SampleBatch();
  ASSERT_EQ(batch.dino_latents.size(2), 5);
  EXPECT_TRUE(batch.dino_latents.requires_grad());
  // Only the current frame (latent frame 0) carries gradients into the encoder; the targets do not.
  const auto patch_weight = trainer.model().dino()->named_parameters()["embeddings.patch_embeddings.weight"];
  batch.dino_latents.slice(2, 1).sum().backward({}, /*retain_graph=*/true);
  EXPECT_FALSE(patch_weight.grad().defined() && patch_weight.grad().abs().sum().item<double>() > 0);
  batch.dino_latents.slice(2, 0, 1).pow(2).sum().backward();
  ASSERT_TRUE(patch_weight.grad().defined());
  EXPECT_GT(patch_weight.grad().abs().sum().item<double>(), 0.0);
  trainer.Train(nullptr);
  double changed = 0;
  for (const auto& [name, t] : StateDict(*trainer.model().dino()))
    changed += (t - initial.at(name)).abs().sum().item<double>();
  EXPECT_GT(changed, 0.0);
  const auto reloaded = StateDict(*StwamModel::Load(out)->dino());
  for (const auto& [name, t] : StateDict(*trainer.model().dino())) EXPECT_TRUE(t.equal(reloaded.at(name))) << name;
  std::ifstream state_file(fs::path(out) / "trainer_state.json");
  EXPECT_TRUE(nlohmann::json::parse(state_file).at("train_dino").get<bool>());
}

TEST(ParameterEma, IsTheBiasCorrectedAverageAndSwapsBack) {
  auto p = torch::zeros({2});
  ParameterEma ema({p}, 0.5);
  for (double v : {1.0, 2.0, 3.0}) {
    p.fill_(v);
    ema.Update();
  }
  // (0.25 * 1 + 0.5 * 2 + 1 * 3) / (0.25 + 0.5 + 1): the first value is not pulled towards zero.
  EXPECT_NEAR(ema.average()[0][1].item<double>(), 4.25 / 1.75, 1e-6);
  EXPECT_EQ(ema.updates(), 3);
  ema.Swap();
  EXPECT_NEAR(p[0].item<double>(), 4.25 / 1.75, 1e-6);
  EXPECT_NEAR(ema.average()[0][0].item<double>(), 3.0, 1e-6);
  ema.Swap();
  EXPECT_NEAR(p[0].item<double>(), 3.0, 1e-6);

  // A restored average continues exactly as the original would.
  ParameterEma restored({p}, 0.5);
  restored.Restore(ema.average(), ema.updates());
  p.fill_(4.0);
  ema.Update();
  restored.Update();
  EXPECT_NEAR(restored.average()[0][0].item<double>(), (0.125 + 0.5 + 1.5 + 4) / 1.875, 1e-6);
  EXPECT_TRUE(restored.average()[0].allclose(ema.average()[0]));
  EXPECT_THROW(ParameterEma({p}, 1.0), std::invalid_argument);
  EXPECT_THROW(restored.Restore({p, p}, 1), std::invalid_argument);
}

std::vector<torch::Tensor> TrainedParameters(StwamModel& model) {
  std::vector<torch::Tensor> out;
  for (auto* m : model.TrainableModules())
    for (const auto& p : m->parameters()) out.push_back(p.detach().clone());
  return out;
}

// With ema_decay the model directory holds the average of the steps' weights (what gets served) and
// training_weights.pt the live ones, from which a resumed run continues.
TEST(Trainer, EmaSavesTheAverageAndResumesFromTheLiveWeights) {
  const auto dir = WriteDataset("episodes_ema", 2, 16, 64, 48);
  const auto data = EpisodeDataset::Load(dir);
  const auto out = testing::MakeTempDir("trained_ema");
  auto options = SmallRun(3);
  options.out_dir = out;
  options.ema_decay = 0.5;
  Trainer trainer(StwamModel::Random(PresetConfig("tiny"), 4), data, options);
  trainer.Prepare(false, nullptr);
  std::vector<std::vector<torch::Tensor>> history;  // Live weights after each step.
  trainer.Train([&](const TrainStepLog&) { history.push_back(TrainedParameters(trainer.model())); });
  ASSERT_EQ(history.size(), 3u);
  ASSERT_TRUE(fs::exists(fs::path(out) / "training_weights.pt"));

  auto saved = TrainedParameters(*StwamModel::Load(out));
  const auto live = TrainedParameters(trainer.model());
  ASSERT_EQ(saved.size(), live.size());
  double moved = 0;
  for (size_t i = 0; i < saved.size(); ++i) {
    auto expected = (0.25 * history[0][i] + 0.5 * history[1][i] + history[2][i]) / 1.75;
    EXPECT_TRUE(saved[i].allclose(expected, 1e-5, 1e-6)) << "parameter " << i;
    EXPECT_TRUE(live[i].equal(history[2][i])) << "the save left the live weights changed, parameter " << i;
    moved += (saved[i] - live[i]).abs().sum().item<double>();
  }
  EXPECT_GT(moved, 0.0);
  std::ifstream state_file(fs::path(out) / "trainer_state.json");
  const auto state = nlohmann::json::parse(state_file);
  EXPECT_DOUBLE_EQ(state.at("ema_decay").get<double>(), 0.5);
  EXPECT_EQ(state.at("ema_updates").get<int64_t>(), 3);

  auto resume_options = options;
  resume_options.steps = 4;
  Trainer resumed(StwamModel::Load(out), data, resume_options);
  resumed.RestoreOptimizer(out);
  const auto resumed_live = TrainedParameters(resumed.model());
  ASSERT_NE(resumed.ema(), nullptr);
  EXPECT_EQ(resumed.ema()->updates(), 3);
  for (size_t i = 0; i < live.size(); ++i) {
    EXPECT_TRUE(resumed_live[i].equal(live[i])) << "parameter " << i;
    EXPECT_TRUE(resumed.ema()->average()[i].equal(saved[i])) << "parameter " << i;
  }
  resumed.Prepare(true, nullptr);
  EXPECT_EQ(resumed.Train(nullptr).size(), 1u);

  // Resumed without the average, the run saves its live weights as the model and drops the stale file.
  resume_options.ema_decay = 0;
  resume_options.steps = 5;
  Trainer plain(StwamModel::Load(out), data, resume_options);
  plain.RestoreOptimizer(out);
  EXPECT_EQ(plain.ema(), nullptr);
  plain.Prepare(true, nullptr);
  plain.Train(nullptr);
  EXPECT_FALSE(fs::exists(fs::path(out) / "training_weights.pt"));
  const auto plain_saved = TrainedParameters(*StwamModel::Load(out));
  const auto plain_live = TrainedParameters(plain.model());
  for (size_t i = 0; i < plain_live.size(); ++i) EXPECT_TRUE(plain_saved[i].equal(plain_live[i])) << i;
}

TEST(Trainer, RejectsADatasetThatDoesNotFit) {
  const auto dir = WriteDataset("episodes_misfit", 1, 8, 64, 48);
  const auto data = EpisodeDataset::Load(dir);
  auto config = PresetConfig("tiny");
  config.cameras[1].name = "head";
  try {
    Trainer trainer(StwamModel::Random(config, 1), data, SmallRun(1));
    FAIL() << "expected std::invalid_argument";
  } catch (const std::invalid_argument& e) {
    EXPECT_NE(std::string(e.what()).find("no camera 'head'"), std::string::npos) << e.what();
  }
}

}  // namespace
}  // namespace stwam
