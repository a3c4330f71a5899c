#include "model/io/checkpoint.h"

#include <c10/util/Exception.h>
#include <caffe2/serialize/inline_container.h>
#include <gtest/gtest.h>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iostream>
#include <limits>
#include <sstream>

#include "fixture_config.h"
#include "test_util.h"

namespace stwam {
namespace {

std::string ReadAll(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

void WriteAll(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

// A zip archive in the torch.save container format holding exactly `records` (under archive/).
std::string MakeArchive(const std::vector<std::pair<std::string, std::string>>& records) {
  std::string out;
  caffe2::serialize::PyTorchStreamWriter writer([&out](const void* data, size_t n) {
    out.append(static_cast<const char*>(data), n);
    return n;
  });
  for (const auto& [name, bytes] : records) writer.writeRecord(name, bytes.data(), bytes.size());
  writer.writeEndOfFile();
  return out;
}

// Hand-written protocol-2 pickles for the error cases.
struct PickleBuilder {
  std::string b = std::string("\x80\x02", 2);
  PickleBuilder& Op(char c) {
    b.push_back(c);
    return *this;
  }
  PickleBuilder& Str(const std::string& s) {
    b.push_back('X');
    const uint32_t n = static_cast<uint32_t>(s.size());
    for (int i = 0; i < 4; ++i) b.push_back(static_cast<char>((n >> (8 * i)) & 0xff));
    b += s;
    return *this;
  }
  PickleBuilder& Int(int32_t v) {
    b.push_back('J');
    for (int i = 0; i < 4; ++i) b.push_back(static_cast<char>((static_cast<uint32_t>(v) >> (8 * i)) & 0xff));
    return *this;
  }
  PickleBuilder& Global(const std::string& module, const std::string& name) {
    b += "c" + module + "\n" + name + "\n";
    return *this;
  }
  PickleBuilder& Ints(const std::vector<int32_t>& v) {
    Op('(');
    for (int32_t x : v) Int(x);
    return Op('t');
  }
  // _rebuild_tensor_v2(('storage', torch.<type>, key, 'cpu', numel), offset, sizes, strides, False, OrderedDict())
  PickleBuilder& Tensor(const std::string& key, int32_t numel, int32_t offset, const std::vector<int32_t>& sizes,
                        const std::vector<int32_t>& strides, const std::string& type = "FloatStorage") {
    Global("torch._utils", "_rebuild_tensor_v2").Op('(').Op('(').Str("storage").Global("torch", type).Str(key);
    Str("cpu").Int(numel).Op('t').Op('Q').Int(offset).Ints(sizes).Ints(strides).Op('\x89');
    return Global("collections", "OrderedDict").Op(')').Op('R').Op('t').Op('R');
  }
  std::string Stop() const { return b + "."; }
};

// {'w': <float tensor>} over storage data/0 holding `floats` values.
std::string TensorArchive(int32_t numel, int32_t offset, const std::vector<int32_t>& sizes,
                          const std::vector<int32_t>& strides, size_t record_floats, const std::string& key = "0") {
  PickleBuilder p;
  p.Op('}').Str("w").Tensor(key, numel, offset, sizes, strides).Op('s');
  std::string storage(record_floats * 4, '\0');
  return MakeArchive({{"data.pkl", p.Stop()}, {"data/0", storage}});
}

// Expects ParseTorchCheckpoint(bytes) to throw a WeightError whose message holds `phrase`.
void ExpectParseError(const std::string& bytes, const std::string& phrase) {
  try {
    ParseTorchCheckpoint(bytes, "crafted.pt");
    ADD_FAILURE() << "expected a WeightError containing '" << phrase << "'";
  } catch (const WeightError& e) {
    const std::string what = e.what();
    EXPECT_NE(what.find("crafted.pt"), std::string::npos) << what;
    EXPECT_NE(what.find(phrase), std::string::npos) << what;
  }
}

void ExpectPickleError(const std::string& pickle, const std::string& phrase) {
  ExpectParseError(MakeArchive({{"data.pkl", pickle}}), phrase);
}

// Exact equality of two values: kinds, dict order and ordered-ness, tensor dtype/shape/strides/data.
::testing::AssertionResult SameValue(const PickleValue& a, const PickleValue& b, const std::string& path = "root") {
  if (a.kind() != b.kind()) {
    return ::testing::AssertionFailure() << path << ": kind " << PickleValue::KindName(a.kind()) << " vs "
                                         << PickleValue::KindName(b.kind());
  }
  switch (a.kind()) {
    case PickleValue::Kind::kNone:
      return ::testing::AssertionSuccess();
    case PickleValue::Kind::kBool:
      if (a.AsBool() == b.AsBool()) return ::testing::AssertionSuccess();
      return ::testing::AssertionFailure() << path << ": bool differs";
    case PickleValue::Kind::kInt:
      if (a.AsInt() == b.AsInt()) return ::testing::AssertionSuccess();
      return ::testing::AssertionFailure() << path << ": " << a.AsInt() << " vs " << b.AsInt();
    case PickleValue::Kind::kDouble:
      if (a.AsDouble() == b.AsDouble()) return ::testing::AssertionSuccess();
      return ::testing::AssertionFailure() << path << ": " << a.AsDouble() << " vs " << b.AsDouble();
    case PickleValue::Kind::kString:
      if (a.AsString() == b.AsString()) return ::testing::AssertionSuccess();
      return ::testing::AssertionFailure() << path << ": '" << a.AsString() << "' vs '" << b.AsString() << "'";
    case PickleValue::Kind::kTensor: {
      const auto& x = a.AsTensor();
      const auto& y = b.AsTensor();
      if (x.scalar_type() != y.scalar_type() || x.sizes() != y.sizes() || x.strides() != y.strides() ||
          x.storage_offset() != y.storage_offset() || !torch::equal(x, y)) {
        std::ostringstream out;
        out << path << ": tensor " << x.scalar_type() << x.sizes() << " stride " << x.strides() << " vs "
            << y.scalar_type() << y.sizes() << " stride " << y.strides() << " or values differ";
        return ::testing::AssertionFailure() << out.str();
      }
      return ::testing::AssertionSuccess();
    }
    case PickleValue::Kind::kList:
    case PickleValue::Kind::kTuple: {
      if (a.size() != b.size()) return ::testing::AssertionFailure() << path << ": length differs";
      for (size_t i = 0; i < a.size(); ++i) {
        auto r = SameValue(a.Items()[i], b.Items()[i], path + "[" + std::to_string(i) + "]");
        if (!r) return r;
      }
      return ::testing::AssertionSuccess();
    }
    case PickleValue::Kind::kDict: {
      if (a.size() != b.size() || a.IsOrderedDict() != b.IsOrderedDict())
        return ::testing::AssertionFailure() << path << ": dict size or OrderedDict-ness differs";
      for (size_t i = 0; i < a.size(); ++i) {
        auto k = SameValue(a.Keys()[i], b.Keys()[i], path + ".<key " + std::to_string(i) + ">");
        if (!k) return k;
        const std::string name = a.Keys()[i].kind() == PickleValue::Kind::kString ? a.Keys()[i].AsString()
                                                                                  : std::to_string(a.Keys()[i].AsInt());
        auto v = SameValue(a.Values()[i], b.Values()[i], path + "." + name);
        if (!v) return v;
      }
      return ::testing::AssertionSuccess();
    }
  }
  return ::testing::AssertionFailure() << "unreachable";
}

PickleValue Nested() {
  PickleValue inner = PickleValue::Dict();
  inner.Set("b", PickleValue::List({PickleValue::Int(1), PickleValue::Double(2.5), PickleValue::String("x"),
                                    PickleValue(), PickleValue::Bool(true),
                                    PickleValue::Tuple({PickleValue::Int(1), PickleValue::String("t")})}));
  PickleValue nested = PickleValue::Dict();
  nested.Set("a", inner);
  nested.Set(PickleValue::Int(7), PickleValue::String("int key"));
  nested.Set("unicode", PickleValue::String("gr\xc3\xbc\xc3\x9f"
                                            "e \xe2\x9c\x93"));
  return nested;
}

// A payload exercising every dtype, views sharing storages, stride-0 and zero-size tensors, big ints,
// batching (>1000 items) and nested containers.
PickleValue RichPayload() {
  torch::manual_seed(7);
  PickleValue sd = PickleValue::Dict(true);
  sd.Set("f32", PickleValue::Tensor(torch::randn({3, 4})));
  sd.Set("bf16", PickleValue::Tensor(torch::randn({5}).to(torch::kBFloat16)));
  sd.Set("f16", PickleValue::Tensor(torch::randn({2, 3}).to(torch::kFloat16)));
  sd.Set("f64", PickleValue::Tensor(torch::randn({2}, torch::kFloat64)));
  sd.Set("i64", PickleValue::Tensor(torch::arange(-5, 5, torch::kInt64) * int64_t{1000000000000}));
  sd.Set("i32", PickleValue::Tensor(torch::arange(6, torch::kInt32).reshape({2, 3})));
  sd.Set("i16", PickleValue::Tensor(torch::arange(4, torch::kInt16)));
  sd.Set("i8", PickleValue::Tensor(torch::arange(-3, 3, torch::kInt8)));
  sd.Set("u8", PickleValue::Tensor(torch::arange(250, 256, torch::kInt32).to(torch::kUInt8)));
  sd.Set("bool", PickleValue::Tensor(torch::tensor({true, false, true, true})));
  auto base = torch::randn({4, 6});
  sd.Set("transposed", PickleValue::Tensor(base.t()));                           // Non-contiguous.
  sd.Set("sliced", PickleValue::Tensor(base.narrow(0, 1, 2).narrow(1, 2, 3)));   // Offset + strides.
  sd.Set("expanded", PickleValue::Tensor(torch::randn({3, 1}).expand({3, 4})));  // Stride 0.
  sd.Set("scalar", PickleValue::Tensor(torch::tensor(3.5)));                     // 0-dim.
  sd.Set("empty", PickleValue::Tensor(torch::zeros({0, 3})));                    // No elements.
  auto tied = torch::randn({2, 2});
  sd.Set("tied_a", PickleValue::Tensor(tied));
  sd.Set("tied_b", PickleValue::Tensor(tied));
  PickleValue root = PickleValue::Dict();
  root.Set("sd", sd);
  root.Set("step", PickleValue());
  root.Set("pi", PickleValue::Double(3.141592653589793));
  root.Set("flag", PickleValue::Bool(false));
  PickleValue ints = PickleValue::List();
  for (int64_t v :
       {int64_t{0}, int64_t{255}, int64_t{256}, int64_t{65535}, int64_t{65536}, int64_t{-1}, int64_t{INT32_MIN},
        int64_t{INT32_MAX}, int64_t{INT32_MAX} + 1, int64_t{INT32_MIN} - 1, int64_t{1} << 40, -(int64_t{1} << 55),
        std::numeric_limits<int64_t>::max(), std::numeric_limits<int64_t>::min()})
    ints.Append(PickleValue::Int(v));
  root.Set("ints", ints);
  root.Set("nested", Nested());
  PickleValue long_list = PickleValue::List();
  for (int i = 0; i < 2500; ++i) long_list.Append(PickleValue::Int(i * 7));
  root.Set("long_list", long_list);
  PickleValue big_dict = PickleValue::Dict(true);
  for (int i = 0; i < 1500; ++i) big_dict.Set("k" + std::to_string(i), PickleValue::Tensor(torch::full({1}, i)));
  root.Set("big_state_dict", big_dict);
  root.Set("shared_list_twice", PickleValue::List({ints, ints}));
  return root;
}

bool HavePython() { return std::system("python3 -c 'import pickletools, zipfile' >/dev/null 2>&1") == 0; }

// A torch-free emulation of torch.load in Python: disassembles data.pkl with pickletools, unpickles it
// with stub classes (whitelisted globals only), checks every storage record's size and the zip CRCs,
// and prints the structure as JSON (tensors become {storage, key, numel, offset, size, stride}).
constexpr const char* kPythonLoader = R"PY(
import collections, io, json, pickle, pickletools, sys, zipfile
z = zipfile.ZipFile(sys.argv[1])
assert z.testzip() is None, 'bad CRC'
pkl = [n for n in z.namelist() if n.endswith('/data.pkl')]
assert len(pkl) == 1, pkl
prefix = pkl[0][:-len('data.pkl')]
assert z.read(prefix + 'version').strip() in (b'3',), z.read(prefix + 'version')
data = z.read(pkl[0])
pickletools.dis(data, out=io.StringIO())
SIZES = {'FloatStorage': 4, 'DoubleStorage': 8, 'HalfStorage': 2, 'BFloat16Storage': 2, 'LongStorage': 8,
         'IntStorage': 4, 'ShortStorage': 2, 'CharStorage': 1, 'ByteStorage': 1, 'BoolStorage': 1}
class StorageType:
    def __init__(self, name): self.name = name
class Tensor:
    def __init__(self, info): self.info = info
def rebuild(storage, offset, size, stride, requires_grad, hooks, *rest):
    assert isinstance(hooks, collections.OrderedDict) and not hooks and requires_grad is False
    assert isinstance(size, tuple) and isinstance(stride, tuple)
    return Tensor(dict(storage, offset=offset, size=list(size), stride=list(stride)))
class Loader(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) == ('collections', 'OrderedDict'): return collections.OrderedDict
        if (module, name) == ('torch._utils', '_rebuild_tensor_v2'): return rebuild
        if module == 'torch' and name in SIZES: return StorageType(name)
        raise pickle.UnpicklingError('global %s.%s' % (module, name))
    def persistent_load(self, pid):
        tag, st, key, location, numel = pid
        assert tag == 'storage' and location == 'cpu', pid
        assert z.getinfo(prefix + 'data/' + key).file_size == numel * SIZES[st.name], pid
        return {'storage': st.name, 'key': key, 'numel': numel}
obj = Loader(io.BytesIO(data), encoding='utf-8').load()
def conv(o):
    if isinstance(o, Tensor): return o.info
    if isinstance(o, collections.OrderedDict):
        return {'__ordered__': [[str(k), conv(v)] for k, v in o.items()]}
    if isinstance(o, dict): return {'__dict__': [[str(k), conv(v)] for k, v in o.items()]}
    if isinstance(o, tuple): return {'__tuple__': [conv(v) for v in o]}
    if isinstance(o, list): return [conv(v) for v in o]
    return o
print(json.dumps(conv(obj)))
)PY";

// Runs kPythonLoader on `checkpoint`; returns its JSON output, or fails the test.
nlohmann::json PythonView(const std::string& checkpoint, const std::string& dir) {
  const std::string script = dir + "/load.py", out = dir + "/out.json", err = dir + "/err.txt";
  WriteAll(script, kPythonLoader);
  const std::string cmd = "python3 " + script + " " + checkpoint + " > " + out + " 2> " + err;
  const int rc = std::system(cmd.c_str());
  EXPECT_EQ(rc, 0) << "python loader failed on " << checkpoint << ": " << ReadAll(err);
  if (rc != 0) return nullptr;
  return nlohmann::json::parse(ReadAll(out));
}

// ---------------------------------------------------------------------------------------------------
// Unit tests

TEST(Checkpoint, RoundTripKeepsValuesDtypesViewsAndNesting) {
  auto dir = testing::MakeTempDir("ckpt");
  const PickleValue root = RichPayload();
  WriteTorchCheckpoint(dir + "/rich.pt", root);
  EXPECT_FALSE(std::filesystem::exists(dir + "/rich.pt.tmp"));
  const CheckpointPayload back = ReadTorchCheckpoint(dir + "/rich.pt");
  EXPECT_EQ(back.source, dir + "/rich.pt");
  EXPECT_TRUE(SameValue(back.root, root));

  const PickleValue& sd = *back.root.Find("sd");
  EXPECT_TRUE(sd.IsOrderedDict());
  EXPECT_FALSE(back.root.IsOrderedDict());
  EXPECT_FALSE(sd.Find("transposed")->AsTensor().is_contiguous());
  EXPECT_EQ(sd.Find("expanded")->AsTensor().stride(1), 0);
  EXPECT_EQ(sd.Find("expanded")->AsTensor().storage().nbytes(), 3u * 4u);
  // Views of one storage come back as views of one storage; the same tensor twice is one tensor.
  EXPECT_EQ(sd.Find("transposed")->AsTensor().storage().data(), sd.Find("sliced")->AsTensor().storage().data());
  EXPECT_EQ(sd.Find("tied_a")->AsTensor().data_ptr(), sd.Find("tied_b")->AsTensor().data_ptr());
  EXPECT_EQ(sd.Find("sliced")->AsTensor().storage_offset(), 8);
  std::filesystem::remove_all(dir);
}

TEST(Checkpoint, SerializeEqualsWrittenFileAndParsesFromMemory) {
  auto dir = testing::MakeTempDir("ckpt");
  const PickleValue root = RichPayload();
  WriteTorchCheckpoint(dir + "/rich.pt", root);
  const std::string bytes = SerializeTorchCheckpoint(root, "memory");
  EXPECT_EQ(bytes, ReadAll(dir + "/rich.pt"));  // Deterministic output.
  EXPECT_TRUE(SameValue(ParseTorchCheckpoint(bytes, "memory").root, root));
  std::filesystem::remove_all(dir);
}

TEST(Checkpoint, WrittenFileLoadsInPythonLikeTorchLoad) {
  if (!HavePython()) GTEST_SKIP() << "python3 not available";
  auto dir = testing::MakeTempDir("ckpt");
  WriteTorchCheckpoint(dir + "/rich.pt", RichPayload());
  const nlohmann::json view = PythonView(dir + "/rich.pt", dir);
  ASSERT_TRUE(view.is_object()) << view.dump();
  const auto& top = view.at("__dict__");
  ASSERT_EQ(top.size(), 9u);
  EXPECT_EQ(top[0][0], "sd");
  const auto& sd = top[0][1].at("__ordered__");
  ASSERT_EQ(sd.size(), 17u);
  std::map<std::string, nlohmann::json> tensors;
  for (const auto& kv : sd) tensors[kv[0]] = kv[1];
  EXPECT_EQ(tensors["f32"].at("storage"), "FloatStorage");
  EXPECT_EQ(tensors["bf16"].at("storage"), "BFloat16Storage");
  EXPECT_EQ(tensors["f16"].at("storage"), "HalfStorage");
  EXPECT_EQ(tensors["i64"].at("storage"), "LongStorage");
  EXPECT_EQ(tensors["bool"].at("storage"), "BoolStorage");
  EXPECT_EQ(tensors["u8"].at("storage"), "ByteStorage");
  EXPECT_EQ(tensors["i8"].at("storage"), "CharStorage");
  EXPECT_EQ(tensors["transposed"].at("size"), nlohmann::json({6, 4}));
  EXPECT_EQ(tensors["transposed"].at("stride"), nlohmann::json({1, 6}));
  EXPECT_EQ(tensors["sliced"].at("offset"), 8);
  EXPECT_EQ(tensors["sliced"].at("stride"), nlohmann::json({6, 1}));
  EXPECT_EQ(tensors["sliced"].at("key"), tensors["transposed"].at("key"));
  EXPECT_EQ(tensors["transposed"].at("numel"), 24);
  EXPECT_EQ(tensors["expanded"].at("stride"), nlohmann::json({1, 0}));
  EXPECT_EQ(tensors["scalar"].at("size"), nlohmann::json::array());
  EXPECT_EQ(tensors["tied_a"], tensors["tied_b"]);
  EXPECT_EQ(top[1], nlohmann::json({"step", nullptr}));
  EXPECT_EQ(top[2][1], 3.141592653589793);
  EXPECT_EQ(top[4][1], nlohmann::json({0, 255, 256, 65535, 65536, -1, INT32_MIN, INT32_MAX, int64_t{INT32_MAX} + 1,
                                       int64_t{INT32_MIN} - 1, int64_t{1} << 40, -(int64_t{1} << 55),
                                       std::numeric_limits<int64_t>::max(), std::numeric_limits<int64_t>::min()}));
  const auto& nested = top[5][1].at("__dict__");
  EXPECT_EQ(nested[1], nlohmann::json({"7", "int key"}));
  EXPECT_EQ(nested[2][1],
            "gr\xc3\xbc\xc3\x9f"
            "e \xe2\x9c\x93");
  EXPECT_EQ(nested[0][1].at("__dict__")[0][1][5].at("__tuple__"), nlohmann::json({1, "t"}));
  EXPECT_EQ(top[6][1].size(), 2500u);
  EXPECT_EQ(top[6][1][2499], 2499 * 7);
  EXPECT_EQ(top[7][1].at("__ordered__").size(), 1500u);
  EXPECT_EQ(top[8][1][0], top[8][1][1]);
  std::filesystem::remove_all(dir);
}

TEST(Checkpoint, MissingEmptyAndNonZipFilesAreClearErrors) {
  auto dir = testing::MakeTempDir("ckpt");
  try {
    ReadTorchCheckpoint(dir + "/absent.pt");
    ADD_FAILURE() << "expected WeightError";
  } catch (const WeightError& e) {
    EXPECT_NE(std::string(e.what()).find(dir + "/absent.pt: cannot open"), std::string::npos) << e.what();
  }
  WriteAll(dir + "/empty.pt", "");
  WriteAll(dir + "/text.pt", "this is not a zip archive, just some text that is long enough\n");
  for (const char* name : {"/empty.pt", "/text.pt"}) {
    try {
      ReadTorchCheckpoint(dir + name);
      ADD_FAILURE() << "expected WeightError for " << name;
    } catch (const WeightError& e) {
      EXPECT_NE(std::string(e.what()).find(dir + name + ": not a readable torch.save zip archive"), std::string::npos)
          << e.what();
    }
  }
  EXPECT_THROW(ReadTorchCheckpoint(dir), WeightError);  // A directory.
  std::filesystem::remove_all(dir);
}

TEST(Checkpoint, TruncatedArchiveIsAClearError) {
  auto dir = testing::MakeTempDir("ckpt");
  const std::string bytes = SerializeTorchCheckpoint(RichPayload(), "x");
  for (size_t len : {bytes.size() - 1, bytes.size() - 30, bytes.size() / 2, size_t{100}, size_t{10}}) {
    WriteAll(dir + "/cut.pt", bytes.substr(0, len));
    try {
      ReadTorchCheckpoint(dir + "/cut.pt");
      ADD_FAILURE() << "expected WeightError at length " << len;
    } catch (const WeightError& e) {
      EXPECT_NE(std::string(e.what()).find(dir + "/cut.pt: "), std::string::npos) << e.what();
      EXPECT_NE(std::string(e.what()).find("zip archive"), std::string::npos) << e.what();
    }
  }
  std::filesystem::remove_all(dir);
}

TEST(Checkpoint, MissingDataPklIsAClearError) {
  ExpectParseError(MakeArchive({{"model.json", "{}"}}), "archive has no data.pkl record");
}

TEST(Checkpoint, StorageRecordProblemsAreClearErrors) {
  // Valid: a 2x3 view at offset 1 of a 7-element storage.
  auto ok = ParseTorchCheckpoint(TensorArchive(7, 1, {2, 3}, {3, 1}, 7), "crafted.pt");
  EXPECT_EQ(ok.root.Find("w")->AsTensor().sizes().vec(), (std::vector<int64_t>{2, 3}));
  ExpectParseError(TensorArchive(7, 1, {2, 3}, {3, 1}, 7, "5"), "missing storage record data/5");
  ExpectParseError(TensorArchive(7, 1, {2, 3}, {3, 1}, 6), "storage record data/0 holds 24 bytes");
  ExpectParseError(TensorArchive(6, 1, {2, 3}, {3, 1}, 6), "reaches element 6, outside the storage");
  ExpectParseError(TensorArchive(6, 0, {2, 3}, {4, 1}, 6), "outside the storage");
  ExpectParseError(TensorArchive(6, 0, {2, 3}, {3, -1}, 6), "negative size or stride");
  ExpectParseError(TensorArchive(6, -1, {2}, {1}, 6), "negative offset");
  ExpectParseError(TensorArchive(6, 0, {2, 3}, {3}, 6), "differ in length");
  ExpectParseError(TensorArchive(6, 0, {1 << 30, 1 << 30, 1 << 30}, {1, 1, 1}, 6), "element count overflows");
  ExpectParseError(TensorArchive(-1, 0, {1}, {1}, 6), "storage numel -1 is out of range");
  // A zero-element view needs no storage bytes.
  auto empty = ParseTorchCheckpoint(TensorArchive(0, 0, {0, 5}, {5, 1}, 0), "crafted.pt");
  EXPECT_EQ(empty.root.Find("w")->AsTensor().numel(), 0);
}

using testing::CentralHeader;
using testing::GetLE;
using testing::PutLE;

// Moves `name`'s sizes into a zip64 extra field (both 32-bit fields saturated), as zip writers do for large
// records, and fixes up the directory sizes and the zip64 end-record locator (the writer always emits them).
std::string WithZip64Sizes(std::string zip, const std::string& name, uint64_t uncomp, uint64_t comp) {
  const size_t h = CentralHeader(zip, name);
  std::string extra(20, '\0');
  PutLE(&extra, 0, 0x0001, 2);
  PutLE(&extra, 2, 16, 2);
  PutLE(&extra, 4, uncomp, 8);
  PutLE(&extra, 12, comp, 8);
  PutLE(&zip, h + 20, 0xFFFFFFFF, 4);
  PutLE(&zip, h + 24, 0xFFFFFFFF, 4);
  PutLE(&zip, h + 30, GetLE(zip, h + 30, 2) + extra.size(), 2);
  zip.insert(h + 46 + GetLE(zip, h + 28, 2), extra);
  const size_t eocd = zip.rfind(std::string("PK\x05\x06", 4));
  PutLE(&zip, eocd + 12, GetLE(zip, eocd + 12, 4) + extra.size(), 4);
  const size_t zip64_eocd = zip.rfind(std::string("PK\x06\x06", 4));
  PutLE(&zip, zip64_eocd + 40, GetLE(zip, zip64_eocd + 40, 8) + extra.size(), 8);
  const size_t locator = zip.rfind(std::string("PK\x06\x07", 4));
  PutLE(&zip, locator + 8, zip64_eocd, 8);
  return zip;
}

// Found by tests/fuzz/checkpoint_fuzz (regressions/checkpoint/): the zip reader allocates the uncompressed
// size a record claims before inflating it.
TEST(Checkpoint, RecordsClaimingMoreBytesThanTheyHoldAreRefused) {
  const std::string zip = TensorArchive(7, 1, {2, 3}, {3, 1}, 7);
  {  // data.pkl "deflated" to 3.75 GiB.
    std::string bomb = zip;
    const size_t h = CentralHeader(bomb, "archive/data.pkl");
    PutLE(&bomb, h + 10, 8, 2);
    PutLE(&bomb, h + 24, 0xF0000000, 4);
    ExpectParseError(bomb, "zip record 'archive/data.pkl' claims 4026531840 bytes from " +
                               std::to_string(GetLE(zip, h + 20, 4)) + " compressed bytes in a " +
                               std::to_string(zip.size()) + "-byte archive");
  }
  // Zip64 sizes: the true ones still parse (the check reads the directory as miniz does); a stored storage
  // record claiming 1 TiB, or more stored bytes than the archive has, is refused.
  const size_t storage_bytes = 7 * 4;
  EXPECT_EQ(ParseTorchCheckpoint(WithZip64Sizes(zip, "archive/data/0", storage_bytes, storage_bytes), "crafted.pt")
                .root.Find("w")
                ->AsTensor()
                .sizes()
                .vec(),
            (std::vector<int64_t>{2, 3}));
  ExpectParseError(WithZip64Sizes(zip, "archive/data/0", uint64_t{1} << 40, storage_bytes),
                   "zip record 'archive/data/0' claims 1099511627776 bytes from 28 stored bytes");
  ExpectParseError(WithZip64Sizes(zip, "archive/data/0", uint64_t{1} << 40, uint64_t{1} << 40),
                   "zip record 'archive/data/0' claims 1099511627776 bytes from 1099511627776 stored bytes");
}

TEST(Checkpoint, BadOpcodesAndTruncatedPicklesAreClearErrors) {
  ExpectPickleError(std::string("\x80\x02\xff.", 4), "data.pkl offset 2 (opcode 0xff): unsupported pickle opcode");
  ExpectPickleError(PickleBuilder().Op('}').b, "pickle ends without STOP");
  ExpectPickleError(PickleBuilder().Str("abc").b.substr(0, 6), "truncated pickle");
  ExpectPickleError(std::string("\x80\x02X\xff\xff\xff\x7f", 7) + "ab.", "runs past the end");
  ExpectPickleError(PickleBuilder().Op('s').Stop(), "stack underflow");
  ExpectPickleError(PickleBuilder().Op('u').Stop(), "no MARK");
  ExpectPickleError(PickleBuilder().Op('h').Op('\x05').Stop(), "memo entry 5 is not defined");
  ExpectPickleError(PickleBuilder().Str("\xff\xfe").Stop(), "not valid UTF-8");
  ExpectPickleError(std::string("\x80\x09N.", 4), "unsupported pickle protocol 9");
  ExpectPickleError(PickleBuilder().Op('}').Op(']').Str("v").Op('s').Stop(), "dict key is a list");
  ExpectPickleError(PickleBuilder().Str("f").Op(')').Op('R').Stop(), "REDUCE callable is a str");
  ExpectPickleError(PickleBuilder().Op('}').Op('}').Op('b').Stop(), "BUILD on a dict is not supported");
  // LONG1 wider than 64 bits.
  ExpectPickleError(std::string("\x80\x02\x8a\x09", 4) + std::string(9, '\x01') + ".", "does not fit in 64 bits");
  // The tensor's storage is a plain tuple instead of a persistent id.
  ExpectPickleError(PickleBuilder()
                        .Global("torch._utils", "_rebuild_tensor_v2")
                        .Op('(')
                        .Int(1)
                        .Int(0)
                        .Ints({1})
                        .Ints({1})
                        .Op('\x89')
                        .Op('}')
                        .Op('t')
                        .Op('R')
                        .Stop(),
                    "storage argument is a int");
}

TEST(Checkpoint, DisallowedGlobalsAreRefusedByName) {
  ExpectPickleError(PickleBuilder().Global("os", "system").Str("echo hi").Op('\x85').Op('R').Stop(),
                    "disallowed global 'os.system'");
  ExpectPickleError(PickleBuilder().Str("builtins").Str("eval").Op('\x93').Stop(), "disallowed global 'builtins.eval'");
  ExpectPickleError(PickleBuilder().Global("torch._utils", "_rebuild_qtensor").Stop(),
                    "disallowed global 'torch._utils._rebuild_qtensor'");
  ExpectPickleError(PickleBuilder().Global("torch", "Tensor").Stop(), "disallowed global 'torch.Tensor'");
  ExpectPickleError(PickleBuilder().Global("collections", "OrderedDict").Stop(),
                    "is the global collections.OrderedDict");
  ExpectPickleError(PickleBuilder().Global("torch", "FloatStorage").Op(')').Op('R').Stop(),
                    "calling torch.FloatStorage is not supported");
}

TEST(Checkpoint, CyclesAndDeepNestingAreRefused) {
  // d = {}; d['a'] = d
  ExpectPickleError(PickleBuilder().Op('}').Op('q').Op('\0').Op('(').Str("a").Op('h').Op('\0').Op('u').Stop(),
                    "inserted into itself");
  // d1 = {}; d2 = {}; d1['x'] = d2; d2['y'] = d1
  ExpectPickleError(PickleBuilder()
                        .Op('}')
                        .Op('q')
                        .Op('\0')
                        .Str("x")
                        .Op('}')
                        .Op('q')
                        .Op('\1')
                        .Op('s')
                        .Op('h')
                        .Op('\1')
                        .Str("y")
                        .Op('h')
                        .Op('\0')
                        .Op('s')
                        .Stop(),
                    "modified after being nested");
  PickleBuilder deep;
  for (int i = 0; i < 200; ++i) deep.Op(']');
  for (int i = 0; i < 199; ++i) deep.Op('a');
  ExpectPickleError(deep.Stop(), "nested deeper than 100 levels");
  // Sharing without cycles is fine: [x, x] with x = [1].
  auto shared = ParseTorchCheckpoint(
      MakeArchive(
          {{"data.pkl",
            PickleBuilder().Op(']').Op('(').Op(']').Op('q').Op('\0').Int(1).Op('a').Op('h').Op('\0').Op('e').Stop()}}),
      "shared.pt");
  EXPECT_EQ(ToJson(shared.root).dump(), "[[1],[1]]");
  // The writer refuses a cyclic value instead of recursing forever.
  PickleValue cyclic = PickleValue::Dict();
  cyclic.Set("self", PickleValue::List({cyclic}));
  EXPECT_THROW(SerializeTorchCheckpoint(cyclic, "cyclic"), WeightError);
  cyclic.Set("self", PickleValue());  // Breaks the reference cycle.
}

TEST(Checkpoint, FlattenAndNonTensorEntries) {
  PickleValue mot = PickleValue::Dict(true);
  mot.Set("a.weight", PickleValue::Tensor(torch::ones({2})));
  PickleValue sub = PickleValue::Dict();
  sub.Set("bias", PickleValue::Tensor(torch::zeros({1})));
  mot.Set("b", sub);
  PickleValue root = PickleValue::Dict();
  root.Set("mot", mot);
  root.Set("step", PickleValue::Int(3));
  root.Set("cfg", Nested());
  CheckpointPayload payload{"p.pt", root};
  TensorMap flat = FlattenStateDicts(payload);
  ASSERT_EQ(flat.size(), 2u);
  EXPECT_TRUE(torch::equal(flat.at("mot.a.weight"), torch::ones({2})));
  EXPECT_TRUE(flat.count("mot.b.bias"));
  const auto json = NonTensorEntries(payload);
  EXPECT_EQ(json.dump(),
            "{\"step\":3,\"cfg\":{\"a\":{\"b\":[1,2.5,\"x\",null,true,[1,\"t\"]]},\"7\":\"int key\",\"unicode\":"
            "\"gr\xc3\xbc\xc3\x9f"
            "e \xe2\x9c\x93\"}}");

  PickleValue bad = PickleValue::Dict();
  bad.Set("mot", PickleValue::List());
  try {
    FlattenStateDicts(CheckpointPayload{"p.pt", bad});
    ADD_FAILURE() << "expected WeightError";
  } catch (const WeightError& e) {
    EXPECT_NE(std::string(e.what()).find("p.pt: entry 'mot' is a list, not a state dict"), std::string::npos)
        << e.what();
  }
  mot.Set("step", PickleValue::Int(1));
  try {
    FlattenStateDicts(payload);
    ADD_FAILURE() << "expected WeightError";
  } catch (const WeightError& e) {
    EXPECT_NE(std::string(e.what()).find("state dict entry 'mot.step' is a int, not a tensor"), std::string::npos)
        << e.what();
  }
  EXPECT_THROW(ToJson(PickleValue::Tensor(torch::ones({1}))), std::invalid_argument);
  EXPECT_THROW(FlattenStateDicts(CheckpointPayload{"p.pt", PickleValue::Int(1)}), WeightError);
}

TEST(Checkpoint, JsonConversionsRoundTrip) {
  const auto json = nlohmann::ordered_json::parse(
      R"({"z": 1, "a": [1, -2, 3.5, "s", null, true, {"k": []}], "big": 9007199254740993, "f": 0.02})");
  const PickleValue value = FromJson(json);
  EXPECT_EQ(value.Keys()[0].AsString(), "z");  // Order kept.
  EXPECT_EQ(value.Find("big")->AsInt(), 9007199254740993LL);
  EXPECT_EQ(ToJson(value), json);
  EXPECT_THROW(FromJson(nlohmann::ordered_json::parse("18446744073709551615")), std::invalid_argument);
}

TEST(Checkpoint, OfficialPayloadLayout) {
  TensorMap flat{{"semantic_history_encoder.qwen_in.weight", torch::ones({2, 2})},
                 {"mot.mixtures.video.head.head.weight", torch::ones({3})},
                 {"proprio_encoder.weight", torch::ones({4, 8})},
                 {"zzz.extra", torch::ones({1})}};
  const auto json = nlohmann::ordered_json::parse(
      R"({"semantic_history_config": {"source": "dino"}, "other": 5, "step": null, "torch_dtype": "torch.float32",
          "loss_config": {"lambda_video": 1.0}, "dino_future_mode": "predict"})");
  const PickleValue root = MakeOfficialCheckpointPayload(flat, json);
  std::vector<std::string> keys;
  for (const auto& k : root.Keys()) keys.push_back(k.AsString());
  EXPECT_EQ(keys, (std::vector<std::string>{"mot", "step", "torch_dtype", "loss_config", "dino_future_mode",
                                            "proprio_encoder", "semantic_history_encoder", "semantic_history_config",
                                            "zzz", "other"}));
  EXPECT_TRUE(root.Find("mot")->IsOrderedDict());
  EXPECT_TRUE(root.Find("proprio_encoder")->IsOrderedDict());
  EXPECT_FALSE(root.Find("semantic_history_encoder")->IsOrderedDict());
  EXPECT_TRUE(root.Find("step")->is_none());
  EXPECT_EQ(
      FlattenStateDicts(CheckpointPayload{"x", root}, {"mot", "proprio_encoder", "semantic_history_encoder", "zzz"})
          .size(),
      4u);
  EXPECT_THROW(MakeOfficialCheckpointPayload({{"nodot", torch::ones({1})}}, json), std::invalid_argument);
  EXPECT_THROW(MakeOfficialCheckpointPayload({{"step.x", torch::ones({1})}}, json), std::invalid_argument);
  auto dir = testing::MakeTempDir("ckpt");
  EXPECT_THROW(WriteTorchCheckpoint(dir + "/bad.pt", TensorMap{{"nodot", torch::ones({1})}}, json), WeightError);
  EXPECT_THROW(WriteTorchCheckpoint(dir + "/no/such/dir/x.pt", flat, json), WeightError);
  std::filesystem::remove_all(dir);
}

// ---------------------------------------------------------------------------------------------------
// Parity tests against the official fixture.

std::string FixturePath() { return testing::ParityDir() + "/stwam_action_path.ckpt.pt"; }

TEST(ParityCheckpoint, FlattenedTensorsEqualSafetensors) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.ckpt.pt");
  const CheckpointPayload payload = ReadTorchCheckpoint(FixturePath());
  const TensorMap flat = FlattenStateDicts(payload);
  const SafetensorsFile expected = testing::LoadFixture("stwam_action_path.weights.safetensors");
  ASSERT_EQ(flat.size(), expected.tensors.size());
  double max_abs_diff = 0;
  for (const auto& [name, tensor] : expected.tensors) {
    auto it = flat.find(name);
    ASSERT_NE(it, flat.end()) << "missing " << name;
    EXPECT_EQ(it->second.scalar_type(), tensor.scalar_type()) << name;
    ASSERT_EQ(it->second.sizes(), tensor.sizes()) << name;
    EXPECT_TRUE(torch::equal(it->second, tensor)) << name;
    if (tensor.numel())
      max_abs_diff = std::max(max_abs_diff,
                              (it->second.to(torch::kFloat64) - tensor.to(torch::kFloat64)).abs().max().item<double>());
  }
  std::cout << "[ checkpoint ] " << flat.size() << " tensors, max abs diff vs safetensors = " << max_abs_diff << "\n";
  EXPECT_EQ(max_abs_diff, 0.0);
}

TEST(ParityCheckpoint, NonTensorEntriesEqualMetadata) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.ckpt.pt");
  const CheckpointPayload payload = ReadTorchCheckpoint(FixturePath());
  const auto expected = nlohmann::ordered_json::parse(
      testing::LoadFixture("stwam_action_path.weights.safetensors").metadata.at("checkpoint_non_tensor_entries"));
  const auto actual = NonTensorEntries(payload);
  EXPECT_EQ(actual, expected) << actual.dump() << "\nvs\n" << expected.dump();  // Order-sensitive.
}

