#include "model/io/pickler.h"

#include <c10/util/Exception.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <sstream>
#include <unordered_map>
#include <unordered_set>
#include <utility>

#include "model/io/checkpoint_internal.h"
#include "model/io/pickle_value_internal.h"
#include "model/io/tensor_map.h"

namespace stwam {
namespace {

using Kind = PickleValue::Kind;

constexpr size_t kBatchSize = 1000;

class Pickler {
 public:
  explicit Pickler(std::string what) : what_(std::move(what)) {}

  std::string Dump(const PickleValue& root) {
    out_ = "\x80\x02";
    Save(root, 0);
    out_.push_back('.');
    return std::move(out_);
  }

  std::vector<StorageRecord>& storages() { return storages_; }

 private:
  [[noreturn]] void Fail(const std::string& why) const { throw WeightError(what_ + ": " + why); }

  void Op(uint8_t op) { out_.push_back(static_cast<char>(op)); }
  void LE(uint64_t v, int n) {
    for (int i = 0; i < n; ++i) out_.push_back(static_cast<char>((v >> (8 * i)) & 0xff));
  }

  uint32_t Put() {
    const uint32_t index = next_memo_++;
    if (index < 256) {
      Op('q');
      LE(index, 1);
    } else {
      Op('r');
      LE(index, 4);
    }
    return index;
  }

  void Get(uint32_t index) {
    if (index < 256) {
      Op('h');
      LE(index, 1);
    } else {
      Op('j');
      LE(index, 4);
    }
  }

  void SaveInt(int64_t v) {
    if (v >= 0 && v <= 0xff) {
      Op('K');
      LE(static_cast<uint64_t>(v), 1);
    } else if (v >= 0 && v <= 0xffff) {
      Op('M');
      LE(static_cast<uint64_t>(v), 2);
    } else if (v >= INT32_MIN && v <= INT32_MAX) {
      Op('J');
      LE(static_cast<uint32_t>(static_cast<int32_t>(v)), 4);
    } else {  // LONG1 with the fewest two's-complement bytes, as Python's encode_long.
      int n = 1;
      while (n < 8) {
        const int64_t lo = -(int64_t{1} << (8 * n - 1)), hi = (int64_t{1} << (8 * n - 1)) - 1;
        if (v >= lo && v <= hi) break;
        ++n;
      }
      Op(0x8a);
      LE(static_cast<uint64_t>(n), 1);
      LE(static_cast<uint64_t>(v), n);
    }
  }

  void SaveString(const std::string& s) {
    auto it = string_memo_.find(s);
    if (it != string_memo_.end()) return Get(it->second);
    if (!IsValidUtf8(s)) Fail("string '" + Printable(s) + "' is not valid UTF-8");
    if (s.size() > UINT32_MAX) Fail("string longer than 4 GiB");
    Op('X');
    LE(s.size(), 4);
    out_ += s;
    string_memo_.emplace(s, Put());
  }

  void SaveGlobal(const std::string& module, const std::string& name) {
    const std::string full = module + "\n" + name + "\n";
    auto it = global_memo_.find(full);
    if (it != global_memo_.end()) return Get(it->second);
    Op('c');
    out_ += full;
    global_memo_.emplace(full, Put());
  }

  void SaveTuple(const std::vector<int64_t>& ints) {
    if (ints.empty()) return Op(')');
    if (ints.size() > 3) Op('(');
    for (int64_t v : ints) SaveInt(v);
    Op(ints.size() > 3 ? 't' : static_cast<uint8_t>(0x84 + ints.size()));
    Put();
  }

  void SaveEmptyOrderedDict() {
    SaveGlobal("collections", "OrderedDict");
    Op(')');
    Op('R');
  }

  void SaveTensor(const torch::Tensor& input) {
    const void* impl = input.unsafeGetTensorImpl();
    auto memo = tensor_memo_.find(impl);
    if (memo != tensor_memo_.end()) return Get(memo->second);
    if (input.layout() != torch::kStrided || input.is_quantized() || !input.has_storage()) {
      std::ostringstream layout;
      layout << input.layout() << (input.is_quantized() ? ", quantized" : "");
      Fail("only dense strided tensors can be written (got layout " + layout.str() + ")");
    }
    const StorageType* type = FindStorageType(input.scalar_type());
    if (!type) Fail("tensor dtype " + std::string(c10::toString(input.scalar_type())) + " has no torch storage type");
    torch::Tensor t = input.detach();
    const size_t itemsize = t.element_size();
    if (t.storage().nbytes() % itemsize != 0 || t.storage().nbytes() / itemsize > static_cast<size_t>(INT64_MAX))
      t = t.contiguous().clone();  // A storage shared with another dtype: write this tensor on its own.
    const c10::Storage storage = t.storage();
    const int64_t numel = static_cast<int64_t>(storage.nbytes() / itemsize);

    // Views of one storage share one record, like torch.save; the key is the storage's identity.
    std::string key;
    const void* data = storage.data();  // Read only; LibTorch 2.x returns const void* here.
    auto found = data ? storage_keys_.find(data) : storage_keys_.end();
    if (found != storage_keys_.end()) {
      if (found->second.dtype != t.scalar_type() || found->second.numel != numel)
        Fail("tensors viewing the same storage with different dtypes cannot be written");
      key = found->second.key;
    } else {
      key = std::to_string(storages_.size());
      if (data) storage_keys_.emplace(data, StorageKey{key, t.scalar_type(), numel});
      torch::Tensor flat = numel == 0 ? torch::empty({0}, torch::TensorOptions().dtype(t.scalar_type()))
                                      : torch::from_blob(
                                            const_cast<void*>(data), {numel}, [storage](void*) {},
                                            torch::TensorOptions().dtype(t.scalar_type()).device(t.device()));
      storages_.push_back({key, flat.cpu().contiguous()});
    }

    SaveGlobal("torch._utils", "_rebuild_tensor_v2");
    Op('(');
    Op('(');  // Persistent id ('storage', torch.XStorage, key, location, numel).
    SaveString("storage");
    SaveGlobal("torch", type->name);
    SaveString(key);
    SaveString("cpu");
    SaveInt(numel);
    Op('t');
    Put();
    Op('Q');
    SaveInt(t.storage_offset());
    SaveTuple(t.sizes().vec());
    SaveTuple(t.strides().vec());
    Op(0x89);  // requires_grad=False: a state dict holds detached tensors.
    SaveEmptyOrderedDict();
    Put();
    Op('t');
    Put();
    Op('R');
    tensor_memo_.emplace(impl, Put());
  }

