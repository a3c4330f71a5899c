// Reading and writing official ST-WAM `.pt` checkpoints: `torch.save` zip archives whose `data.pkl`
// is a protocol-2 pickle of nested (Ordered)dicts of tensors, with one `data/<key>` record per storage.
//
// LibTorch 1.13's torch::pickle_load cannot read these, so this module has its own unpickler for the
// state-dict subset of pickle (unpickler.h). A checkpoint is untrusted input: the zip guard (zip_guard.h)
// checks the archive before LibTorch's reader opens it, only a fixed whitelist of globals is accepted,
// nothing is ever executed, and every offset, size and stride is checked against the storage it refers
// to. The values are PickleValues (pickle_value.h, part of this interface, with ToJson and FromJson);
// the writer is pickler.h.
#pragma once

#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "model/io/pickle_value.h"
#include "model/io/tensor_map.h"

namespace stwam {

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
