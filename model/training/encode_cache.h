// On-disk cache of the frozen encoders' outputs over a training dataset (Trainer::Prepare), so that a
// second training on the same episodes with the same encoders and clip settings skips the encoder
// pass. Entries are keyed by SHA-256 digests (OpenSSL) of what they depend on: the episode's content,
// and a setup key over the encoder weights, their config and the clip settings.
#pragma once

#include <torch/torch.h>

#include <optional>
#include <string>
#include <vector>

#include "model/io/safetensors.h"
#include "model/training/episode_dataset.h"

namespace stwam {

// Incremental SHA-256. Not thread-safe; one digest per object.
class ContentDigest {
 public:
  ContentDigest();
  ~ContentDigest();
  ContentDigest(const ContentDigest&) = delete;
  ContentDigest& operator=(const ContentDigest&) = delete;

  void Add(const std::string& text);
  // The tensor's dtype, shape and bytes (made contiguous on the CPU).
  void Add(const torch::Tensor& tensor);
  // Every named tensor of `module` (parameters and buffers), in name order.
  void Add(const torch::nn::Module& module);
  // Lower-case hex; the digest can no longer be added to.
  std::string Hex();

 private:
  struct State;
  std::unique_ptr<State> state_;
};

// The content key of one recorded episode: its states, actions and every camera's frames.
std::string EpisodeDigest(const RecordedEpisode& episode);

// Whether this build has the cache (it needs OpenSSL's libcrypto).
bool EncodeCacheAvailable();

// Entries live in `dir`/`setup_key`/`episode_key`.safetensors. Load and Store may run on any thread;
// Store writes atomically (temporary file, then rename), so a reader sees a whole entry or none.
class EncodeCache {
 public:
  EncodeCache(std::string dir, std::string setup_key);

  // The entry's tensors, or nullopt when absent or unreadable (a corrupt entry is a miss, reported on
  // stderr, and is overwritten by the next Store).
  std::optional<TensorMap> Load(const std::string& episode_key) const;
  // Throws std::runtime_error naming the path if the entry cannot be written.
  void Store(const std::string& episode_key, const TensorMap& tensors) const;
  // The folder holding this setup's entries.
  std::string SetupDir() const;

 private:
  std::string dir_, setup_key_;
};

}  // namespace stwam
