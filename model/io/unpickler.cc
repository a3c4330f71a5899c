#include "model/io/unpickler.h"

#include <c10/util/Exception.h>

#include <algorithm>
#include <cstdio>
#include <cstring>
#include <iterator>
#include <memory>
#include <unordered_map>
#include <utility>
#include <vector>

#include "model/io/checkpoint_internal.h"
#include "model/io/pickle_value_internal.h"
#include "model/io/tensor_map.h"

namespace stwam {
namespace {

using Container = PickleValueAccess::Container;
using Kind = PickleValue::Kind;

constexpr size_t kMaxDims = 64;
// Unpickler stack and memo bounds; a state dict needs a few entries per tensor.
constexpr size_t kMaxStackItems = size_t{1} << 24;
constexpr size_t kMaxMemoEntries = size_t{1} << 24;
constexpr size_t kMaxGlobalNameLength = 256;
constexpr size_t kMaxStorageKeyLength = 256;

std::string ShapeString(const std::vector<int64_t>& v) {
  std::string out = "(";
  for (size_t i = 0; i < v.size(); ++i) out += (i ? ", " : "") + std::to_string(v[i]);
  return out + ")";
}

enum class GlobalKind { kOrderedDict, kRebuildTensorV2, kRebuildParameter, kStorageType };

struct Storage {
  std::string key;
  torch::ScalarType dtype;
  int64_t numel;
  torch::Tensor flat;  // 1-D over the whole storage; owns the record's bytes.
};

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
  Unpickler(const uint8_t* data, size_t size, const std::string& what, const StorageLoader& loader)
      : data_(data), size_(size), what_(what), loader_(loader) {}

  PickleValue Run();

 private:
  // One function per opcode family; each handles op_ and returns true, or returns false for an opcode
  // outside its family.
  bool FramingOp();
  bool ScalarOp();
  bool StringOp();
  bool MemoOp();
  bool StackOp();
  bool TupleOp();
  bool ListOrDictOp();
  bool ObjectOp();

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
    if (parent->depth > kMaxPickleDepth)
      Fail("values are nested deeper than " + std::to_string(kMaxPickleDepth) + " levels");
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
  const std::string& what_;
  const StorageLoader& loader_;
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
    if (op_ == '.') {  // STOP
      Item result = Pop();
      return ToValue(result, "the pickled object");
    }
    if (!FramingOp() && !ScalarOp() && !StringOp() && !MemoOp() && !StackOp() && !TupleOp() && !ListOrDictOp() &&
        !ObjectOp()) {
      Fail("unsupported pickle opcode (not part of the state-dict subset)");
    }
  }
}

bool Unpickler::FramingOp() {
  switch (op_) {
    case 0x80: {  // PROTO
      const uint64_t proto = ReadLE(1);
      if (proto > 5) Fail("unsupported pickle protocol " + std::to_string(proto));
      return true;
    }
    case 0x95: {  // FRAME: framing only groups opcodes, the length is informational.
      const uint64_t n = ReadLE(8);
      if (n > size_ - pos_) Fail("frame of " + std::to_string(n) + " bytes runs past the end of the pickle");
      return true;
    }
    default:
      return false;
  }
}

bool Unpickler::ScalarOp() {
  switch (op_) {
    case 'N':
      PushValue(PickleValue());
      return true;
    case 0x88:  // NEWTRUE
      PushValue(PickleValue::Bool(true));
      return true;
    case 0x89:  // NEWFALSE
      PushValue(PickleValue::Bool(false));
      return true;
    case 'K':  // BININT1
      PushValue(PickleValue::Int(static_cast<int64_t>(ReadLE(1))));
      return true;
    case 'M':  // BININT2
      PushValue(PickleValue::Int(static_cast<int64_t>(ReadLE(2))));
      return true;
    case 'J':  // BININT
      PushValue(PickleValue::Int(static_cast<int32_t>(static_cast<uint32_t>(ReadLE(4)))));
      return true;
    case 0x8a: {  // LONG1
      const uint64_t n = ReadLE(1);
      PushValue(PickleValue::Int(ReadLong(n)));
      return true;
    }
    case 0x8b: {  // LONG4
      const uint64_t n = ReadLE(4);
      PushValue(PickleValue::Int(ReadLong(n)));
      return true;
    }
    case 'G': {  // BINFLOAT, big-endian IEEE double.
      const uint8_t* p = Need(8);
      uint64_t bits = 0;
      for (int i = 0; i < 8; ++i) bits = (bits << 8) | p[i];
      double d;
      std::memcpy(&d, &bits, sizeof(d));
      PushValue(PickleValue::Double(d));
      return true;
    }
    default:
      return false;
  }
}

bool Unpickler::StringOp() {
  switch (op_) {
    case 'X':  // BINUNICODE
      PushValue(PickleValue::String(ReadString(ReadLE(4))));
      return true;
    case 0x8c:  // SHORT_BINUNICODE
      PushValue(PickleValue::String(ReadString(ReadLE(1))));
      return true;
    case 0x8d:  // BINUNICODE8
      PushValue(PickleValue::String(ReadString(ReadLE(8))));
      return true;
    case 'T': {  // BINSTRING (Python 2 str; torch.load decodes it as UTF-8)
      const int32_t n = static_cast<int32_t>(static_cast<uint32_t>(ReadLE(4)));
      if (n < 0) Fail("negative BINSTRING length");
      PushValue(PickleValue::String(ReadString(static_cast<uint64_t>(n))));
      return true;
    }
    case 'U':  // SHORT_BINSTRING
      PushValue(PickleValue::String(ReadString(ReadLE(1))));
      return true;
    default:
      return false;
  }
}

