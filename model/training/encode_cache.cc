#include "model/training/encode_cache.h"

#include <filesystem>
#include <iostream>
#include <sstream>
#include <stdexcept>

#ifdef STWAM_HAVE_OPENSSL
#include <openssl/evp.h>
#endif

namespace stwam {

namespace fs = std::filesystem;

struct ContentDigest::State {
#ifdef STWAM_HAVE_OPENSSL
  EVP_MD_CTX* ctx = nullptr;
#endif
};

#ifdef STWAM_HAVE_OPENSSL
ContentDigest::ContentDigest() : state_(std::make_unique<State>()) {
  state_->ctx = EVP_MD_CTX_new();
  if (state_->ctx == nullptr || EVP_DigestInit_ex(state_->ctx, EVP_sha256(), nullptr) != 1) {
    throw std::runtime_error("ContentDigest: cannot initialise SHA-256");
  }
}

ContentDigest::~ContentDigest() { EVP_MD_CTX_free(state_->ctx); }

void ContentDigest::Add(const std::string& text) {
  const uint64_t n = text.size();  // Length-prefixed: "ab" + "c" differs from "a" + "bc".
  EVP_DigestUpdate(state_->ctx, &n, sizeof(n));
  EVP_DigestUpdate(state_->ctx, text.data(), text.size());
}

void ContentDigest::Add(const torch::Tensor& tensor) {
  std::ostringstream header;
  header << c10::toString(tensor.scalar_type()) << tensor.sizes();
  Add(header.str());
  const auto t = tensor.detach().to(torch::kCPU).contiguous();
  EVP_DigestUpdate(state_->ctx, t.data_ptr(), t.numel() * t.element_size());
}

std::string ContentDigest::Hex() {
  unsigned char digest[EVP_MAX_MD_SIZE];
  unsigned int length = 0;
  EVP_DigestFinal_ex(state_->ctx, digest, &length);
  static const char kHex[] = "0123456789abcdef";
  std::string out;
  for (unsigned int i = 0; i < length; ++i) {
    out += kHex[digest[i] >> 4];
    out += kHex[digest[i] & 15];
  }
  return out;
}

bool EncodeCacheAvailable() { return true; }
#else
ContentDigest::ContentDigest() {
  throw std::runtime_error("ContentDigest: this build has no OpenSSL (install libssl-dev and reconfigure)");
}
ContentDigest::~ContentDigest() = default;
void ContentDigest::Add(const std::string&) {}
void ContentDigest::Add(const torch::Tensor&) {}
std::string ContentDigest::Hex() { return ""; }
bool EncodeCacheAvailable() { return false; }
#endif

void ContentDigest::Add(const torch::nn::Module& module) {
  for (const auto& p : module.named_parameters(/*recurse=*/true)) {
    Add(p.key());
    Add(p.value());
  }
  for (const auto& b : module.named_buffers(/*recurse=*/true)) {
    Add(b.key());
    Add(b.value());
  }
}

std::string EpisodeDigest(const RecordedEpisode& episode) {
  ContentDigest d;
  d.Add(episode.states);
  d.Add(episode.actions);
  for (const auto& [camera, frames] : episode.frames) {  // std::map: name order.
    d.Add(camera);
    d.Add(frames);
  }
  return d.Hex();
}

EncodeCache::EncodeCache(std::string dir, std::string setup_key)
    : dir_(std::move(dir)), setup_key_(std::move(setup_key)) {}

std::string EncodeCache::SetupDir() const { return (fs::path(dir_) / setup_key_).string(); }

std::optional<TensorMap> EncodeCache::Load(const std::string& episode_key) const {
  const auto path = fs::path(SetupDir()) / (episode_key + ".safetensors");
  std::error_code ec;
  if (!fs::exists(path, ec)) return std::nullopt;
  try {
    auto file = ReadSafetensors(path.string());
    TensorMap out;
    for (const auto& [name, t] : file.tensors) out[name] = t.clone();  // Detached from the mapping.
    return out;
  } catch (const std::exception& e) {
    std::cerr << "encode cache: ignoring unreadable " << path.string() << ": " << e.what() << "\n";
    return std::nullopt;
  }
}

void EncodeCache::Store(const std::string& episode_key, const TensorMap& tensors) const {
  std::error_code ec;
  fs::create_directories(SetupDir(), ec);
  if (ec) throw std::runtime_error("encode cache: cannot create " + SetupDir() + ": " + ec.message());
  WriteSafetensors((fs::path(SetupDir()) / (episode_key + ".safetensors")).string(), tensors);
}

}  // namespace stwam
