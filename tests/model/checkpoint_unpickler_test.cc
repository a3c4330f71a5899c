#include <gtest/gtest.h>

#include <string>
#include <vector>

#include "model/io/tensor_map.h"
#include "model/io/unpickler.h"

namespace stwam {
namespace {

PickleValue UnpickleString(const std::string& pickle, const StorageLoader& loader = nullptr) {
  return Unpickle(reinterpret_cast<const uint8_t*>(pickle.data()), pickle.size(), "t.pt", loader);
}

std::string UnpickleError(const std::string& pickle, const StorageLoader& loader = nullptr) {
  try {
    UnpickleString(pickle, loader);
  } catch (const WeightError& e) {
    return e.what();
  }
  return "(no error)";
}

// The bytes of a string literal, NULs included.
template <size_t N>
std::string Bytes(const char (&s)[N]) {
  return std::string(s, N - 1);
}

// _rebuild_tensor_v2(('storage', torch.FloatStorage, '0', 'cpu', 6), offset, (n,), (1,), False, OrderedDict())
std::string TensorOf(uint8_t offset, uint8_t n) {
  std::string t = Bytes(
      "ctorch._utils\n_rebuild_tensor_v2\n((X\007\000\000\000storagectorch\nFloatStorage\n"
      "X\001\000\000\0000X\003\000\000\000cpuK\006tQK");
  t += static_cast<char>(offset);
  t += 'K';
  t += static_cast<char>(n);
  return t + Bytes("\205K\001\205\211ccollections\nOrderedDict\n)RtR");
}

TEST(CheckpointUnpicklerTest, ReadsPythonsPickleOfPlainValues) {
  // pickle.dumps({'a': 5, 'b': [True, None], 'c': (1.5,)}, protocol=2)
  const PickleValue v = UnpickleString(
      Bytes("\200\002}q\000(X\001\000\000\000aq\001K\005X\001\000\000\000bq\002]q\003(\210NeX\001\000\000\000cq\004G?"
            "\370\000\000\000\000\000\000\205q\005u."));
  ASSERT_TRUE(v.is_dict());
  EXPECT_FALSE(v.IsOrderedDict());
  ASSERT_EQ(v.size(), 3u);
  EXPECT_EQ(v.Keys()[0].AsString(), "a");
  EXPECT_EQ(v.Find("a")->AsInt(), 5);
  ASSERT_EQ(v.Find("b")->size(), 2u);
  EXPECT_TRUE(v.Find("b")->Items()[0].AsBool());
  EXPECT_TRUE(v.Find("b")->Items()[1].is_none());
  EXPECT_EQ(v.Find("c")->kind(), PickleValue::Kind::kTuple);
  EXPECT_EQ(v.Find("c")->Items()[0].AsDouble(), 1.5);
}

TEST(CheckpointUnpicklerTest, LoadsEachStorageOnceAndViewsIt) {
  std::vector<std::string> calls;
  const StorageLoader loader = [&](const std::string& key, torch::ScalarType dtype, int64_t numel, std::string*) {
    calls.push_back(key + " " + c10::toString(dtype) + " " + std::to_string(numel));
    return torch::arange(6, torch::kFloat32);
  };
  // (tensor at offset 1 of 3 elements, tensor at offset 4 of 2 elements), one storage.
  const std::string pickle = Bytes("\200\002") + TensorOf(1, 3) + TensorOf(4, 2) + "\206.";
  const PickleValue v = UnpickleString(pickle, loader);
  EXPECT_EQ(calls, (std::vector<std::string>{"0 Float 6"}));
  ASSERT_EQ(v.size(), 2u);
  const torch::Tensor a = v.Items()[0].AsTensor(), b = v.Items()[1].AsTensor();
  EXPECT_TRUE(torch::equal(a, torch::tensor({1.f, 2.f, 3.f})));
  EXPECT_TRUE(torch::equal(b, torch::tensor({4.f, 5.f})));
  EXPECT_EQ(a.storage_offset(), 1);
  EXPECT_EQ(a.storage().data(), b.storage().data());  // Views of one storage.

  // A view past the storage's end is refused before it is made.
  EXPECT_NE(UnpickleError(Bytes("\200\002") + TensorOf(4, 3) + ".", loader)
                .find("of storage '0' (6 elements) reaches element 6, outside the storage"),
            std::string::npos);
}

TEST(CheckpointUnpicklerTest, ErrorsNameTheOffsetAndOpcode) {
  const StorageLoader failing = [](const std::string&, torch::ScalarType, int64_t, std::string* error) {
    *error = "no such record";
    return torch::Tensor();
  };
  EXPECT_EQ(UnpickleError(Bytes("\200\002") + TensorOf(0, 1) + ".", failing),
            "t.pt: data.pkl offset 86 (opcode 'Q'): no such record");
  EXPECT_EQ(UnpickleError(Bytes("\200\002X\005\000\000\000ab")),
            "t.pt: data.pkl offset 2 (opcode 'X'): string of 5 bytes runs past the end of the pickle (2 bytes left)");
  EXPECT_EQ(UnpickleError(Bytes("\200\002cos\nsystem\n.")),
            "t.pt: data.pkl offset 2 (opcode 'c'): disallowed global 'os.system': a checkpoint may only reference "
            "collections.OrderedDict, torch._utils._rebuild_tensor_v2, torch._utils._rebuild_parameter and "
            "torch.*Storage types");
  EXPECT_EQ(UnpickleError(Bytes("\200\002]q\000h\000a.")),
            "t.pt: data.pkl offset 7 (opcode 'a'): a container is inserted into itself (cyclic pickle)");
}

TEST(CheckpointUnpicklerTest, RefusesMalformedPicklesPrecisely) {
  EXPECT_EQ(UnpickleError(Bytes("\200\006N.")), "t.pt: data.pkl offset 0 (opcode 0x80): unsupported pickle protocol 6");
  EXPECT_EQ(UnpickleError(Bytes("\200\002I1\n.")),
            "t.pt: data.pkl offset 2 (opcode 'I'): unsupported pickle opcode (not part of the state-dict subset)");
  EXPECT_EQ(UnpickleError(Bytes("\200\002a.")), "t.pt: data.pkl offset 2 (opcode 'a'): stack underflow");
  EXPECT_EQ(UnpickleError(Bytes("\200\002h\005.")),
            "t.pt: data.pkl offset 2 (opcode 'h'): memo entry 5 is not defined");
  EXPECT_EQ(UnpickleError(Bytes("\200\002ccollections\nOrderedDict\n.")),
            "t.pt: data.pkl offset 27 (opcode '.'): the pickled object is the global collections.OrderedDict, which "
            "is not a value");
  // list A is appended to list B, then modified: what a cycle would need.
  EXPECT_EQ(UnpickleError(Bytes("\200\002]q\000]h\000ah\000K\001a.")),
            "t.pt: data.pkl offset 13 (opcode 'a'): a list is modified after being nested in another container "
            "(cyclic or non-standard pickle)");
  // 101 empty lists, each appended to the one below it: the 100th APPEND makes a 101-level value.
  const std::string deep = Bytes("\200\002") + std::string(101, ']') + std::string(100, 'a') + ".";
  EXPECT_EQ(UnpickleError(deep), "t.pt: data.pkl offset 202 (opcode 'a'): values are nested deeper than 100 levels");
  EXPECT_EQ(UnpickleString(Bytes("\200\002") + std::string(100, ']') + std::string(99, 'a') + ".").size(), 1u);
}

}  // namespace
}  // namespace stwam
