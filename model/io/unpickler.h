// The unpickler of torch.save's data.pkl: the state-dict subset of Python's pickle protocols 2 to 5.
//
// A checkpoint is untrusted input: only a fixed whitelist of globals is accepted (collections.OrderedDict,
// torch._utils._rebuild_tensor_v2 / _rebuild_parameter and the torch.*Storage types), nothing is ever
// executed, cycles are refused, and every offset, size and stride of a tensor is checked against the
// storage it views.
#pragma once

#include <torch/torch.h>

#include <cstddef>
#include <cstdint>
#include <functional>
#include <string>

#include "model/io/pickle_value.h"

namespace stwam {

// Fetches the storage record `data/<key>` as a 1-D CPU tensor of `numel` elements of `dtype` that owns
// (or keeps alive) its bytes. On failure it returns an undefined tensor and describes the problem in
// *error; it must not throw.
using StorageLoader =
    std::function<torch::Tensor(const std::string& key, torch::ScalarType dtype, int64_t numel, std::string* error)>;

// Unpickles the `size` bytes at `data` (borrowed for the call) into the pickled object. Each persistent
// id ('storage', torch.<T>Storage, key, location, numel) is resolved through `loader`, once per key;
// tensors view the storages it returns with the pickle's sizes, strides and offsets. Throws WeightError
// "<what>: data.pkl offset <n> (opcode <op>): <problem>" for a malformed or truncated pickle, a global
// outside the whitelist, a cycle, nesting deeper than 100 levels, or a view outside its storage, and
// "<what>: <problem>" when LibTorch fails. Thread-safe when `loader` is (no shared state).
PickleValue Unpickle(const uint8_t* data, size_t size, const std::string& what, const StorageLoader& loader);

}  // namespace stwam