  template <typename SaveEntry>
  void Batch(size_t n, SaveEntry save_entry, uint8_t one, uint8_t many) {
    for (size_t start = 0; start < n; start += kBatchSize) {
      const size_t count = std::min(kBatchSize, n - start);
      if (count > 1) Op('(');
      for (size_t i = start; i < start + count; ++i) save_entry(i);
      Op(count > 1 ? many : one);
    }
  }

  void Save(const PickleValue& v, int depth) {
    if (depth > kMaxPickleDepth) Fail("value nested deeper than " + std::to_string(kMaxPickleDepth) + " levels");
    switch (v.kind()) {
      case Kind::kNone:
        return Op('N');
      case Kind::kBool:
        return Op(v.AsBool() ? 0x88 : 0x89);
      case Kind::kInt:
        return SaveInt(v.AsInt());
      case Kind::kDouble: {
        const double d = v.AsDouble();
        uint64_t bits;
        std::memcpy(&bits, &d, sizeof(bits));
        Op('G');
        for (int i = 7; i >= 0; --i) out_.push_back(static_cast<char>((bits >> (8 * i)) & 0xff));
        return;
      }
      case Kind::kString:
        return SaveString(v.AsString());
      case Kind::kTensor:
        return SaveTensor(v.AsTensor());
      default:
        return SaveContainer(v, depth);
    }
  }

  // A tuple, list or dict, memoized by identity: a container shared by several parents is written once.
  void SaveContainer(const PickleValue& v, int depth) {
    const PickleValueAccess::Container* c = ContainerOf(v);
    // Python would pickle a cycle as a reference to the memo; the reader refuses cycles, so the writer
    // does too.
    if (in_progress_.count(c)) Fail("cyclic value (a container contains itself)");
    auto memo = container_memo_.find(c);
    if (memo != container_memo_.end()) return Get(memo->second);
    in_progress_.insert(c);
    if (v.kind() == Kind::kTuple) {
      const auto& items = v.Items();
      if (items.empty()) {
        Op(')');
      } else {
        if (items.size() > 3) Op('(');
        for (const auto& x : items) Save(x, depth + 1);
        Op(items.size() > 3 ? 't' : static_cast<uint8_t>(0x84 + items.size()));
        container_memo_.emplace(c, Put());
      }
    } else if (v.kind() == Kind::kList) {
      Op(']');
      container_memo_.emplace(c, Put());
      const auto& items = v.Items();
      Batch(
          items.size(), [&](size_t i) { Save(items[i], depth + 1); }, 'a', 'e');
    } else {
      if (v.IsOrderedDict())
        SaveEmptyOrderedDict();
      else
        Op('}');
      container_memo_.emplace(c, Put());
      const auto& keys = v.Keys();
      const auto& values = v.Values();
      Batch(
          keys.size(),
          [&](size_t i) {
            Save(keys[i], depth + 1);
            Save(values[i], depth + 1);
          },
          's', 'u');
    }
    in_progress_.erase(c);
  }

  struct StorageKey {
    std::string key;
    torch::ScalarType dtype;
    int64_t numel;
  };

  std::string what_;
  std::string out_;
  uint32_t next_memo_ = 0;
  std::unordered_map<std::string, uint32_t> string_memo_;
  std::unordered_map<std::string, uint32_t> global_memo_;
  std::unordered_map<const void*, uint32_t> container_memo_;
  std::unordered_map<const void*, uint32_t> tensor_memo_;
  std::unordered_set<const void*> in_progress_;
  std::unordered_map<const void*, StorageKey> storage_keys_;
  std::vector<StorageRecord> storages_;
};

}  // namespace

PickledValue Pickle(const PickleValue& root, const std::string& what) {
  Pickler pickler(what);
  PickledValue out;
  try {
    out.pickle = pickler.Dump(root);
  } catch (const c10::Error& e) {  // E.g. a tensor that cannot be copied to the CPU.
    throw WeightError(what + ": cannot serialize a tensor: " + FirstLine(e.msg()));
  }
  out.storages = std::move(pickler.storages());
  return out;
}

}  // namespace stwam
