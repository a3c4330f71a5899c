// Named tensors as they appear in a checkpoint file, and strict loading into a module.
#pragma once

#include <torch/torch.h>

#include <map>
#include <string>
#include <vector>

namespace stwam {

// Parameter name -> tensor, ordered by name. Tensors may alias a memory-mapped file; the
// mapping stays alive as long as any tensor referring to it does.
using TensorMap = std::map<std::string, torch::Tensor>;

// Error raised for anything wrong with a weight file or its contents. The message names the
// file and, where it applies, the keys at fault.
class WeightError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// "[2,3]": a tensor's sizes as weight-file errors write them.
std::string ShapeString(c10::IntArrayRef sizes);

// Returns the entries of `tensors` whose names start with `prefix`, with the prefix removed.
TensorMap SubMap(const TensorMap& tensors, const std::string& prefix);

// Copies `tensors` into the parameters and buffers of `module` by name (converting dtype and
// device to the module's). Strict: throws WeightError listing every missing, unexpected and
// mis-shaped key, prefixed with `what` (e.g. the file name), each key written with `key_prefix` in
// front (the name it has in the file when `tensors` came from SubMap). `ignore_missing` names are
// allowed to be absent (left as they are). Not thread-safe with respect to other users of `module`.
void LoadStrict(torch::nn::Module& module, const TensorMap& tensors, const std::string& what,
                const std::vector<std::string>& ignore_missing = {}, const std::string& key_prefix = "");

// The parameters and persistent buffers of `module` as a TensorMap (tensors alias the module).
TensorMap StateDict(const torch::nn::Module& module);

}  // namespace stwam
