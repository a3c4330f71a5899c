#include "model/io/pickle_value.h"

#include <gtest/gtest.h>

#include <cstdint>
#include <limits>
#include <stdexcept>
#include <string>

namespace stwam {
namespace {

std::string ErrorOf(const std::function<void()>& f) {
  try {
    f();
  } catch (const std::invalid_argument& e) {
    return e.what();
  }
  return "(no error)";
}

TEST(PickleValueTest, TypedAccessorsCheckTheKind) {
  EXPECT_TRUE(PickleValue().is_none());
  EXPECT_EQ(PickleValue::Int(-7).AsInt(), -7);
  EXPECT_EQ(PickleValue::Int(3).AsDouble(), 3.0);  // An int is accepted as a float.
  EXPECT_EQ(PickleValue::Double(0.25).AsDouble(), 0.25);
  EXPECT_TRUE(PickleValue::Bool(true).AsBool());
  EXPECT_EQ(PickleValue::String("mot").AsString(), "mot");
  EXPECT_EQ(PickleValue::Tensor(torch::ones({2, 3})).AsTensor().sizes().vec(), (std::vector<int64_t>{2, 3}));
  EXPECT_EQ(PickleValue::Tuple({PickleValue::Int(1), PickleValue()}).size(), 2u);

  EXPECT_EQ(ErrorOf([] { PickleValue::String("1").AsInt(); }), "PickleValue: expected int, got str");
  EXPECT_EQ(ErrorOf([] { PickleValue::Bool(true).AsDouble(); }), "PickleValue: expected float, got bool");
  EXPECT_EQ(ErrorOf([] { PickleValue::Dict().Items(); }), "PickleValue: expected list or tuple, got dict");
  EXPECT_EQ(ErrorOf([] { PickleValue::List().Keys(); }), "PickleValue: expected dict, got list");
  EXPECT_EQ(ErrorOf([] { PickleValue::Int(1).size(); }), "PickleValue: expected list, tuple or dict, got int");
  EXPECT_EQ(ErrorOf([] { PickleValue::Tuple().Append(PickleValue()); }), "PickleValue: expected list, got tuple");
}

TEST(PickleValueTest, DictsKeepInsertionOrderAndReplaceInPlace) {
  PickleValue dict = PickleValue::Dict(true);
  EXPECT_TRUE(dict.IsOrderedDict());
  EXPECT_FALSE(PickleValue::Dict().IsOrderedDict());
  dict.Set("b", PickleValue::Int(1));
  dict.Set(PickleValue::Int(1), PickleValue::Int(2));  // Int and str keys are distinct, as in Python.
  dict.Set("1", PickleValue::Int(3));
  dict.Set("b", PickleValue::Int(4));  // Replaces the value, keeps the position.
  ASSERT_EQ(dict.size(), 3u);
  EXPECT_EQ(dict.Keys()[0].AsString(), "b");
  EXPECT_EQ(dict.Keys()[1].AsInt(), 1);
  EXPECT_EQ(dict.Keys()[2].AsString(), "1");
  EXPECT_EQ(dict.Values()[0].AsInt(), 4);
  EXPECT_EQ(dict.Values()[1].AsInt(), 2);
  ASSERT_NE(dict.Find("1"), nullptr);
  EXPECT_EQ(dict.Find("1")->AsInt(), 3);
  EXPECT_EQ(dict.Find("missing"), nullptr);
  EXPECT_EQ(ErrorOf([&] { dict.Set(PickleValue::Double(1.5), PickleValue()); }),
            "PickleValue: dict keys must be str or int, got float");
}

TEST(PickleValueTest, CopiesShareContainers) {
  PickleValue list = PickleValue::List();
  PickleValue copy = list;
  copy.Append(PickleValue::Int(5));
  ASSERT_EQ(list.size(), 1u);
  EXPECT_EQ(list.Items()[0].AsInt(), 5);
  PickleValue dict = PickleValue::Dict();
  PickleValue alias = dict;
  alias.Set("k", PickleValue::String("v"));
  ASSERT_NE(dict.Find("k"), nullptr);
  EXPECT_EQ(dict.Find("k")->AsString(), "v");
}

TEST(PickleValueTest, JsonConversionsFollowPythonsJsonDumps) {
  PickleValue dict = PickleValue::Dict();
  dict.Set(PickleValue::Int(7), PickleValue::Tuple({PickleValue::Int(1), PickleValue::Double(0.5)}));
  dict.Set("none", PickleValue());
  EXPECT_EQ(ToJson(dict).dump(), R"({"7":[1,0.5],"none":null})");

  const PickleValue back = FromJson(nlohmann::ordered_json::parse(R"({"z":[true,"s"],"a":-3})"));
  ASSERT_TRUE(back.is_dict());
  EXPECT_FALSE(back.IsOrderedDict());
  EXPECT_EQ(back.Keys()[0].AsString(), "z");  // Object order is kept.
  EXPECT_EQ(back.Find("z")->kind(), PickleValue::Kind::kList);
  EXPECT_EQ(back.Find("a")->AsInt(), -3);

  EXPECT_EQ(ErrorOf([] { ToJson(PickleValue::Tensor(torch::zeros({1}))); }), "a tensor has no JSON form");
  EXPECT_EQ(ErrorOf([] { FromJson(nlohmann::ordered_json(std::numeric_limits<uint64_t>::max())); }),
            "JSON integer 18446744073709551615 exceeds int64");
}

}  // namespace
}  // namespace stwam
