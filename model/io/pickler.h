// The pickler of torch.save's data.pkl: writes a PickleValue with the opcodes Python's pickle (protocol 2)
// emits for the same objects, so the file looks like one torch.save wrote (memo entries for every str,
// tuple, dict and tensor; batches of 1000 items), and collects the storages its tensors refer to.
#pragma once

#include <torch/torch.h>

#include <string>
#include <vector>

#include "model/io/pickle_value.h"

namespace stwam {

// One storage of a pickled value: the bytes of the archive record `data/<key>`.
struct StorageRecord {
  std::string key;
  torch::Tensor flat;  // CPU, contiguous, 1-D.
};

// A pickled value: the bytes of data.pkl and the storage records its persistent ids name, in key order
// ("0", "1", ...).
struct PickledValue {
  std::string pickle;
  std::vector<StorageRecord> storages;
};

// Pickles `root`. Tensors keep their sizes, strides and storage offsets; views of one storage share one
// record (its bytes copied to the CPU). Throws WeightError "<what>: <problem>" for a dtype without a
// torch storage type, a non-strided or quantized tensor, tensors viewing one storage with different
// dtypes, a str that is not UTF-8, a cyclic value or one nested deeper than 100 levels, and for a tensor
// LibTorch cannot copy to the CPU. Thread-safe for distinct or unmutated values.
PickledValue Pickle(const PickleValue& root, const std::string& what);

}  // namespace stwam