TEST(ParityCheckpoint, PayloadHasTheOfficialLayout) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.ckpt.pt");
  const CheckpointPayload payload = ReadTorchCheckpoint(FixturePath());
  std::vector<std::string> keys;
  for (const auto& k : payload.root.Keys()) keys.push_back(k.AsString());
  EXPECT_EQ(keys, (std::vector<std::string>{"mot", "step", "torch_dtype", "loss_config", "dino_future_mode",
                                            "proprio_encoder", "semantic_history_encoder", "semantic_history_config"}));
  EXPECT_TRUE(payload.root.Find("mot")->IsOrderedDict());
  EXPECT_TRUE(payload.root.Find("proprio_encoder")->IsOrderedDict());
  EXPECT_FALSE(payload.root.Find("semantic_history_encoder")->IsOrderedDict());
  EXPECT_EQ(payload.root.Find("mot")->Keys()[0].AsString(), "mixtures.video.patch_embedding.weight");
  const auto config = testing::FixtureConfig(testing::LoadFixture("stwam_action_path.weights.safetensors"));
  const auto& video = config.at("video");
  const auto patch = video.at("patch_size").get<std::vector<int64_t>>();
  const auto& w = payload.root.Find("mot")->Find("mixtures.video.patch_embedding.weight")->AsTensor();
  EXPECT_EQ(w.sizes().vec(), (std::vector<int64_t>{video.at("hidden_dim").get<int64_t>(),
                                                   video.at("in_dim").get<int64_t>(), patch[0], patch[1], patch[2]}));
  EXPECT_EQ(w.scalar_type(), torch::kFloat32);
  const auto offsets = config.at("cair").at("history_offsets").get<std::vector<int64_t>>();
  const auto items = payload.root.Find("semantic_history_config")->Find("history_offsets")->Items();
  ASSERT_EQ(items.size(), offsets.size());
  for (size_t i = 0; i < offsets.size(); ++i) EXPECT_EQ(items[i].AsInt(), offsets[i]);
  EXPECT_GT(payload.root.Find("loss_config")->Find("lambda_dino")->AsDouble(), 0.0);
}

