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
#include <sstream>
#include <unordered_map>
#include <unordered_set>

namespace stwam {

static_assert(__BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__,
              "torch.save storages are raw little-endian bytes; a big-endian host would need byte swapping");

namespace {

// Nesting limit for pickled values. State-dict checkpoints nest three or four levels; the limit keeps
// the recursive code paths (conversion, flattening, writing, destruction) far from the stack's end.
constexpr int kMaxDepth = 100;
// Elements ToJson may produce: values may share sub-containers, so a small pickle can describe a huge
// tree.
constexpr size_t kMaxJsonNodes = 10'000'000;
constexpr size_t kMaxDims = 64;
// Unpickler stack and memo bounds; a state dict needs a few entries per tensor.
constexpr size_t kMaxStackItems = size_t{1} << 24;
constexpr size_t kMaxMemoEntries = size_t{1} << 24;
constexpr size_t kMaxGlobalNameLength = 256;
constexpr size_t kMaxStorageKeyLength = 256;

struct StorageType {
  const char* name;  // As in `GLOBAL 'torch <name>'`.
  torch::ScalarType dtype;
};

constexpr StorageType kStorageTypes[] = {
    {"FloatStorage", torch::kFloat32},
    {"DoubleStorage", torch::kFloat64},
    {"HalfStorage", torch::kFloat16},
    {"BFloat16Storage", torch::kBFloat16},
    {"LongStorage", torch::kInt64},
    {"IntStorage", torch::kInt32},
    {"ShortStorage", torch::kInt16},
    {"CharStorage", torch::kInt8},
    {"ByteStorage", torch::kUInt8},
    {"BoolStorage", torch::kBool},
    {"ComplexFloatStorage", torch::kComplexFloat},
    {"ComplexDoubleStorage", torch::kComplexDouble},
};

const StorageType* FindStorageType(const std::string& name) {
  for (const auto& t : kStorageTypes)
    if (name == t.name) return &t;
  return nullptr;
}

const StorageType* FindStorageType(torch::ScalarType dtype) {
  for (const auto& t : kStorageTypes)
    if (dtype == t.dtype) return &t;
  return nullptr;
}

// Strict UTF-8 (no surrogates, no overlong forms), as JSON and Python's decoder of pickled str need.
bool IsValidUtf8(const std::string& s) {
  const auto* p = reinterpret_cast<const unsigned char*>(s.data());
  const size_t n = s.size();
  size_t i = 0;
  while (i < n) {
    const unsigned char c = p[i];
    if (c < 0x80) {
      ++i;
      continue;
    }
    size_t len;
    unsigned char lo = 0x80, hi = 0xbf;
    if (c >= 0xc2 && c <= 0xdf) {
      len = 2;
    } else if (c >= 0xe0 && c <= 0xef) {
      len = 3;
      if (c == 0xe0) lo = 0xa0;
      if (c == 0xed) hi = 0x9f;
    } else if (c >= 0xf0 && c <= 0xf4) {
      len = 4;
      if (c == 0xf0) lo = 0x90;
      if (c == 0xf4) hi = 0x8f;
    } else {
      return false;
    }
    if (n - i < len) return false;
    if (p[i + 1] < lo || p[i + 1] > hi) return false;
    for (size_t k = 2; k < len; ++k)
      if (p[i + k] < 0x80 || p[i + k] > 0xbf) return false;
    i += len;
  }
  return true;
}

// Printable rendering of untrusted names for error messages.
std::string Printable(const std::string& s, size_t max_len = 80) {
  std::string out;
  for (size_t i = 0; i < s.size() && i < max_len; ++i) {
    const unsigned char c = static_cast<unsigned char>(s[i]);
    if (c >= 0x20 && c < 0x7f) {
      out.push_back(static_cast<char>(c));
    } else {
      char buf[8];
      std::snprintf(buf, sizeof(buf), "\\x%02x", c);
      out += buf;
    }
  }
  if (s.size() > max_len) out += "...";
  return out;
}

std::string ShapeString(const std::vector<int64_t>& v) {
  std::string out = "(";
  for (size_t i = 0; i < v.size(); ++i) out += (i ? ", " : "") + std::to_string(v[i]);
  return out + ")";
}

}  // namespace

// ---------------------------------------------------------------------------------------------------
// PickleValue

struct PickleValue::Container {
  std::vector<PickleValue> items;   // List/tuple elements, or dict keys.
  std::vector<PickleValue> values;  // Dict values, parallel to `items`.
  std::unordered_map<std::string, size_t> string_index;
  std::unordered_map<int64_t, size_t> int_index;
  bool ordered = false;
  // Unpickler bookkeeping. A container becomes `frozen` once it is nested in another one; mutating a
  // frozen container is refused, which makes cycles impossible (a cycle needs a nested container to
  // be mutated afterwards) and keeps `depth` exact without walking parents.
  bool frozen = false;
  int depth = 1;
};

// Gives the unpickler access to the containers' bookkeeping fields.
struct PickleValueAccess {
  using Container = PickleValue::Container;
  static PickleValue::Container* Get(const PickleValue& v) { return v.container_.get(); }
};

PickleValue::PickleValue() : kind_(Kind::kNone) {}
PickleValue::PickleValue(Kind kind) : kind_(kind) {}

PickleValue PickleValue::Bool(bool value) {
  PickleValue v(Kind::kBool);
  v.bool_ = value;
  return v;
}

PickleValue PickleValue::Int(int64_t value) {
  PickleValue v(Kind::kInt);
  v.int_ = value;
  return v;
}

PickleValue PickleValue::Double(double value) {
  PickleValue v(Kind::kDouble);
  v.double_ = value;
  return v;
}

PickleValue PickleValue::String(std::string value) {
  PickleValue v(Kind::kString);
  v.string_ = std::move(value);
  return v;
}

PickleValue PickleValue::List(std::vector<PickleValue> items) {
  PickleValue v(Kind::kList);
  v.container_ = std::make_shared<Container>();
  v.container_->items = std::move(items);
  return v;
}

PickleValue PickleValue::Tuple(std::vector<PickleValue> items) {
  PickleValue v(Kind::kTuple);
  v.container_ = std::make_shared<Container>();
  v.container_->items = std::move(items);
  return v;
}

PickleValue PickleValue::Dict(bool ordered) {
  PickleValue v(Kind::kDict);
  v.container_ = std::make_shared<Container>();
  v.container_->ordered = ordered;
  return v;
}

PickleValue PickleValue::Tensor(torch::Tensor tensor) {
  PickleValue v(Kind::kTensor);
  v.tensor_ = std::move(tensor);
  return v;
}

const char* PickleValue::KindName(Kind kind) {
  switch (kind) {
    case Kind::kNone:
      return "None";
    case Kind::kBool:
      return "bool";
    case Kind::kInt:
      return "int";
    case Kind::kDouble:
      return "float";
    case Kind::kString:
      return "str";
    case Kind::kList:
      return "list";
    case Kind::kTuple:
      return "tuple";
    case Kind::kDict:
      return "dict";
    case Kind::kTensor:
      return "tensor";
  }
  return "?";
}

namespace {
[[noreturn]] void WrongKind(const char* wanted, PickleValue::Kind actual) {
  throw std::invalid_argument(std::string("PickleValue: expected ") + wanted + ", got " +
                              PickleValue::KindName(actual));
}
}  // namespace

bool PickleValue::AsBool() const {
  if (kind_ != Kind::kBool) WrongKind("bool", kind_);
  return bool_;
}

int64_t PickleValue::AsInt() const {
  if (kind_ != Kind::kInt) WrongKind("int", kind_);
  return int_;
}

double PickleValue::AsDouble() const {
  if (kind_ == Kind::kInt) return static_cast<double>(int_);
  if (kind_ != Kind::kDouble) WrongKind("float", kind_);
  return double_;
}

const std::string& PickleValue::AsString() const {
  if (kind_ != Kind::kString) WrongKind("str", kind_);
  return string_;
}

const torch::Tensor& PickleValue::AsTensor() const {
  if (kind_ != Kind::kTensor) WrongKind("tensor", kind_);
  return tensor_;
}

const std::vector<PickleValue>& PickleValue::Items() const {
  if (kind_ != Kind::kList && kind_ != Kind::kTuple) WrongKind("list or tuple", kind_);
  return container_->items;
}

bool PickleValue::IsOrderedDict() const {
  if (kind_ != Kind::kDict) WrongKind("dict", kind_);
  return container_->ordered;
}

const std::vector<PickleValue>& PickleValue::Keys() const {
  if (kind_ != Kind::kDict) WrongKind("dict", kind_);
  return container_->items;
}

const std::vector<PickleValue>& PickleValue::Values() const {
  if (kind_ != Kind::kDict) WrongKind("dict", kind_);
  return container_->values;
}

const PickleValue* PickleValue::Find(const std::string& key) const {
  if (kind_ != Kind::kDict) WrongKind("dict", kind_);
  auto it = container_->string_index.find(key);
  return it == container_->string_index.end() ? nullptr : &container_->values[it->second];
}

size_t PickleValue::size() const {
  if (kind_ != Kind::kList && kind_ != Kind::kTuple && kind_ != Kind::kDict) WrongKind("list, tuple or dict", kind_);
  return container_->items.size();
}

void PickleValue::Append(PickleValue item) {
  if (kind_ != Kind::kList) WrongKind("list", kind_);
  container_->items.push_back(std::move(item));
}

void PickleValue::Set(PickleValue key, PickleValue value) {
  if (kind_ != Kind::kDict) WrongKind("dict", kind_);
  Container& c = *container_;
  size_t* slot = nullptr;
  size_t index = c.items.size();
  if (key.kind_ == Kind::kString) {
    auto [it, inserted] = c.string_index.emplace(key.string_, index);
    if (!inserted) slot = &it->second;
  } else if (key.kind_ == Kind::kInt) {
    auto [it, inserted] = c.int_index.emplace(key.int_, index);
    if (!inserted) slot = &it->second;
  } else {
    throw std::invalid_argument(std::string("PickleValue: dict keys must be str or int, got ") + KindName(key.kind_));
  }
  if (slot) {
    c.values[*slot] = std::move(value);
  } else {
    c.items.push_back(std::move(key));
    c.values.push_back(std::move(value));
  }
}

// ---------------------------------------------------------------------------------------------------
// Unpickler

namespace {

using Container = PickleValueAccess::Container;
using Kind = PickleValue::Kind;

Container* ContainerOf(const PickleValue& v) {
  switch (v.kind()) {
    case Kind::kList:
    case Kind::kTuple:
    case Kind::kDict:
      return PickleValueAccess::Get(v);
    default:
      return nullptr;
  }
}

enum class GlobalKind { kOrderedDict, kRebuildTensorV2, kRebuildParameter, kStorageType };

struct Storage {
  std::string key;
  torch::ScalarType dtype;
  int64_t numel;
  torch::Tensor flat;  // 1-D over the whole storage; owns the record's bytes.
};

// Fetches storage `data/<key>` as a 1-D tensor of `numel` elements; on failure returns an undefined
// tensor and describes the problem in *error.
using StorageLoader =
    std::function<torch::Tensor(const std::string& key, torch::ScalarType dtype, int64_t numel, std::string* error)>;

// An unpickler stack entry: a value, or one of the objects that only exist while unpickling (a
// whitelisted class or function, a storage, a tuple holding such objects).
struct Item {
  enum class Tag { kValue, kGlobal, kStorage, kRawTuple };
  Tag tag = Tag::kValue;
  PickleValue value;
  GlobalKind global = GlobalKind::kOrderedDict;
  torch::ScalarType storage_dtype = torch::kFloat32;  // For kStorageType globals.
  std::string name;                                   // Global's "module.name".
  std::shared_ptr<const Storage> storage;
  std::shared_ptr<const std::vector<Item>> raw;

