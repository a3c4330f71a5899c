// Reading and writing official ST-WAM `.pt` checkpoints: `torch.save` zip archives whose `data.pkl`
// is a protocol-2 pickle of nested (Ordered)dicts of tensors, with one `data/<key>` record per storage.
//
// LibTorch 1.13's torch::pickle_load cannot read these, so this module has its own unpickler for the
// state-dict subset of pickle. A checkpoint is untrusted input: only a fixed whitelist of globals is
// accepted (collections.OrderedDict, torch._utils._rebuild_tensor_v2 / _rebuild_parameter and the
// torch.*Storage types), nothing is ever executed, and every offset, size and stride is checked against
// the storage it refers to.
#pragma once

#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "model/io/tensor_map.h"

namespace stwam {

// A Python value as found in a checkpoint pickle. Lists, tuples and dicts are reference types, as in
// Python: copying a PickleValue shares the contents, and Append/Set are seen through every copy. Not
// thread-safe for concurrent mutation; concurrent reads are fine.
class PickleValue {
 public:
  enum class Kind { kNone, kBool, kInt, kDouble, kString, kList, kTuple, kDict, kTensor };

  PickleValue();  // None.
  static PickleValue Bool(bool value);
  static PickleValue Int(int64_t value);
  static PickleValue Double(double value);
  static PickleValue String(std::string value);
  static PickleValue List(std::vector<PickleValue> items = {});
  static PickleValue Tuple(std::vector<PickleValue> items = {});
  // An empty dict; `ordered` marks a collections.OrderedDict (what torch state_dict() returns). Both
  // kinds keep insertion order; the flag only decides how the dict is pickled again.
  static PickleValue Dict(bool ordered = false);
  static PickleValue Tensor(torch::Tensor tensor);

  Kind kind() const { return kind_; }
  bool is_none() const { return kind_ == Kind::kNone; }
  bool is_dict() const { return kind_ == Kind::kDict; }
  bool is_tensor() const { return kind_ == Kind::kTensor; }
  static const char* KindName(Kind kind);

  // Typed access. Each throws std::invalid_argument naming the actual kind when it does not match;
  // AsDouble also accepts an int.
  bool AsBool() const;
  int64_t AsInt() const;
  double AsDouble() const;
  const std::string& AsString() const;
  const torch::Tensor& AsTensor() const;
  const std::vector<PickleValue>& Items() const;  // List or tuple elements.

  // Dict access: keys (strings or ints) and values in insertion order. Throw std::invalid_argument
  // for a non-dict. Find returns nullptr for an absent key; the pointer lives as long as the dict is
  // not mutated.
  bool IsOrderedDict() const;
  const std::vector<PickleValue>& Keys() const;
  const std::vector<PickleValue>& Values() const;
  const PickleValue* Find(const std::string& key) const;
  size_t size() const;  // Elements of a list, tuple or dict.

  // Building values to write. Append needs a list; Set needs a dict and a str or int key, and
  // replaces the value of an existing key in place (as Python does). Throw std::invalid_argument.
  void Append(PickleValue item);
  void Set(PickleValue key, PickleValue value);
  void Set(const std::string& key, PickleValue value) { Set(String(key), std::move(value)); }

 private:
  friend struct PickleValueAccess;  // The unpickler's bookkeeping (see checkpoint.cc).
  struct Container;

  explicit PickleValue(Kind kind);

  Kind kind_;
  bool bool_ = false;
  int64_t int_ = 0;
  double double_ = 0;
  std::string string_;
  torch::Tensor tensor_;
  std::shared_ptr<Container> container_;  // List, tuple and dict contents.
};

// The unpickled content of a checkpoint file.
struct CheckpointPayload {
  std::string source;  // The file name (or the `what` given to ParseTorchCheckpoint), for messages.
  PickleValue root;    // The pickled object: a dict for every torch.save'd checkpoint.
};

// The payload keys of an ST-WAM checkpoint that hold state dicts.
extern const std::vector<std::string> kStwamStateDictKeys;  // {"mot", "proprio_encoder", "semantic_history_encoder"}

// Reads a torch.save zip checkpoint. Tensors are CPU tensors owning copies of their storages (views
// of one storage share it, with the file's sizes, strides and offsets). Throws WeightError naming the
// file and the precise problem for a missing/truncated/non-zip file, a missing data.pkl or storage
// record, a malformed pickle, or a global outside the whitelist. Thread-safe (no shared state).
CheckpointPayload ReadTorchCheckpoint(const std::string& path);

// The same for archive bytes already in memory; `what` names the source in errors.
CheckpointPayload ParseTorchCheckpoint(const std::string& bytes, const std::string& what);

// Flattens the state dicts payload.root[key] for each of `keys` into `<key>.<name>` (nested dicts
// join their keys with '.'), e.g. `mot.mixtures.video.blocks.0.self_attn.q.weight`. Absent keys are
// skipped; throws WeightError naming the entry when one is not a dict of tensors or a name repeats.
TensorMap FlattenStateDicts(const CheckpointPayload& payload,
                            const std::vector<std::string>& keys = kStwamStateDictKeys);

// The top-level entries of payload.root that contain no tensor (step, torch_dtype, loss_config,
// dino_future_mode, semantic_history_config, ...), as a JSON object in file order. Conversion as
// Python's json.dumps: None -> null, tuples -> arrays, int dict keys -> strings. Throws WeightError if
// the root is not a dict.
nlohmann::ordered_json NonTensorEntries(const CheckpointPayload& payload);

// JSON conversions of values without tensors (see NonTensorEntries). ToJson throws
// std::invalid_argument for a tensor; FromJson maps arrays to lists and objects to plain dicts, and
// throws std::invalid_argument for binary values or integers above INT64_MAX.
nlohmann::ordered_json ToJson(const PickleValue& value);
PickleValue FromJson(const nlohmann::ordered_json& json);

// The payload the official `save_checkpoint` writes, rebuilt from tensors flattened as by
// FlattenStateDicts and the non-tensor entries: top-level keys in the official order (mot, step,
// torch_dtype, loss_config, dino_future_mode, proprio_encoder, intent_encoder, intent_config,
// semantic_history_encoder, semantic_history_config, then any others), state dicts as OrderedDicts
// except semantic_history_encoder (a plain dict, as adapter_state_dict returns). Throws
// std::invalid_argument for a tensor name without a '.' or a key both in `flat` and in `non_tensor`.
PickleValue MakeOfficialCheckpointPayload(const TensorMap& flat, const nlohmann::ordered_json& non_tensor);

// Writes `root` as a torch.save zip archive (folder `archive/`, protocol-2 data.pkl, one record per
// storage, version 3) that Python's torch.load and ReadTorchCheckpoint accept. Tensors keep their
// sizes, strides and storage offsets (views of one storage share one record) and are moved to CPU
// first. The file is written to `<path>.tmp` and renamed. Throws WeightError on I/O failure, an
// unsupported dtype or layout, or a cyclic or too deeply nested value.
void WriteTorchCheckpoint(const std::string& path, const PickleValue& root);

// WriteTorchCheckpoint(path, MakeOfficialCheckpointPayload(flat, non_tensor)).
void WriteTorchCheckpoint(const std::string& path, const TensorMap& flat, const nlohmann::ordered_json& non_tensor);

// The archive bytes WriteTorchCheckpoint would write for `root`; `what` names the target in errors.
std::string SerializeTorchCheckpoint(const PickleValue& root, const std::string& what);

}  // namespace stwam