TEST(ParityCheckpoint, RewrittenFromSafetensorsReadsBackEqual) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.ckpt.pt");
  const SafetensorsFile st = testing::LoadFixture("stwam_action_path.weights.safetensors");
  const auto non_tensor = nlohmann::ordered_json::parse(st.metadata.at("checkpoint_non_tensor_entries"));
  auto dir = testing::MakeTempDir("ckpt");
  WriteTorchCheckpoint(dir + "/rewritten.pt", st.tensors, non_tensor);
  const CheckpointPayload back = ReadTorchCheckpoint(dir + "/rewritten.pt");
  const CheckpointPayload official = ReadTorchCheckpoint(FixturePath());
  const TensorMap flat = FlattenStateDicts(back);
  ASSERT_EQ(flat.size(), st.tensors.size());
  for (const auto& [name, tensor] : st.tensors) {
    ASSERT_TRUE(flat.count(name)) << name;
    EXPECT_TRUE(torch::equal(flat.at(name), tensor)) << name;
  }
  EXPECT_EQ(NonTensorEntries(back), non_tensor);
  ASSERT_EQ(back.root.size(), official.root.size());
  for (size_t i = 0; i < back.root.size(); ++i) {
    EXPECT_EQ(back.root.Keys()[i].AsString(), official.root.Keys()[i].AsString());
    EXPECT_EQ(back.root.Values()[i].kind(), official.root.Values()[i].kind());
    if (back.root.Values()[i].is_dict()) {
      EXPECT_EQ(back.root.Values()[i].IsOrderedDict(), official.root.Values()[i].IsOrderedDict())
          << back.root.Keys()[i].AsString();
    }
  }
  std::filesystem::remove_all(dir);
}