  static Item Value(PickleValue v) {
    Item item;
    item.value = std::move(v);
    return item;
  }
};

std::string Describe(const Item& item) {
  switch (item.tag) {
    case Item::Tag::kValue:
      return std::string("a ") + PickleValue::KindName(item.value.kind());
    case Item::Tag::kGlobal:
      return "the global " + item.name;
    case Item::Tag::kStorage:
      return "storage '" + item.storage->key + "'";
    case Item::Tag::kRawTuple:
      return "a tuple holding storages or globals";
  }
  return "?";
}

class Unpickler {
 public:
  Unpickler(const uint8_t* data, size_t size, std::string what, StorageLoader loader)
      : data_(data), size_(size), what_(std::move(what)), loader_(std::move(loader)) {}

  PickleValue Run();

 private:
  [[noreturn]] void Fail(const std::string& why) const {
    char op[32];
    if (op_ >= 0x20 && op_ < 0x7f)
      std::snprintf(op, sizeof(op), "opcode '%c'", op_);
    else
      std::snprintf(op, sizeof(op), "opcode 0x%02x", op_);
    throw WeightError(what_ + ": data.pkl offset " + std::to_string(op_pos_) + " (" + op + "): " + why);
  }

  const uint8_t* Need(size_t n) {
    if (size_ - pos_ < n) {
      Fail("truncated pickle: needs " + std::to_string(n) + " more bytes, " + std::to_string(size_ - pos_) + " left");
    }
    const uint8_t* p = data_ + pos_;
    pos_ += n;
    return p;
  }

