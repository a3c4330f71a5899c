#include <gtest/gtest.h>

#include <map>
#include <string>

#include "model/io/pickler.h"
#include "model/io/tensor_map.h"
#include "model/io/unpickler.h"

namespace stwam {
namespace {

template <size_t N>
std::string Bytes(const char (&s)[N]) {
  return std::string(s, N - 1);
}

TEST(CheckpointPicklerTest, WritesWhatPythonsPickleWrites) {
  PickleValue dict = PickleValue::Dict();
  dict.Set("a", PickleValue::Int(1));
  // pickle.dumps({'a': 1}, protocol=2)
  EXPECT_EQ(Pickle(dict, "t.pt").pickle, Bytes("\200\002}q\000X\001\000\000\000aq\001K\001s."));

  PickleValue list = PickleValue::List({PickleValue::Int(-1), PickleValue::Int(70000), PickleValue::String("a")});
  // pickle.dumps([-1, 70000, 'a'], protocol=2)
  EXPECT_EQ(Pickle(list, "t.pt").pickle,
            Bytes("\200\002]q\000(J\377\377\377\377Jp\021\001\000X\001\000\000\000aq\001e."));
}

TEST(CheckpointPicklerTest, ViewsOfOneStorageShareOneRecord) {
  const torch::Tensor base = torch::arange(12, torch::kFloat32);
  PickleValue root = PickleValue::Dict(true);
  root.Set("w", PickleValue::Tensor(base.view({3, 4})));
  root.Set("b", PickleValue::Tensor(base.as_strided({2}, {3}, 5)));
  root.Set("other", PickleValue::Tensor(torch::ones({2}, torch::kInt64)));
  const PickledValue pickled = Pickle(root, "t.pt");
  ASSERT_EQ(pickled.storages.size(), 2u);
  EXPECT_EQ(pickled.storages[0].key, "0");
  EXPECT_TRUE(torch::equal(pickled.storages[0].flat, base));
  EXPECT_EQ(pickled.storages[1].key, "1");
  EXPECT_EQ(pickled.storages[1].flat.scalar_type(), torch::kInt64);

  // The unpickler reads the views back with the same geometry.
  std::map<std::string, torch::Tensor> records;
  for (const auto& r : pickled.storages) records[r.key] = r.flat;
  const PickleValue back =
      Unpickle(reinterpret_cast<const uint8_t*>(pickled.pickle.data()), pickled.pickle.size(), "t.pt",
               [&](const std::string& key, torch::ScalarType, int64_t, std::string*) { return records.at(key); });
  ASSERT_TRUE(back.IsOrderedDict());
  const torch::Tensor b = back.Find("b")->AsTensor();
  EXPECT_EQ(b.storage_offset(), 5);
  EXPECT_EQ(b.strides().vec(), (std::vector<int64_t>{3}));
  EXPECT_TRUE(torch::equal(b, torch::tensor({5.f, 8.f})));
  EXPECT_EQ(back.Find("w")->AsTensor().storage().data(), b.storage().data());
}

TEST(CheckpointPicklerTest, RefusesWhatTorchLoadCouldNotRead) {
  auto error = [](const PickleValue& v) -> std::string {
    try {
      Pickle(v, "t.pt");
    } catch (const WeightError& e) {
      return e.what();
    }
    return "(no error)";
  };
  PickleValue deep = PickleValue::List();
  for (int i = 0; i < 101; ++i) deep = PickleValue::List({deep});
  EXPECT_EQ(error(deep), "t.pt: value nested deeper than 100 levels");
  EXPECT_EQ(error(PickleValue::String("\xff")), "t.pt: string '\\xff' is not valid UTF-8");
  EXPECT_EQ(error(PickleValue::Tensor(torch::ones({2, 2}).to_sparse())),
            "t.pt: only dense strided tensors can be written (got layout Sparse)");
}

}  // namespace
}  // namespace stwam
