// PickleValue: the Python values a torch.save checkpoint pickle holds (None, bool, int, float, str, list,
// tuple, dict, tensor), and their conversion to and from JSON.
#pragma once

#include <torch/torch.h>

#include <cstdint>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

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
  friend struct PickleValueAccess;  // The unpickler's and pickler's bookkeeping (pickle_value_internal.h).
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

// JSON conversions of values without tensors, as Python's json.dumps: None -> null, tuples -> arrays,
// int dict keys -> strings. ToJson throws std::invalid_argument for a tensor, a value nested deeper than
// 100 levels or one expanding to more than 10^7 JSON nodes (values may share sub-containers); FromJson
// maps arrays to lists and objects to plain dicts, and throws std::invalid_argument for binary values,
// integers above INT64_MAX or JSON nested deeper than 100 levels. Thread-safe for distinct or unmutated
// values.
nlohmann::ordered_json ToJson(const PickleValue& value);
PickleValue FromJson(const nlohmann::ordered_json& json);

}  // namespace stwam
