#include "fixture_config.h"

#include <fstream>

#include "model/normalizer.h"
#include "test_util.h"

namespace stwam::testing {

using nlohmann::json;

json FixtureConfig(const SafetensorsFile& file) { return json::parse(file.metadata.at("config")); }

DinoConfig DinoFromFixture(const json& j) {
  DinoConfig c;
  c.embed_dim = j.at("embed_dim").get<int>();
  c.num_heads = j.at("num_heads").get<int>();
  c.num_layers = j.at("num_layers").get<int>();
  c.patch_size = j.at("patch_size").get<int>();
  c.num_register_tokens = j.at("num_register_tokens").get<int>();
  c.mlp_ratio = j.at("mlp_ratio").get<double>();
  c.rope_theta = j.value("rope_theta", c.rope_theta);
  c.eps = j.value("layernorm_eps", c.eps);
  return c;
}

VaeConfig VaeFromFixture(const json& j) {
  VaeConfig c;
  c.z_dim = j.at("z_dim").get<int>();
  c.base_dim = j.at("dim").get<int>();
  c.dim_mult = j.at("dim_mult").get<std::vector<int>>();
  c.num_res_blocks = j.at("num_res_blocks").get<int>();
  c.temporal_downsample = j.at("temperal_downsample").get<std::vector<bool>>();
  return c;
}

TextEncoderConfig T5FromFixture(const json& j) {
  TextEncoderConfig c;
  c.vocab_size = j.at("vocab").get<int>();
  c.dim = j.at("dim").get<int>();
  c.dim_attn = j.at("dim_attn").get<int>();
  c.ffn_dim = j.at("dim_ffn").get<int>();
  c.num_heads = j.at("num_heads").get<int>();
  c.num_layers = j.at("num_layers").get<int>();
  c.num_buckets = j.at("num_buckets").get<int>();
  c.max_distance = j.at("max_dist").get<int>();
  c.max_length = j.at("seq_len").get<int>();
  c.eps = j.at("eps").get<double>();
  return c;
}

CairConfig CairFromFixture(const json& j) {
  CairConfig c;
  c.vlm_dim = j.at("d_q").get<int>();
  c.resampler_dim = j.at("resampler_dim").get<int>();
  c.num_heads = j.at("num_heads").get<int>();
  c.num_layers = j.at("num_resampler_layers").get<int>();
  c.num_output_tokens = j.at("num_output_tokens").get<int>();
  c.eps = j.value("layernorm_eps", 1e-5);
  return c;
}

ModelConfig ActionPathModelConfig(const json& j) {
  ModelConfig c = PresetConfig("tiny");
  c.name = "parity-fixture";
  c.preset.clear();
  const auto hw = j.at("image_hw").get<std::vector<int>>();
  c.image_height = hw.at(0);
  c.image_width = hw.at(1);
  c.cameras = {{"front", c.image_width, c.image_height, 0, 0, false}};
  c.action_dim = j.at("action_dim").get<int>();
  c.state_dim = j.at("proprio_dim").get<int>();
  c.action_horizon = j.at("action_horizon").get<int>();
  c.replan_steps = c.action_horizon;
  c.num_inference_steps = j.at("steps").get<int>();
  c.sigma_shift = j.at("shift").get<double>();
  auto& m = c.mot;
  m.num_layers = j.at("num_layers").get<int>();
  m.num_heads = j.at("num_heads").get<int>();
  m.head_dim = j.at("attn_head_dim").get<int>();
  m.freq_dim = j.at("freq_dim").get<int>();
  m.text_dim = j.at("text_dim").get<int>();
  m.eps = j.at("eps").get<double>();
  const auto& video = j.at("video");
  m.video = {video.at("hidden_dim").get<int>(), video.at("ffn_dim").get<int>(), video.at("in_dim").get<int>(),
             video.at("out_dim").get<int>(), video.at("patch_size").get<std::array<int, 3>>()};
  const auto& dino = j.at("dino");
  c.dino.embed_dim = dino.at("embed_dim").get<int>();
  c.dino.num_heads = dino.at("num_heads").get<int>();
  c.dino.num_layers = dino.at("num_layers").get<int>();
  c.dino.patch_size = dino.at("patch_size").get<int>();
  c.dino.num_register_tokens = dino.at("num_register_tokens").get<int>();
  c.dino.mlp_ratio = dino.at("mlp_ratio").get<double>();
  const auto& dino_dit = j.at("dino_dit");
  m.dino = {dino_dit.at("hidden_dim").get<int>(), dino_dit.at("ffn_dim").get<int>(), c.dino.embed_dim, c.dino.embed_dim,
            dino_dit.at("latent_patch_size").get<std::array<int, 3>>()};
  const auto& action = j.at("action_dit");
  m.action = {
      action.at("hidden_dim").get<int>(), action.at("ffn_dim").get<int>(), c.action_dim, c.action_dim, {1, 1, 1}};
  c.vae.base_dim = j.at("vae_dim").get<int>();
  c.vae.z_dim = m.video.in_dim;
  // No text encoder in the fixtures (contexts are inputs); its width must still match the MoT.
  c.text.weights.clear();
  c.text.dim = c.text.dim_attn = m.text_dim;
  c.text.num_heads = 1;
  c.text.max_length = j.at("text_len").get<int>();
  const auto& cair = j.at("cair");
  c.cair = CairFromFixture(cair);
  c.cair.enabled = true;
  c.history_offsets = cair.at("history_offsets").get<std::vector<int>>();
  c.vlm.hidden_dim = c.cair.vlm_dim;
  c.Validate();
  return c;
}

std::string ActionPathModelDir(const std::string& checkpoint_file) {
  const std::string fixtures = ParityDir();
  ModelConfig c = ActionPathModelConfig(FixtureConfig(LoadFixture("stwam_action_path.weights.safetensors")));
  c.checkpoint = fixtures + "/" + checkpoint_file;
  c.dino.weights = fixtures + "/dino_encoder.timm.weights.safetensors";
  c.vae.weights = fixtures + "/wan_vae_encoder.weights.safetensors";
  auto dir = MakeTempDir("fixture-model");
  SaveConfigFile(c, dir + "/config.json");
  std::ofstream(dir + "/dataset_stats.json")
      << ActionStateNormalizer::Identity(c.action_dim, c.state_dim, "min_max").ToJson();
  return dir;
}

PolicyQuery ActionPathQuery(const TensorMap& io) {
  PolicyQuery q;
  q.image = io.at("input_image")[0];
  q.state = io.at("proprio")[0];
  q.history_dino = io.at("history_dino_latents")[0];
  auto text = std::make_shared<TextContext>();
  text->instruction = "pick up the black bowl";
  text->context = io.at("context")[0];
  q.text = text;
  q.noise_seed = static_cast<uint64_t>(io.at("noise_seed").item<int64_t>());
  q.vlm_hidden = io.at("qwen_hidden_states")[0];
  q.vlm_mask = io.at("qwen_attention_mask")[0];
  return q;
}

}  // namespace stwam::testing