TEST(ParityCheckpoint, RewriteLooksLikeTheOfficialFileToPython) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.ckpt.pt");
  if (!HavePython()) GTEST_SKIP() << "python3 not available";
  auto dir = testing::MakeTempDir("ckpt");
  const CheckpointPayload official = ReadTorchCheckpoint(FixturePath());
  WriteTorchCheckpoint(dir + "/rewritten.pt", official.root);
  const nlohmann::json ours = PythonView(dir + "/rewritten.pt", dir);
  const nlohmann::json theirs = PythonView(FixturePath(), dir);
  ASSERT_TRUE(ours.is_object() && theirs.is_object());
  // Same structure, keys, storage types, keys of storages, sizes, strides and offsets. (The official
  // OrderedDicts also carry a `_metadata` attribute, which the stub loader does not look at.)
  EXPECT_EQ(ours, theirs);
  EXPECT_TRUE(SameValue(ReadTorchCheckpoint(dir + "/rewritten.pt").root, official.root));
  std::filesystem::remove_all(dir);
}

// Flips and truncations of the official file must never crash: every outcome is a payload or a
// WeightError.
TEST(ParityCheckpoint, CorruptedFixtureNeverCrashes) {
  STWAM_REQUIRE_FIXTURE("stwam_action_path.ckpt.pt");
  const std::string original = ReadAll(FixturePath());
  ASSERT_GT(original.size(), 100000u);
  size_t pickle_offset = 0, pickle_size = 0;
  {
    caffe2::serialize::PyTorchStreamReader reader(FixturePath());
    pickle_offset = reader.getRecordOffset("data.pkl");
    pickle_size = std::get<1>(reader.getRecord("data.pkl"));
  }
  int ok = 0, errors = 0, other = 0;
  auto attempt = [&](const std::string& bytes, const std::string& label) {
    try {
      CheckpointPayload p = ParseTorchCheckpoint(bytes, "fuzz.pt");
      FlattenStateDicts(p);
      NonTensorEntries(p);
      ++ok;
    } catch (const WeightError& e) {
      ++errors;
      if (std::string(e.what()).rfind("fuzz.pt: ", 0) != 0) ADD_FAILURE() << label << ": " << e.what();
    } catch (const std::exception& e) {
      ++other;
      ADD_FAILURE() << label << ": not a WeightError: " << e.what();
    }
  };
  const uint8_t masks[] = {0x01, 0x80, 0xff, 0x20, 0x10};
  std::vector<size_t> positions;
  for (size_t p = 0; p < pickle_offset + pickle_size; p += (p < pickle_offset ? 1 : 23)) positions.push_back(p);
  for (size_t p = pickle_offset + pickle_size; p < original.size(); p += 8191) positions.push_back(p);
  const size_t central = original.size() > 30000 ? original.size() - 30000 : 0;
  for (size_t p = central; p < original.size(); p += 97) positions.push_back(p);
  for (size_t p = original.size() - 100; p < original.size(); ++p) positions.push_back(p);
  for (size_t i = 0; i < positions.size(); ++i) {
    std::string bytes = original;
    bytes[positions[i]] = static_cast<char>(bytes[positions[i]] ^ masks[i % 5]);
    attempt(bytes, "flip at " + std::to_string(positions[i]));
  }
  const int flip_ok = ok, flip_errors = errors;
  for (size_t len = 0; len < original.size(); len += (len < pickle_offset + pickle_size ? 197 : 65537))
    attempt(original.substr(0, len), "truncated to " + std::to_string(len));
  for (size_t cut = 1; cut <= 64; ++cut)
    attempt(original.substr(0, original.size() - cut), "cut " + std::to_string(cut));
  // Truncations inside data.pkl, re-zipped so the zip layer is intact and the unpickler sees them.
  caffe2::serialize::PyTorchStreamReader reader(FixturePath());
  auto [pkl, pkl_size] = reader.getRecord("data.pkl");
  const std::string pickle(static_cast<const char*>(pkl.get()), pkl_size);
  std::vector<std::pair<std::string, std::string>> records;
  for (const auto& name : reader.getAllRecords()) {
    if (name == "version" || name == "data.pkl") continue;
    auto [ptr, size] = reader.getRecord(name);
    records.emplace_back(name, std::string(static_cast<const char*>(ptr.get()), size));
  }
  for (size_t len = 0; len < pickle.size(); len += 331) {
    auto recs = records;
    recs.insert(recs.begin(), {"data.pkl", pickle.substr(0, len)});
    attempt(MakeArchive(recs), "pickle truncated to " + std::to_string(len));
  }
  std::cout << "[ checkpoint ] fuzz: " << positions.size() << " flips (" << flip_ok << " loaded, " << flip_errors
            << " WeightError), " << (ok + errors - flip_ok - flip_errors) << " truncations (" << (ok - flip_ok)
            << " loaded); other exceptions: " << other << "\n";
  EXPECT_EQ(other, 0);
  EXPECT_GT(errors, 0);
}

}  // namespace
}  // namespace stwam
