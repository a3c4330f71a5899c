#include "model/io/checkpoint.h"

#include <c10/util/Exception.h>
#include <caffe2/serialize/file_adapter.h>
#include <caffe2/serialize/inline_container.h>
#include <caffe2/serialize/read_adapter_interface.h>
#include <sys/stat.h>

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <map>
#include <tuple>
#include <unordered_set>

#include "model/io/checkpoint_internal.h"
#include "model/io/pickle_value_internal.h"
#include "model/io/pickler.h"
#include "model/io/unpickler.h"
#include "model/io/zip_guard.h"

namespace stwam {

static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__,
              "torch.save storages are raw little-endian bytes; a big-endian host would need byte swapping");

namespace {

using Container = PickleValueAccess::Container;
using Kind = PickleValue::Kind;
using caffe2::serialize::PyTorchStreamReader;
using caffe2::serialize::ReadAdapterInterface;

// ---------------------------------------------------------------------------------------------------
// Reading

// Reads from bytes held in memory.
class StringReadAdapter : public ReadAdapterInterface {
 public:
  explicit StringReadAdapter(const std::string& bytes) : bytes_(bytes) {}
  size_t size() const override { return bytes_.size(); }
  size_t read(uint64_t pos, void* buf, size_t n, const char* /*what*/) const override {
    if (pos >= bytes_.size()) return 0;
    n = std::min<size_t>(n, bytes_.size() - static_cast<size_t>(pos));
    std::memcpy(buf, bytes_.data() + pos, n);
    return n;
  }

 private:
  const std::string& bytes_;
};

// Opens the archive `open` returns, after the zip guard has checked it.
std::unique_ptr<PyTorchStreamReader> OpenArchive(const std::function<std::shared_ptr<ReadAdapterInterface>()>& open,
                                                 const std::string& what) {
  try {
    std::shared_ptr<ReadAdapterInterface> in = open();
    CheckClaimedRecordSizes(*in, what);
    return std::make_unique<PyTorchStreamReader>(in);
  } catch (const WeightError&) {
    throw;
  } catch (const c10::Error& e) {
    throw WeightError(what + ": not a readable torch.save zip archive: " + FirstLine(e.msg()));
  } catch (const std::exception& e) {  // e.g. std::stoull on a corrupt `version` record.
    throw WeightError(what + ": not a readable torch.save zip archive: " + e.what());
  }
}

// The bytes of the archive's data.pkl record.
std::tuple<at::DataPtr, size_t> ReadPickleRecord(PyTorchStreamReader& reader, const std::string& what) {
  try {
    if (!reader.hasRecord("data.pkl")) {
      std::string found;
      for (const auto& name : reader.getAllRecords())
        if (name.size() >= 8 && name.compare(name.size() - 8, 8, "data.pkl") == 0) found = name;
      throw WeightError(
          what + ": archive has no data.pkl record" +
          (found.empty() ? std::string() : " next to its version record (found '" + Printable(found) + "')") +
          "; not a torch.save checkpoint");
    }
    return reader.getRecord("data.pkl");
  } catch (const c10::Error& e) {
    throw WeightError(what + ": cannot read data.pkl: " + FirstLine(e.msg()));
  }
}

// Loads the unpickler's storages from the archive's data/<key> records; the tensors own the records' bytes.
StorageLoader ArchiveStorageLoader(PyTorchStreamReader& reader) {
  return
      [&reader](const std::string& key, torch::ScalarType dtype, int64_t numel, std::string* error) -> torch::Tensor {
        const std::string record = "data/" + key;
        try {
          if (!reader.hasRecord(record)) {
            *error = "missing storage record " + Printable(record);
            return {};
          }
          auto [ptr, size] = reader.getRecord(record);
          const uint64_t expected = static_cast<uint64_t>(numel) * c10::elementSize(dtype);
          if (size != expected) {
            *error = "storage record " + Printable(record) + " holds " + std::to_string(size) + " bytes, but " +
                     std::to_string(numel) + " elements of " + std::string(c10::toString(dtype)) + " need " +
                     std::to_string(expected);
            return {};
          }
          auto options = torch::TensorOptions().dtype(dtype);
          if (numel == 0) return torch::empty({0}, options);
          auto holder = std::make_shared<at::DataPtr>(std::move(ptr));
          return torch::from_blob(
              holder->get(), {numel}, [holder](void*) {}, options);
        } catch (const c10::Error& e) {
          *error = "cannot read storage record " + Printable(record) + ": " + FirstLine(e.msg());
          return {};
        }
      };
}

CheckpointPayload LoadArchive(const std::function<std::shared_ptr<ReadAdapterInterface>()>& open,
                              const std::string& what) {
  std::unique_ptr<PyTorchStreamReader> reader = OpenArchive(open, what);
  auto [pickle, pickle_size] = ReadPickleRecord(*reader, what);
  CheckpointPayload payload;
  payload.source = what;
  payload.root = Unpickle(static_cast<const uint8_t*>(pickle.get()), pickle_size, what, ArchiveStorageLoader(*reader));
  return payload;
}

// ---------------------------------------------------------------------------------------------------
// Conversions

void FlattenInto(const PickleValue& dict, const std::string& prefix, const std::string& source, int depth,
                 TensorMap& out) {
  if (depth > kMaxPickleDepth) throw WeightError(source + ": state dict '" + prefix + "' is nested too deeply");
  const auto& keys = dict.Keys();
  const auto& values = dict.Values();
  for (size_t i = 0; i < keys.size(); ++i) {
    if (keys[i].kind() != Kind::kString) {
      throw WeightError(source + ": state dict '" + prefix + "' has a " + PickleValue::KindName(keys[i].kind()) +
                        " key; parameter names are str");
    }
    const std::string name = prefix + "." + keys[i].AsString();
    if (values[i].is_tensor()) {
      if (!out.emplace(name, values[i].AsTensor()).second)
        throw WeightError(source + ": tensor name '" + name + "' occurs twice after flattening");
    } else if (values[i].is_dict()) {
      FlattenInto(values[i], name, source, depth + 1, out);
    } else {
      throw WeightError(source + ": state dict entry '" + name + "' is a " + PickleValue::KindName(values[i].kind()) +
                        ", not a tensor");
    }
  }
}

bool ContainsTensor(const PickleValue& v, std::unordered_set<const Container*>& seen, int depth) {
  if (v.is_tensor()) return true;
  Container* c = ContainerOf(v);
  if (!c || !seen.insert(c).second) return false;
  if (depth > kMaxPickleDepth)
    throw std::invalid_argument("value nested deeper than " + std::to_string(kMaxPickleDepth) + " levels");
  for (const auto& x : c->items)
    if (ContainsTensor(x, seen, depth + 1)) return true;
  for (const auto& x : c->values)
    if (ContainsTensor(x, seen, depth + 1)) return true;
  return false;
}

// ---------------------------------------------------------------------------------------------------
// Writing

// Writes the archive through `sink`, which must accept every byte (errors are the caller's to track:
// PyTorchStreamWriter cannot recover from a failing sink without terminating in its destructor).
void WriteArchive(const PickleValue& root, const std::string& what,
                  const std::function<size_t(const void*, size_t)>& sink) {
  const PickledValue pickled = Pickle(root, what);
  caffe2::serialize::PyTorchStreamWriter writer(sink);
  try {
    writer.writeRecord("data.pkl", pickled.pickle.data(), pickled.pickle.size());
    for (const auto& record : pickled.storages)
      writer.writeRecord("data/" + record.key, record.flat.data_ptr(), record.flat.nbytes());
    writer.writeEndOfFile();
  } catch (const c10::Error& e) {
    if (!writer.finalized()) {
      try {
        writer.writeEndOfFile();
      } catch (const c10::Error&) {
      }
    }
    throw WeightError(what + ": cannot write the zip archive: " + FirstLine(e.msg()));
  }
}

}  // namespace

