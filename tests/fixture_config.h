// Configurations of the parity fixtures, read from each file's own `config` metadata (the JSON the
// generator wrote), so that the parity tests run unchanged on fixtures made at other sizes.
#pragma once

#include <nlohmann/json.hpp>
#include <string>

#include "model/config.h"
#include "model/io/safetensors.h"
#include "model/policy.h"

namespace stwam::testing {

// The `config` metadata of `file` as JSON. Throws std::out_of_range when it has none.
nlohmann::json FixtureConfig(const SafetensorsFile& file);

// Per-module configurations, from the `config` of the module's own fixture.
DinoConfig DinoFromFixture(const nlohmann::json& config);       // dino_encoder.*
VaeConfig VaeFromFixture(const nlohmann::json& config);         // wan_vae_encoder.*
TextEncoderConfig T5FromFixture(const nlohmann::json& config);  // umt5_encoder.*
CairConfig CairFromFixture(const nlohmann::json& config);       // cair.* or the action path's "cair"

// The whole model of stwam_action_path.* (also used by training_loss.*): MoT experts, DINO and VAE
// sizes, CAIR, image size, horizon, state size, flow steps and shift; CAIR on, no text encoder.
ModelConfig ActionPathModelConfig(const nlohmann::json& config);

// A fresh model directory for the action-path fixture: config.json (ActionPathModelConfig of
// stwam_action_path.weights.safetensors) pointing at the fixture `checkpoint_file` and at the fixtures'
// DINO (timm naming) and VAE weights, and identity dataset stats. Call after STWAM_REQUIRE_FIXTURE; the
// caller removes the directory.
std::string ActionPathModelDir(const std::string& checkpoint_file);

// The action-path fixture's query: its image, state, DINO history, precomputed text context and Qwen
// hidden states, and noise seed (`io` is stwam_action_path.io.safetensors).
PolicyQuery ActionPathQuery(const TensorMap& io);

}  // namespace stwam::testing