  uint64_t ReadLE(size_t n) {
    const uint8_t* p = Need(n);
    uint64_t v = 0;
    for (size_t i = n; i-- > 0;) v = (v << 8) | p[i];
    return v;
  }

  int64_t ReadLong(uint64_t n) {
    if (n > 8) Fail("integer of " + std::to_string(n) + " bytes does not fit in 64 bits");
    if (n == 0) return 0;
    uint64_t v = ReadLE(static_cast<size_t>(n));
    if (n < 8 && (v >> (8 * n - 1)) & 1) v |= ~uint64_t{0} << (8 * n);  // Sign-extend.
    return static_cast<int64_t>(v);
  }

  std::string ReadString(uint64_t n) {
    if (n > size_ - pos_) {
      Fail("string of " + std::to_string(n) + " bytes runs past the end of the pickle (" +
           std::to_string(size_ - pos_) + " bytes left)");
    }
    const uint8_t* p = Need(static_cast<size_t>(n));
    std::string s(reinterpret_cast<const char*>(p), static_cast<size_t>(n));
    if (!IsValidUtf8(s)) Fail("string is not valid UTF-8: '" + Printable(s) + "'");
    return s;
  }

  std::string ReadLine() {
    const size_t left = size_ - pos_;
    const size_t limit = std::min(left, kMaxGlobalNameLength + 1);
    const void* nl = std::memchr(data_ + pos_, '\n', limit);
    if (!nl)
      Fail("GLOBAL name is not terminated by a newline within " + std::to_string(kMaxGlobalNameLength) + " bytes");
    const size_t len = static_cast<const uint8_t*>(nl) - (data_ + pos_);
    std::string s(reinterpret_cast<const char*>(data_ + pos_), len);
    pos_ += len + 1;
    return s;
  }

  size_t Boundary() const { return marks_.empty() ? 0 : marks_.back(); }

  void Push(Item item) {
    if (stack_.size() >= kMaxStackItems) Fail("unpickler stack exceeds " + std::to_string(kMaxStackItems) + " entries");
    stack_.push_back(std::move(item));
  }
  void PushValue(PickleValue v) { Push(Item::Value(std::move(v))); }

  Item Pop() {
    if (stack_.size() <= Boundary()) Fail("stack underflow");
    Item item = std::move(stack_.back());
    stack_.pop_back();
    return item;
  }

  Item& Top() {
    if (stack_.size() <= Boundary()) Fail("stack underflow");
    return stack_.back();
  }

  std::vector<Item> PopMark() {
    if (marks_.empty()) Fail("no MARK on the stack");
    const size_t m = marks_.back();
    marks_.pop_back();
    std::vector<Item> items(std::make_move_iterator(stack_.begin() + static_cast<std::ptrdiff_t>(m)),
                            std::make_move_iterator(stack_.end()));
    stack_.resize(m);
    return items;
  }

  PickleValue ToValue(const Item& item, const char* where) {
    if (item.tag != Item::Tag::kValue) Fail(std::string(where) + " is " + Describe(item) + ", which is not a value");
    return item.value;
  }

  // Records that `child` becomes an element of `parent`.
  void Nest(Container* parent, const PickleValue& child) {
    Container* c = ContainerOf(child);
    if (!c) return;
    if (c == parent) Fail("a container is inserted into itself (cyclic pickle)");
    c->frozen = true;
    parent->depth = std::max(parent->depth, c->depth + 1);
    if (parent->depth > kMaxDepth) Fail("values are nested deeper than " + std::to_string(kMaxDepth) + " levels");
  }

  Container* Mutable(const Item& target, Kind kind, const char* what) {
    if (target.tag != Item::Tag::kValue || target.value.kind() != kind) {
      Fail(std::string(what) + " target is " + Describe(target) + ", not a " + PickleValue::KindName(kind));
    }
    Container* c = ContainerOf(target.value);
    if (c->frozen) {
      Fail(std::string("a ") + PickleValue::KindName(kind) +
           " is modified after being nested in another container (cyclic or non-standard pickle)");
    }
    return c;
  }

  void SetItem(Item& target, const Item& key_item, const Item& value_item) {
    Container* c = Mutable(target, Kind::kDict, "SETITEM");
    PickleValue key = ToValue(key_item, "a dict key");
    if (key.kind() != Kind::kString && key.kind() != Kind::kInt) {
      Fail(std::string("dict key is a ") + PickleValue::KindName(key.kind()) + "; only str and int keys are supported");
    }
    PickleValue value = ToValue(value_item, "a dict value");
    Nest(c, value);
    target.value.Set(std::move(key), std::move(value));
  }

  void Append(Item& target, const Item& value_item) {
    Container* c = Mutable(target, Kind::kList, "APPEND");
    PickleValue value = ToValue(value_item, "a list element");
    Nest(c, value);
    target.value.Append(std::move(value));
  }

  Item MakeTuple(std::vector<Item> items) {
    bool plain = true;
    for (const auto& item : items) plain = plain && item.tag == Item::Tag::kValue;
    if (!plain) {
      Item raw;
      raw.tag = Item::Tag::kRawTuple;
      raw.raw = std::make_shared<const std::vector<Item>>(std::move(items));
      return raw;
    }
    std::vector<PickleValue> values;
    values.reserve(items.size());
    for (auto& item : items) values.push_back(std::move(item.value));
    PickleValue tuple = PickleValue::Tuple({});
    Container* c = ContainerOf(tuple);
    for (const auto& v : values) Nest(c, v);
    c->items = std::move(values);
    return Item::Value(std::move(tuple));
  }

