// The inside of PickleValue's containers, for the units of model/io that read and write pickles
// (pickle_value.cc, unpickler.cc, pickler.cc, checkpoint.cc). Not an interface for other code.
#pragma once

#include <cstddef>
#include <string>
#include <unordered_map>
#include <vector>

#include "model/io/pickle_value.h"

namespace stwam {

// Nesting limit for pickled values. State-dict checkpoints nest three or four levels; the limit keeps
// the recursive code paths (conversion, flattening, writing, destruction) far from the stack's end.
constexpr int kMaxPickleDepth = 100;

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

// Gives the unpickler and pickler access to the containers' bookkeeping fields.
struct PickleValueAccess {
  using Container = PickleValue::Container;
  static Container* Get(const PickleValue& v) { return v.container_.get(); }
};

// The container of a list, tuple or dict (its identity: copies share it); nullptr for other kinds.
inline PickleValueAccess::Container* ContainerOf(const PickleValue& v) {
  switch (v.kind()) {
    case PickleValue::Kind::kList:
    case PickleValue::Kind::kTuple:
    case PickleValue::Kind::kDict:
      return PickleValueAccess::Get(v);
    default:
      return nullptr;
  }
}

// A dict key (str or int) as the string JSON writes for it.
inline std::string KeyString(const PickleValue& key) {
  return key.kind() == PickleValue::Kind::kString ? key.AsString() : std::to_string(key.AsInt());
}

}  // namespace stwam
