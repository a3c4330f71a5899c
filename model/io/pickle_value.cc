#include "model/io/pickle_value.h"

#include <stdexcept>
#include <utility>

#include "model/io/pickle_value_internal.h"

namespace stwam {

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

namespace {

using Kind = PickleValue::Kind;

// Elements ToJson may produce: values may share sub-containers, so a small pickle can describe a huge
// tree.
constexpr size_t kMaxJsonNodes = 10'000'000;

nlohmann::ordered_json ToJsonImpl(const PickleValue& v, int depth, size_t& budget) {
  if (depth > kMaxPickleDepth)
    throw std::invalid_argument("value nested deeper than " + std::to_string(kMaxPickleDepth) + " levels");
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
  if (depth > kMaxPickleDepth)
    throw std::invalid_argument("JSON nested deeper than " + std::to_string(kMaxPickleDepth) + " levels");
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

}  // namespace

nlohmann::ordered_json ToJson(const PickleValue& value) {
  size_t budget = kMaxJsonNodes;
  return ToJsonImpl(value, 0, budget);
}

PickleValue FromJson(const nlohmann::ordered_json& json) { return FromJsonImpl(json, 0); }

}  // namespace stwam