  // The elements of a tuple item (plain or raw); fails for anything else.
  std::vector<Item> TupleItems(const Item& item, const char* what) {
    if (item.tag == Item::Tag::kRawTuple) return *item.raw;
    if (item.tag == Item::Tag::kValue && item.value.kind() == Kind::kTuple) {
      std::vector<Item> out;
      for (const auto& v : item.value.Items()) out.push_back(Item::Value(v));
      return out;
    }
    Fail(std::string(what) + " is " + Describe(item) + ", not a tuple");
  }

  Item ResolveGlobal(const std::string& module, const std::string& name) {
    Item item;
    item.tag = Item::Tag::kGlobal;
    item.name = module + "." + name;
    if (module == "collections" && name == "OrderedDict") {
      item.global = GlobalKind::kOrderedDict;
    } else if (module == "torch._utils" && name == "_rebuild_tensor_v2") {
      item.global = GlobalKind::kRebuildTensorV2;
    } else if (module == "torch._utils" && name == "_rebuild_parameter") {
      item.global = GlobalKind::kRebuildParameter;
    } else if (const StorageType* st = module == "torch" ? FindStorageType(name) : nullptr) {
      item.global = GlobalKind::kStorageType;
      item.storage_dtype = st->dtype;
    } else {
      Fail("disallowed global '" + Printable(module + "." + name) +
           "': a checkpoint may only reference collections.OrderedDict, torch._utils._rebuild_tensor_v2, "
           "torch._utils._rebuild_parameter and torch.*Storage types");
    }
    return item;
  }

  int64_t IntArg(const Item& item, const char* what) {
    if (item.tag != Item::Tag::kValue || item.value.kind() != Kind::kInt)
      Fail(std::string(what) + " is " + Describe(item) + ", not an int");
    return item.value.AsInt();
  }

  std::vector<int64_t> IntTupleArg(const Item& item, const char* what) {
    if (item.tag != Item::Tag::kValue || item.value.kind() != Kind::kTuple) {
      Fail(std::string(what) + " is " + Describe(item) + ", not a tuple of ints");
    }
    std::vector<int64_t> out;
    for (const auto& v : item.value.Items()) {
      if (v.kind() != Kind::kInt)
        Fail(std::string(what) + " holds a " + PickleValue::KindName(v.kind()) + ", not an int");
      out.push_back(v.AsInt());
    }
    return out;
  }

  Item PersistentLoad(const Item& pid) {
    if (pid.tag != Item::Tag::kRawTuple || pid.raw->size() != 5) {
      Fail("persistent id is " + Describe(pid) + "; expected ('storage', <storage type>, key, location, numel)");
    }
    const auto& f = *pid.raw;
    if (f[0].tag != Item::Tag::kValue || f[0].value.kind() != Kind::kString || f[0].value.AsString() != "storage")
      Fail("persistent id does not start with 'storage'");
    if (f[1].tag != Item::Tag::kGlobal || f[1].global != GlobalKind::kStorageType)
      Fail("persistent id's storage type is " + Describe(f[1]) + ", not a torch.*Storage type");
    if (f[2].tag != Item::Tag::kValue || f[2].value.kind() != Kind::kString) Fail("storage key is not a str");
    if (f[3].tag != Item::Tag::kValue || f[3].value.kind() != Kind::kString) Fail("storage location is not a str");
    const std::string& key = f[2].value.AsString();
    const int64_t numel = IntArg(f[4], "storage numel");
    const torch::ScalarType dtype = f[1].storage_dtype;
    if (key.empty() || key.size() > kMaxStorageKeyLength)
      Fail("storage key '" + Printable(key) + "' is empty or too long");
    const int64_t itemsize = static_cast<int64_t>(c10::elementSize(dtype));
    if (numel < 0 || numel > (int64_t{1} << 60) / itemsize)
      Fail("storage numel " + std::to_string(numel) + " is out of range");

    Item item;
    item.tag = Item::Tag::kStorage;
    auto it = storages_.find(key);
    if (it != storages_.end()) {
      if (it->second->dtype != dtype || it->second->numel != numel) {
        Fail("storage '" + Printable(key) + "' is referenced with different types or sizes");
      }
      item.storage = it->second;
      return item;
    }
    std::string error;
    torch::Tensor flat = loader_(key, dtype, numel, &error);
    if (!flat.defined()) Fail(error);
    auto storage = std::make_shared<Storage>(Storage{key, dtype, numel, std::move(flat)});
    storages_.emplace(key, storage);
    item.storage = std::move(storage);
    return item;
  }

  PickleValue RebuildTensor(const std::vector<Item>& args) {
    if (args.size() != 6 && args.size() != 7) {
      Fail("_rebuild_tensor_v2 takes 6 or 7 arguments, got " + std::to_string(args.size()));
    }
    if (args[0].tag != Item::Tag::kStorage) Fail("_rebuild_tensor_v2's storage argument is " + Describe(args[0]));
    const Storage& storage = *args[0].storage;
    const int64_t offset = IntArg(args[1], "tensor storage offset");
    const std::vector<int64_t> sizes = IntTupleArg(args[2], "tensor size");
    const std::vector<int64_t> strides = IntTupleArg(args[3], "tensor stride");
    if (args[4].tag != Item::Tag::kValue || args[4].value.kind() != Kind::kBool) Fail("requires_grad is not a bool");
    if (args[5].tag != Item::Tag::kValue || args[5].value.kind() != Kind::kDict) Fail("backward_hooks is not a dict");
    // args[6] (metadata, newer torch) carries no information for inference and is ignored.
    if (sizes.size() != strides.size()) {
      Fail("tensor size " + ShapeString(sizes) + " and stride " + ShapeString(strides) + " differ in length");
    }
    if (sizes.size() > kMaxDims) Fail("tensor has " + std::to_string(sizes.size()) + " dimensions");
    const std::string view = "tensor view (offset " + std::to_string(offset) + ", size " + ShapeString(sizes) +
                             ", stride " + ShapeString(strides) + ") of storage '" + Printable(storage.key) + "' (" +
                             std::to_string(storage.numel) + " elements)";
    if (offset < 0) Fail(view + ": negative offset");
    int64_t numel = 1;
    int64_t last = offset;  // Index of the view's last element.
    for (size_t d = 0; d < sizes.size(); ++d) {
      if (sizes[d] < 0 || strides[d] < 0) Fail(view + ": negative size or stride");
      if (__builtin_mul_overflow(numel, sizes[d], &numel)) Fail(view + ": element count overflows");
    }
    torch::Tensor tensor;
    if (numel == 0) {
      tensor = torch::empty_strided(sizes, strides, torch::TensorOptions().dtype(storage.dtype));
    } else {
      for (size_t d = 0; d < sizes.size(); ++d) {
        int64_t span;
        if (__builtin_mul_overflow(sizes[d] - 1, strides[d], &span) || __builtin_add_overflow(last, span, &last))
          Fail(view + ": extent overflows");
      }
      if (last >= storage.numel) Fail(view + " reaches element " + std::to_string(last) + ", outside the storage");
      try {
        tensor = storage.flat.as_strided(sizes, strides, offset);
      } catch (const c10::Error& e) {
        Fail(view + ": " + e.msg());
      }
    }
    return PickleValue::Tensor(std::move(tensor));
  }