// ---------------------------------------------------------------------------------------------------
// Public functions

const std::vector<std::string> kStwamStateDictKeys = {"mot", "proprio_encoder", "semantic_history_encoder"};

CheckpointPayload ReadTorchCheckpoint(const std::string& path) {
  struct stat st {};
  if (::stat(path.c_str(), &st) != 0) throw WeightError(path + ": cannot open: " + std::strerror(errno));
  if (!S_ISREG(st.st_mode)) throw WeightError(path + ": not a regular file");
  return LoadArchive([&] { return std::make_shared<caffe2::serialize::FileAdapter>(path); }, path);
}

CheckpointPayload ParseTorchCheckpoint(const std::string& bytes, const std::string& what) {
  return LoadArchive([&] { return std::make_shared<StringReadAdapter>(bytes); }, what);
}

TensorMap FlattenStateDicts(const CheckpointPayload& payload, const std::vector<std::string>& keys) {
  if (!payload.root.is_dict()) {
    throw WeightError(payload.source + ": checkpoint holds a " + PickleValue::KindName(payload.root.kind()) +
                      ", not a dict");
  }
  TensorMap out;
  for (const auto& key : keys) {
    const PickleValue* entry = payload.root.Find(key);
    if (!entry) continue;
    if (!entry->is_dict()) {
      throw WeightError(payload.source + ": entry '" + key + "' is a " + PickleValue::KindName(entry->kind()) +
                        ", not a state dict");
    }
    FlattenInto(*entry, key, payload.source, 0, out);
  }
  return out;
}

