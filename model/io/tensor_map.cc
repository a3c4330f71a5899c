#include "model/io/tensor_map.h"

#include <algorithm>
#include <sstream>

namespace stwam {

std::string ShapeString(c10::IntArrayRef sizes) {
  std::ostringstream out;
  out << "[";
  for (size_t i = 0; i < sizes.size(); ++i) out << (i ? "," : "") << sizes[i];
  out << "]";
  return out.str();
}

namespace {

// Lists at most `limit` names so a wholly wrong file still gives a readable error.
void AppendList(std::ostringstream& out, const char* title, const std::vector<std::string>& names) {
  if (names.empty()) return;
  constexpr size_t kLimit = 40;
  out << "\n  " << title << " (" << names.size() << "):";
  for (size_t i = 0; i < names.size() && i < kLimit; ++i) out << "\n    " << names[i];
  if (names.size() > kLimit) out << "\n    ... and " << names.size() - kLimit << " more";
}

}  // namespace

TensorMap SubMap(const TensorMap& tensors, const std::string& prefix) {
  TensorMap out;
  for (auto it = tensors.lower_bound(prefix); it != tensors.end(); ++it) {
    if (it->first.compare(0, prefix.size(), prefix) != 0) break;
    out.emplace(it->first.substr(prefix.size()), it->second);
  }
  return out;
}

TensorMap StateDict(const torch::nn::Module& module) {
  TensorMap out;
  for (const auto& item : module.named_parameters(/*recurse=*/true)) out.emplace(item.key(), item.value());
  for (const auto& item : module.named_buffers(/*recurse=*/true)) out.emplace(item.key(), item.value());
  return out;
}

void LoadStrict(torch::nn::Module& module, const TensorMap& tensors, const std::string& what,
                const std::vector<std::string>& ignore_missing, const std::string& key_prefix) {
  TensorMap targets = StateDict(module);
  std::vector<std::string> missing, unexpected, mismatched;
  for (const auto& [name, target] : targets) {
    auto it = tensors.find(name);
    if (it == tensors.end()) {
      if (std::find(ignore_missing.begin(), ignore_missing.end(), name) == ignore_missing.end()) {
        missing.push_back(key_prefix + name);
      }
      continue;
    }
    if (it->second.sizes() != target.sizes()) {
      mismatched.push_back(key_prefix + name + ": file " + ShapeString(it->second.sizes()) + ", model " +
                           ShapeString(target.sizes()));
    }
  }
  for (const auto& [name, tensor] : tensors) {
    if (!targets.count(name)) unexpected.push_back(key_prefix + name);
  }
  if (!missing.empty() || !unexpected.empty() || !mismatched.empty()) {
    std::ostringstream out;
    out << what << ": weights do not match the model";
    AppendList(out, "missing keys", missing);
    AppendList(out, "unexpected keys", unexpected);
    AppendList(out, "shape mismatches", mismatched);
    throw WeightError(out.str());
  }
  torch::NoGradGuard no_grad;
  for (auto& [name, target] : targets) {
    auto it = tensors.find(name);
    if (it == tensors.end()) continue;
    target.copy_(it->second.to(target.device(), target.scalar_type()));
  }
}

}  // namespace stwam