  Item Reduce(const Item& callable, const Item& args_item) {
    if (callable.tag != Item::Tag::kGlobal)
      Fail("REDUCE callable is " + Describe(callable) + ", not a whitelisted global");
    std::vector<Item> args = TupleItems(args_item, "REDUCE arguments");
    switch (callable.global) {
      case GlobalKind::kOrderedDict:
        if (!args.empty()) Fail("collections.OrderedDict called with arguments (only OrderedDict() is supported)");
        return Item::Value(PickleValue::Dict(true));
      case GlobalKind::kRebuildTensorV2:
        return Item::Value(RebuildTensor(args));
      case GlobalKind::kRebuildParameter:
        if (args.size() != 3) Fail("_rebuild_parameter takes 3 arguments, got " + std::to_string(args.size()));
        if (args[0].tag != Item::Tag::kValue || !args[0].value.is_tensor())
          Fail("_rebuild_parameter's data is " + Describe(args[0]) + ", not a tensor");
        return Item::Value(args[0].value);
      case GlobalKind::kStorageType:
        break;
    }
    Fail("calling " + callable.name + " is not supported");
  }

  const uint8_t* data_;
  size_t size_;
  std::string what_;
  StorageLoader loader_;
  size_t pos_ = 0;
  size_t op_pos_ = 0;
  uint8_t op_ = 0;
  std::vector<Item> stack_;
  std::vector<size_t> marks_;
  std::unordered_map<uint32_t, Item> memo_;
  std::unordered_map<std::string, std::shared_ptr<const Storage>> storages_;
};

PickleValue Unpickler::Run() {
  for (;;) {
    op_pos_ = pos_;
    if (pos_ >= size_) Fail("pickle ends without STOP (truncated data.pkl?)");
    op_ = data_[pos_++];
    switch (op_) {
      case 0x80: {  // PROTO
        const uint64_t proto = ReadLE(1);
        if (proto > 5) Fail("unsupported pickle protocol " + std::to_string(proto));
        break;
      }
      case 0x95: {  // FRAME: framing only groups opcodes, the length is informational.
        const uint64_t n = ReadLE(8);
        if (n > size_ - pos_) Fail("frame of " + std::to_string(n) + " bytes runs past the end of the pickle");
        break;
      }
      case '}':  // EMPTY_DICT
        PushValue(PickleValue::Dict(false));
        break;
      case ']':  // EMPTY_LIST
        PushValue(PickleValue::List());
        break;
      case ')':  // EMPTY_TUPLE
        PushValue(PickleValue::Tuple());
        break;
      case '(':  // MARK
        if (marks_.size() >= kMaxStackItems) Fail("too many MARKs");
        marks_.push_back(stack_.size());
        break;
      case 'N':
        PushValue(PickleValue());
        break;
      case 0x88:  // NEWTRUE
        PushValue(PickleValue::Bool(true));
        break;
      case 0x89:  // NEWFALSE
        PushValue(PickleValue::Bool(false));
        break;
      case 'K':  // BININT1
        PushValue(PickleValue::Int(static_cast<int64_t>(ReadLE(1))));
        break;
      case 'M':  // BININT2
        PushValue(PickleValue::Int(static_cast<int64_t>(ReadLE(2))));
        break;
      case 'J':  // BININT
        PushValue(PickleValue::Int(static_cast<int32_t>(static_cast<uint32_t>(ReadLE(4)))));
        break;
      case 0x8a: {  // LONG1
        const uint64_t n = ReadLE(1);
        PushValue(PickleValue::Int(ReadLong(n)));
        break;
      }
      case 0x8b: {  // LONG4
        const uint64_t n = ReadLE(4);
        PushValue(PickleValue::Int(ReadLong(n)));
        break;
      }
      case 'G': {  // BINFLOAT, big-endian IEEE double.
        const uint8_t* p = Need(8);
        uint64_t bits = 0;
        for (int i = 0; i < 8; ++i) bits = (bits << 8) | p[i];
        double d;
        std::memcpy(&d, &bits, sizeof(d));
        PushValue(PickleValue::Double(d));
        break;
      }
      case 'X':  // BINUNICODE
        PushValue(PickleValue::String(ReadString(ReadLE(4))));
        break;
      case 0x8c:  // SHORT_BINUNICODE
        PushValue(PickleValue::String(ReadString(ReadLE(1))));
        break;
      case 0x8d:  // BINUNICODE8
        PushValue(PickleValue::String(ReadString(ReadLE(8))));
        break;
      case 'T': {  // BINSTRING (Python 2 str; torch.load decodes it as UTF-8)
        const int32_t n = static_cast<int32_t>(static_cast<uint32_t>(ReadLE(4)));
        if (n < 0) Fail("negative BINSTRING length");
        PushValue(PickleValue::String(ReadString(static_cast<uint64_t>(n))));
        break;
      }
      case 'U':  // SHORT_BINSTRING
        PushValue(PickleValue::String(ReadString(ReadLE(1))));
        break;
      case 'q':     // BINPUT
      case 'r':     // LONG_BINPUT
      case 0x94: {  // MEMOIZE
        const uint64_t index = op_ == 'q' ? ReadLE(1) : op_ == 'r' ? ReadLE(4) : memo_.size();
        if (memo_.size() >= kMaxMemoEntries) Fail("memo exceeds " + std::to_string(kMaxMemoEntries) + " entries");
        memo_[static_cast<uint32_t>(index)] = Top();
        break;
      }
      case 'h':    // BINGET
      case 'j': {  // LONG_BINGET
        const uint64_t index = op_ == 'h' ? ReadLE(1) : ReadLE(4);
        auto it = memo_.find(static_cast<uint32_t>(index));
        if (it == memo_.end()) Fail("memo entry " + std::to_string(index) + " is not defined");
        Push(it->second);
        break;
      }
      case 'c': {  // GLOBAL
        std::string module = ReadLine();
        std::string name = ReadLine();
        Push(ResolveGlobal(module, name));
        break;
      }
      case 0x93: {  // STACK_GLOBAL
        Item name = Pop();
        Item module = Pop();
        if (name.tag != Item::Tag::kValue || name.value.kind() != Kind::kString || module.tag != Item::Tag::kValue ||
            module.value.kind() != Kind::kString) {
          Fail("STACK_GLOBAL needs two str");
        }
        Push(ResolveGlobal(module.value.AsString(), name.value.AsString()));
        break;
      }
      case 't':  // TUPLE
        Push(MakeTuple(PopMark()));
        break;
      case 0x85:    // TUPLE1
      case 0x86:    // TUPLE2
      case 0x87: {  // TUPLE3
        const size_t n = op_ - 0x84;
        if (stack_.size() < Boundary() + n) Fail("stack underflow");
        std::vector<Item> items(std::make_move_iterator(stack_.end() - static_cast<std::ptrdiff_t>(n)),
                                std::make_move_iterator(stack_.end()));
        stack_.resize(stack_.size() - n);
        Push(MakeTuple(std::move(items)));
        break;
      }
      case 'l': {  // LIST
        std::vector<Item> items = PopMark();
        Item list = Item::Value(PickleValue::List());
        for (const auto& item : items) Append(list, item);
        Push(std::move(list));
        break;
      }
      case 'd': {  // DICT
        std::vector<Item> items = PopMark();
        if (items.size() % 2) Fail("DICT needs key/value pairs, got an odd number of items");
        Item dict = Item::Value(PickleValue::Dict(false));
        for (size_t i = 0; i < items.size(); i += 2) SetItem(dict, items[i], items[i + 1]);
        Push(std::move(dict));
        break;
      }
      case 's': {  // SETITEM
        Item value = Pop();
        Item key = Pop();
        SetItem(Top(), key, value);
        break;
      }
      case 'u': {  // SETITEMS
        std::vector<Item> items = PopMark();
        if (items.size() % 2) Fail("SETITEMS needs key/value pairs, got an odd number of items");
        Item& target = Top();
        for (size_t i = 0; i < items.size(); i += 2) SetItem(target, items[i], items[i + 1]);
        break;
      }
      case 'a': {  // APPEND
        Item value = Pop();
        Append(Top(), value);
        break;
      }
      case 'e': {  // APPENDS
        std::vector<Item> items = PopMark();
        Item& target = Top();
        for (const auto& item : items) Append(target, item);
        break;
      }
      case 'R': {  // REDUCE
        Item args = Pop();
        Item callable = Pop();
        Push(Reduce(callable, args));
        break;
      }
      case 0x81: {  // NEWOBJ: cls.__new__(cls, *args)
        Item args = Pop();
        Item cls = Pop();
        if (cls.tag != Item::Tag::kGlobal || cls.global != GlobalKind::kOrderedDict)
          Fail("NEWOBJ of " + Describe(cls) + " is not supported");
        if (!TupleItems(args, "NEWOBJ arguments").empty()) Fail("OrderedDict.__new__ with arguments is not supported");
        PushValue(PickleValue::Dict(true));
        break;
      }
      case 'b': {  // BUILD: sets an object's state. A state dict's OrderedDict carries `_metadata`
                   // (module versions), which inference does not need.
        Item state = Pop();
        Item& target = Top();
        if (target.tag != Item::Tag::kValue || target.value.kind() != Kind::kDict || !target.value.IsOrderedDict())
          Fail("BUILD on " + Describe(target) + " is not supported (only an OrderedDict's attributes)");
        if (state.tag != Item::Tag::kValue ||
            (state.value.kind() != Kind::kDict && state.value.kind() != Kind::kTuple && !state.value.is_none()))
          Fail("BUILD state is " + Describe(state));
        break;
      }
      case 'Q': {  // BINPERSID
        Item pid = Pop();
        Push(PersistentLoad(pid));
        break;
      }
      case '0':  // POP
        if (stack_.size() > Boundary())
          stack_.pop_back();
        else
          PopMark();
        break;
      case '1':  // POP_MARK
        PopMark();
        break;
      case '2':  // DUP
        Push(Top());
        break;
      case '.': {  // STOP
        Item result = Pop();
        return ToValue(result, "the pickled object");
      }
      default:
        Fail("unsupported pickle opcode (not part of the state-dict subset)");
    }
  }
}

// Reads from bytes held in memory.
class StringReadAdapter : public caffe2::serialize::ReadAdapterInterface {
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

std::string FirstLine(const std::string& s) {
  const size_t nl = s.find('\n');
  return nl == std::string::npos ? s : s.substr(0, nl);
}

// PyTorchStreamReader::getRecord (its constructor too, for the `version` record) allocates the size the zip
// central directory CLAIMS for a record before inflating it, and miniz 2.1 (bundled with LibTorch) checks
// that claim only for stored records with 32-bit sizes: a 4 KB archive claiming a 3.75 GB deflated data.pkl
// made the reader allocate 3.75 GB (found by tests/fuzz/checkpoint_fuzz). So every central directory entry
// is checked before the reader opens the archive, found and decoded the way miniz does it (the last
// end-of-central-directory signature with a whole record after it, the zip64 records when present, zip64
// extra fields for saturated sizes): no record may claim more bytes than it stores (stored) or than its
// compressed bytes can inflate to (deflate expands at most 1032:1). Archives or entries that miniz refuses
// anyway are left to it. Throws WeightError naming the record.
void CheckClaimedRecordSizes(const caffe2::serialize::ReadAdapterInterface& in, const std::string& what) {
  constexpr uint64_t kEocdSize = 22, kLocatorSize = 20, kZip64EocdSize = 56, kHeaderSize = 46;
  constexpr uint64_t kMaxInflateRatio = 1032, kInflateSlack = 1024, kSaturated = 0xFFFFFFFF;
  const uint64_t size = in.size();
  auto read = [&](uint64_t pos, uint64_t n, std::string* out) {
    if (pos > size || n > size - pos) return false;
    out->assign(static_cast<size_t>(n), '\0');
    return n == 0 || in.read(pos, out->data(), static_cast<size_t>(n), "zip central directory") == n;
  };
  auto le = [](const std::string& b, size_t at, int n) {
    uint64_t v = 0;
    for (int i = n; i-- > 0;) v = (v << 8) | static_cast<uint8_t>(b[at + static_cast<size_t>(i)]);
    return v;
  };
  if (size < kEocdSize) return;
  std::string tail;  // miniz looks back at most 64 KiB + 22 bytes (plus part of a 4 KiB read).
  const uint64_t tail_start = size - std::min<uint64_t>(size, 0xFFFF + kEocdSize + 4096);
  if (!read(tail_start, size - tail_start, &tail)) return;
  size_t eocd = tail.size() - kEocdSize + 1;
  do {
    if (eocd-- == 0) return;
  } while (le(tail, eocd, 4) != 0x06054b50);
  uint64_t entries = le(tail, eocd + 10, 2), dir_size = le(tail, eocd + 12, 4), dir_ofs = le(tail, eocd + 16, 4);
  std::string rec;
  if (tail_start + eocd >= kLocatorSize + kZip64EocdSize &&
      read(tail_start + eocd - kLocatorSize, kLocatorSize, &rec) && le(rec, 0, 4) == 0x07064b50) {
    const uint64_t ofs = le(rec, 8, 8);
    if (ofs > size - kZip64EocdSize) return;
    if (read(ofs, kZip64EocdSize, &rec) && le(rec, 0, 4) == 0x06064b50) {
      entries = le(rec, 32, 8);
      dir_size = le(rec, 40, 8);
      dir_ofs = le(rec, 48, 8);
      if (entries > UINT32_MAX || dir_size > UINT32_MAX) return;
    }
  }
  std::string dir;
  if (entries == 0 || dir_size > size || dir_ofs > size - dir_size || !read(dir_ofs, dir_size, &dir)) return;
  size_t p = 0;
  for (uint64_t i = 0; i < entries; ++i) {
    if (dir.size() - p < kHeaderSize || le(dir, p, 4) != 0x02014b50) return;
    const size_t name_len = le(dir, p + 28, 2), extra_len = le(dir, p + 30, 2);
    const size_t entry_len = kHeaderSize + name_len + extra_len + le(dir, p + 32, 2);
    if (dir.size() - p < entry_len) return;
    const uint64_t method = le(dir, p + 10, 2);
    uint64_t comp = le(dir, p + 20, 4), uncomp = le(dir, p + 24, 4);
    bool stat_ok = true;  // miniz's mz_zip_reader_file_stat succeeds (else getRecord fails before allocating).
    if (std::max({comp, uncomp, le(dir, p + 42, 4)}) == kSaturated) {
      size_t x = p + kHeaderSize + name_len, left = extra_len;
      while (left > 0) {
        const size_t field_len = left < 4 ? 0 : le(dir, x + 2, 2);
        if (left < 4 || field_len + 4 > left) {
          stat_ok = false;
          break;
        }
        if (le(dir, x, 2) == 0x0001) {  // Zip64 extended information: the saturated sizes, in this order.
          size_t f = x + 4, f_left = field_len;
          for (uint64_t* v : {&uncomp, &comp}) {
            if (*v != kSaturated) continue;
            if (f_left < 8) {
              stat_ok = false;
              break;
            }
            *v = le(dir, f, 8);
            f += 8;
            f_left -= 8;
          }
          break;
        }
        x += 4 + field_len;
        left -= 4 + field_len;
      }
    }
    uint64_t cap = comp;
    if (method != 0 &&
        (__builtin_mul_overflow(comp, kMaxInflateRatio, &cap) || __builtin_add_overflow(cap, kInflateSlack, &cap))) {
      cap = UINT64_MAX;
    }
    if (stat_ok && (comp > size || uncomp > cap)) {
      throw WeightError(what + ": zip record '" + Printable(dir.substr(p + kHeaderSize, name_len)) + "' claims " +
                        std::to_string(uncomp) + " bytes from " + std::to_string(comp) +
                        (method == 0 ? " stored" : " compressed") + " bytes in a " + std::to_string(size) +
                        "-byte archive (corrupt archive or zip bomb)");
    }
    p += entry_len;
  }
}

CheckpointPayload LoadArchive(const std::function<std::shared_ptr<caffe2::serialize::ReadAdapterInterface>()>& open,
                              const std::string& what) {
  std::unique_ptr<caffe2::serialize::PyTorchStreamReader> reader;
  try {
    std::shared_ptr<caffe2::serialize::ReadAdapterInterface> in = open();
    CheckClaimedRecordSizes(*in, what);
    reader = std::make_unique<caffe2::serialize::PyTorchStreamReader>(in);
  } catch (const WeightError&) {
    throw;
  } catch (const c10::Error& e) {
    throw WeightError(what + ": not a readable torch.save zip archive: " + FirstLine(e.msg()));
  } catch (const std::exception& e) {  // e.g. std::stoull on a corrupt `version` record.
    throw WeightError(what + ": not a readable torch.save zip archive: " + e.what());
  }

  at::DataPtr pickle;
  size_t pickle_size = 0;
  try {
    if (!reader->hasRecord("data.pkl")) {
      std::string found;
      for (const auto& name : reader->getAllRecords())
        if (name.size() >= 8 && name.compare(name.size() - 8, 8, "data.pkl") == 0) found = name;
      throw WeightError(
          what + ": archive has no data.pkl record" +
          (found.empty() ? std::string() : " next to its version record (found '" + Printable(found) + "')") +
          "; not a torch.save checkpoint");
    }
    std::tie(pickle, pickle_size) = reader->getRecord("data.pkl");
  } catch (const c10::Error& e) {
    throw WeightError(what + ": cannot read data.pkl: " + FirstLine(e.msg()));
  }

  StorageLoader loader = [&](const std::string& key, torch::ScalarType dtype, int64_t numel,
                             std::string* error) -> torch::Tensor {
    const std::string record = "data/" + key;
    try {
      if (!reader->hasRecord(record)) {
        *error = "missing storage record " + Printable(record);
        return {};
      }
      auto [ptr, size] = reader->getRecord(record);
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

  CheckpointPayload payload;
  payload.source = what;
  try {
    Unpickler unpickler(static_cast<const uint8_t*>(pickle.get()), pickle_size, what, loader);
    payload.root = unpickler.Run();
  } catch (const c10::Error& e) {
    throw WeightError(what + ": " + FirstLine(e.msg()));
  }
  return payload;
}

// ---------------------------------------------------------------------------------------------------
// Conversions

void FlattenInto(const PickleValue& dict, const std::string& prefix, const std::string& source, int depth,
                 TensorMap& out) {
  if (depth > kMaxDepth) throw WeightError(source + ": state dict '" + prefix + "' is nested too deeply");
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
  if (depth > kMaxDepth)
    throw std::invalid_argument("value nested deeper than " + std::to_string(kMaxDepth) + " levels");
  for (const auto& x : c->items)
    if (ContainsTensor(x, seen, depth + 1)) return true;
  for (const auto& x : c->values)
    if (ContainsTensor(x, seen, depth + 1)) return true;
  return false;
}

std::string KeyString(const PickleValue& key) {
  return key.kind() == Kind::kString ? key.AsString() : std::to_string(key.AsInt());
}

nlohmann::ordered_json ToJsonImpl(const PickleValue& v, int depth, size_t& budget) {
  if (depth > kMaxDepth)
    throw std::invalid_argument("value nested deeper than " + std::to_string(kMaxDepth) + " levels");
  if (budget-- == 0)
    throw std::invalid_argument("value expands to more than " + std::to_string(kMaxJsonNodes) + " JSON nodes");
  switch (v.kind()) {
    case Kind::kNone:
      return nullptr;
    case Kind::kBool:
      return v.AsBool();
    case Kind::kInt:
      return v.AsInt();
    case Kind::kDouble:
      return v.AsDouble();
    case Kind::kString:
      return v.AsString();
    case Kind::kList:
    case Kind::kTuple: {
      nlohmann::ordered_json out = nlohmann::ordered_json::array();
      for (const auto& x : v.Items()) out.push_back(ToJsonImpl(x, depth + 1, budget));
      return out;
    }
    case Kind::kDict: {
      nlohmann::ordered_json out = nlohmann::ordered_json::object();
      const auto& keys = v.Keys();
      const auto& values = v.Values();
      for (size_t i = 0; i < keys.size(); ++i) out[KeyString(keys[i])] = ToJsonImpl(values[i], depth + 1, budget);
      return out;
    }
    case Kind::kTensor:
      throw std::invalid_argument("a tensor has no JSON form");
  }
  return nullptr;
}

PickleValue FromJsonImpl(const nlohmann::ordered_json& j, int depth) {
  if (depth > kMaxDepth)
    throw std::invalid_argument("JSON nested deeper than " + std::to_string(kMaxDepth) + " levels");
  switch (j.type()) {
    case nlohmann::json::value_t::null:
      return PickleValue();
    case nlohmann::json::value_t::boolean:
      return PickleValue::Bool(j.get<bool>());
    case nlohmann::json::value_t::number_integer:
      return PickleValue::Int(j.get<int64_t>());
    case nlohmann::json::value_t::number_unsigned: {
      const uint64_t u = j.get<uint64_t>();
      if (u > static_cast<uint64_t>(INT64_MAX))
        throw std::invalid_argument("JSON integer " + std::to_string(u) + " exceeds int64");
      return PickleValue::Int(static_cast<int64_t>(u));
    }
    case nlohmann::json::value_t::number_float:
      return PickleValue::Double(j.get<double>());
    case nlohmann::json::value_t::string:
      return PickleValue::String(j.get<std::string>());
    case nlohmann::json::value_t::array: {
      PickleValue list = PickleValue::List();
      for (const auto& x : j) list.Append(FromJsonImpl(x, depth + 1));
      return list;
    }
    case nlohmann::json::value_t::object: {
      PickleValue dict = PickleValue::Dict(false);
      for (auto it = j.begin(); it != j.end(); ++it) dict.Set(it.key(), FromJsonImpl(it.value(), depth + 1));
      return dict;
    }
    default:
      throw std::invalid_argument("JSON value of this type (binary/discarded) has no pickle form");
  }
}

// ---------------------------------------------------------------------------------------------------
// Pickler: the opcodes Python's pickle (protocol 2) emits for the same objects, so the file looks like
// one torch.save wrote (memo entries for every str, tuple, dict and tensor; batches of 1000 items).

constexpr size_t kBatchSize = 1000;

struct StorageRecord {
  std::string key;
  torch::Tensor flat;  // CPU, contiguous, 1-D: the bytes of data/<key>.
};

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
    if (depth > kMaxDepth) Fail("value nested deeper than " + std::to_string(kMaxDepth) + " levels");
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
        break;
    }
    const Container* c = ContainerOf(v);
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

// Writes the archive through `sink`, which must accept every byte (errors are the caller's to track:
// PyTorchStreamWriter cannot recover from a failing sink without terminating in its destructor).
void WriteArchive(const PickleValue& root, const std::string& what,
                  const std::function<size_t(const void*, size_t)>& sink) {
  Pickler pickler(what);
  std::string pickle;
  try {
    pickle = pickler.Dump(root);
  } catch (const c10::Error& e) {  // E.g. a tensor that cannot be copied to the CPU.
    throw WeightError(what + ": cannot serialize a tensor: " + FirstLine(e.msg()));
  }
  caffe2::serialize::PyTorchStreamWriter writer(sink);
  try {
    writer.writeRecord("data.pkl", pickle.data(), pickle.size());
    for (const auto& record : pickler.storages())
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

nlohmann::ordered_json ToJson(const PickleValue& value) {
  size_t budget = kMaxJsonNodes;
  return ToJsonImpl(value, 0, budget);
}

PickleValue FromJson(const nlohmann::ordered_json& json) { return FromJsonImpl(json, 0); }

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