nlohmann::ordered_json NonTensorEntries(const CheckpointPayload& payload) {
  if (!payload.root.is_dict()) {
    throw WeightError(payload.source + ": checkpoint holds a " + PickleValue::KindName(payload.root.kind()) +
                      ", not a dict");
  }
  nlohmann::ordered_json out = nlohmann::ordered_json::object();
  const auto& keys = payload.root.Keys();
  const auto& values = payload.root.Values();
  for (size_t i = 0; i < keys.size(); ++i) {
    const std::string key = KeyString(keys[i]);
    try {
      std::unordered_set<const Container*> seen;
      if (ContainsTensor(values[i], seen, 0)) continue;
      out[key] = ToJson(values[i]);
    } catch (const std::invalid_argument& e) {
      throw WeightError(payload.source + ": entry '" + key + "': " + e.what());
    }
  }
  return out;
}

PickleValue MakeOfficialCheckpointPayload(const TensorMap& flat, const nlohmann::ordered_json& non_tensor) {
  static const std::vector<std::string> kOfficialOrder = {"mot",
                                                          "step",
                                                          "torch_dtype",
                                                          "loss_config",
                                                          "dino_future_mode",
                                                          "proprio_encoder",
                                                          "intent_encoder",
                                                          "intent_config",
                                                          "semantic_history_encoder",
                                                          "semantic_history_config"};
  if (!non_tensor.is_null() && !non_tensor.is_object())
    throw std::invalid_argument("non-tensor checkpoint entries must be a JSON object");
  std::map<std::string, PickleValue> groups;
  for (const auto& [name, tensor] : flat) {
    const size_t dot = name.find('.');
    if (dot == std::string::npos || dot == 0 || dot + 1 == name.size())
      throw std::invalid_argument("tensor name '" + name + "' is not of the form <payload_key>.<parameter>");
    const std::string group = name.substr(0, dot);
    auto it = groups.find(group);
    if (it == groups.end()) {
      // adapter_state_dict() returns a plain dict; module state_dict()s are OrderedDicts.
      it = groups.emplace(group, PickleValue::Dict(group != "semantic_history_encoder")).first;
    }
    it->second.Set(name.substr(dot + 1), PickleValue::Tensor(tensor));
  }
  if (non_tensor.is_object()) {
    for (auto it = non_tensor.begin(); it != non_tensor.end(); ++it) {
      if (groups.count(it.key()))
        throw std::invalid_argument("checkpoint entry '" + it.key() + "' is given both as tensors and as JSON");
    }
  }
  PickleValue root = PickleValue::Dict(false);
  std::unordered_set<std::string> done;
  auto add = [&](const std::string& key) {
    if (done.count(key)) return;
    if (auto g = groups.find(key); g != groups.end()) {
      root.Set(key, g->second);
      done.insert(key);
    } else if (non_tensor.is_object() && non_tensor.contains(key)) {
      root.Set(key, FromJson(non_tensor.at(key)));
      done.insert(key);
    }
  };
  for (const auto& key : kOfficialOrder) add(key);
  for (const auto& [key, group] : groups) add(key);
  if (non_tensor.is_object())
    for (auto it = non_tensor.begin(); it != non_tensor.end(); ++it) add(it.key());
  return root;
}

std::string SerializeTorchCheckpoint(const PickleValue& root, const std::string& what) {
  std::string out;
  WriteArchive(root, what, [&out](const void* data, size_t n) {
    out.append(static_cast<const char*>(data), n);
    return n;
  });
  return out;
}

void WriteTorchCheckpoint(const std::string& path, const PickleValue& root) {
  const std::string tmp = path + ".tmp";
  std::ofstream file(tmp, std::ios::binary | std::ios::trunc);
  if (!file) throw WeightError(path + ": cannot create " + tmp + ": " + std::strerror(errno));
  bool ok = true;
  try {
    WriteArchive(root, path, [&](const void* data, size_t n) {
      if (ok) ok = static_cast<bool>(file.write(static_cast<const char*>(data), static_cast<std::streamsize>(n)));
      return n;  // Always "succeed": see WriteArchive.
    });
  } catch (...) {
    file.close();
    std::remove(tmp.c_str());
    throw;
  }
  file.close();
  if (!ok || !file) {
    std::remove(tmp.c_str());
    throw WeightError(path + ": write to " + tmp + " failed (disk full?)");
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    const int err = errno;
    std::remove(tmp.c_str());
    throw WeightError(path + ": cannot rename " + tmp + ": " + std::strerror(err));
  }
}

void WriteTorchCheckpoint(const std::string& path, const TensorMap& flat, const nlohmann::ordered_json& non_tensor) {
  PickleValue root;
  try {
    root = MakeOfficialCheckpointPayload(flat, non_tensor);
  } catch (const std::invalid_argument& e) {
    throw WeightError(path + ": " + e.what());
  }
  WriteTorchCheckpoint(path, root);
}

}  // namespace stwam