bool Unpickler::MemoOp() {
  switch (op_) {
    case 'q':     // BINPUT
    case 'r':     // LONG_BINPUT
    case 0x94: {  // MEMOIZE
      const uint64_t index = op_ == 'q' ? ReadLE(1) : op_ == 'r' ? ReadLE(4) : memo_.size();
      if (memo_.size() >= kMaxMemoEntries) Fail("memo exceeds " + std::to_string(kMaxMemoEntries) + " entries");
      memo_[static_cast<uint32_t>(index)] = Top();
      return true;
    }
    case 'h':    // BINGET
    case 'j': {  // LONG_BINGET
      const uint64_t index = op_ == 'h' ? ReadLE(1) : ReadLE(4);
      auto it = memo_.find(static_cast<uint32_t>(index));
      if (it == memo_.end()) Fail("memo entry " + std::to_string(index) + " is not defined");
      Push(it->second);
      return true;
    }
    default:
      return false;
  }
}

bool Unpickler::StackOp() {
  switch (op_) {
    case '(':  // MARK
      if (marks_.size() >= kMaxStackItems) Fail("too many MARKs");
      marks_.push_back(stack_.size());
      return true;
    case '0':  // POP
      if (stack_.size() > Boundary())
        stack_.pop_back();
      else
        PopMark();
      return true;
    case '1':  // POP_MARK
      PopMark();
      return true;
    case '2':  // DUP
      Push(Top());
      return true;
    default:
      return false;
  }
}

bool Unpickler::TupleOp() {
  switch (op_) {
    case ')':  // EMPTY_TUPLE
      PushValue(PickleValue::Tuple());
      return true;
    case 't':  // TUPLE
      Push(MakeTuple(PopMark()));
      return true;
    case 0x85:    // TUPLE1
    case 0x86:    // TUPLE2
    case 0x87: {  // TUPLE3
      const size_t n = op_ - 0x84;
      if (stack_.size() < Boundary() + n) Fail("stack underflow");
      std::vector<Item> items(std::make_move_iterator(stack_.end() - static_cast<std::ptrdiff_t>(n)),
                              std::make_move_iterator(stack_.end()));
      stack_.resize(stack_.size() - n);
      Push(MakeTuple(std::move(items)));
      return true;
    }
    default:
      return false;
  }
}

bool Unpickler::ListOrDictOp() {
  switch (op_) {
    case '}':  // EMPTY_DICT
      PushValue(PickleValue::Dict(false));
      return true;
    case ']':  // EMPTY_LIST
      PushValue(PickleValue::List());
      return true;
    case 'l': {  // LIST
      std::vector<Item> items = PopMark();
      Item list = Item::Value(PickleValue::List());
      for (const auto& item : items) Append(list, item);
      Push(std::move(list));
      return true;
    }
    case 'd': {  // DICT
      std::vector<Item> items = PopMark();
      if (items.size() % 2) Fail("DICT needs key/value pairs, got an odd number of items");
      Item dict = Item::Value(PickleValue::Dict(false));
      for (size_t i = 0; i < items.size(); i += 2) SetItem(dict, items[i], items[i + 1]);
      Push(std::move(dict));
      return true;
    }
    case 's': {  // SETITEM
      Item value = Pop();
      Item key = Pop();
      SetItem(Top(), key, value);
      return true;
    }
    case 'u': {  // SETITEMS
      std::vector<Item> items = PopMark();
      if (items.size() % 2) Fail("SETITEMS needs key/value pairs, got an odd number of items");
      Item& target = Top();
      for (size_t i = 0; i < items.size(); i += 2) SetItem(target, items[i], items[i + 1]);
      return true;
    }
    case 'a': {  // APPEND
      Item value = Pop();
      Append(Top(), value);
      return true;
    }
    case 'e': {  // APPENDS
      std::vector<Item> items = PopMark();
      Item& target = Top();
      for (const auto& item : items) Append(target, item);
      return true;
    }
    default:
      return false;
  }
}

bool Unpickler::ObjectOp() {
  switch (op_) {
    case 'c': {  // GLOBAL
      std::string module = ReadLine();
      std::string name = ReadLine();
      Push(ResolveGlobal(module, name));
      return true;
    }
    case 0x93: {  // STACK_GLOBAL
      Item name = Pop();
      Item module = Pop();
      if (name.tag != Item::Tag::kValue || name.value.kind() != Kind::kString || module.tag != Item::Tag::kValue ||
          module.value.kind() != Kind::kString) {
        Fail("STACK_GLOBAL needs two str");
      }
      Push(ResolveGlobal(module.value.AsString(), name.value.AsString()));
      return true;
    }
    case 'R': {  // REDUCE
      Item args = Pop();
      Item callable = Pop();
      Push(Reduce(callable, args));
      return true;
    }
    case 0x81: {  // NEWOBJ: cls.__new__(cls, *args)
      Item args = Pop();
      Item cls = Pop();
      if (cls.tag != Item::Tag::kGlobal || cls.global != GlobalKind::kOrderedDict)
        Fail("NEWOBJ of " + Describe(cls) + " is not supported");
      if (!TupleItems(args, "NEWOBJ arguments").empty()) Fail("OrderedDict.__new__ with arguments is not supported");
      PushValue(PickleValue::Dict(true));
      return true;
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
      return true;
    }
    case 'Q': {  // BINPERSID
      Item pid = Pop();
      Push(PersistentLoad(pid));
      return true;
    }
    default:
      return false;
  }
}

}  // namespace

PickleValue Unpickle(const uint8_t* data, size_t size, const std::string& what, const StorageLoader& loader) {
  try {
    return Unpickler(data, size, what, loader).Run();
  } catch (const c10::Error& e) {
    throw WeightError(what + ": " + FirstLine(e.msg()));
  }
}

}  // namespace stwam
