// Fuzzes the torch.save checkpoint reader and its unpickler (model/io/checkpoint.h).
//
// Input: one selector byte, then
//   selector bit 0 = 0: a whole zip archive, given to ParseTorchCheckpoint as is (the zip layer);
//   selector bit 0 = 1: the bytes of data.pkl alone. They are packed (PyTorchStreamWriter) into an
//     archive together with the storage records of kStorages, so the unpickler sees them whatever
//     the CRCs; mutations of a whole archive mostly die in the zip layer's checksum.
// Malformed input must throw WeightError. A parsed payload then goes through FlattenStateDicts and
// NonTensorEntries (WeightError / std::invalid_argument allowed) and must survive a round trip:
// SerializeTorchCheckpoint + ParseTorchCheckpoint give back the same values, tensors (dtype, sizes,
// strides, offset, storage bytes) and dict order.
#include <c10/util/Logging.h>
#include <caffe2/serialize/inline_container.h>

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <set>
#include <string>
#include <utility>

#include "fuzz/checkpoint_storages.h"
#include "fuzz/fuzz_util.h"
#include "model/io/checkpoint.h"

namespace stwam::fuzz {
namespace {

using Kind = PickleValue::Kind;

std::string PackPickle(const uint8_t* data, size_t size) {
  std::string out;
  caffe2::serialize::PyTorchStreamWriter writer([&out](const void* p, size_t n) {
    out.append(static_cast<const char*>(p), n);
    return n;
  });
  writer.writeRecord("data.pkl", data, size);
  for (size_t i = 0; i < kNumStorages; ++i) {
    const std::string bytes = StorageBytes(i);
    writer.writeRecord("data/" + std::to_string(i), bytes.data(), bytes.size());
  }
  writer.writeEndOfFile();
  return out;
}

// Identity of a container value (the address of its element vector), to compare shared
// sub-containers once instead of once per path (a small pickle can describe a huge tree).
const void* Identity(const PickleValue& v) {
  return v.kind() == Kind::kDict ? static_cast<const void*>(&v.Keys()) : static_cast<const void*>(&v.Items());
}

class Comparer {
 public:
  void Same(const PickleValue& a, const PickleValue& b, const std::string& path) {
    FUZZ_CHECK(a.kind() == b.kind(), "%s: kind %s became %s", path.c_str(), PickleValue::KindName(a.kind()),
               PickleValue::KindName(b.kind()));
    switch (a.kind()) {
      case Kind::kNone:
        return;
      case Kind::kBool:
        FUZZ_CHECK(a.AsBool() == b.AsBool(), "%s: bool changed", path.c_str());
        return;
      case Kind::kInt:
        FUZZ_CHECK(a.AsInt() == b.AsInt(), "%s: int changed", path.c_str());
        return;
      case Kind::kDouble: {
        const double x = a.AsDouble(), y = b.AsDouble();
        FUZZ_CHECK(std::memcmp(&x, &y, sizeof(x)) == 0, "%s: float %g became %g", path.c_str(), x, y);
        return;
      }
      case Kind::kString:
        FUZZ_CHECK(a.AsString() == b.AsString(), "%s: str changed", path.c_str());
        return;
      case Kind::kTensor:
        return SameTensor(a.AsTensor(), b.AsTensor(), path);
      default:
        break;
    }
    if (!seen_.insert({Identity(a), Identity(b)}).second) return;
    FUZZ_CHECK(a.size() == b.size(), "%s: %zu elements became %zu", path.c_str(), a.size(), b.size());
    if (a.is_dict()) {
      FUZZ_CHECK(a.IsOrderedDict() == b.IsOrderedDict(), "%s: OrderedDict flag changed", path.c_str());
      for (size_t i = 0; i < a.size(); ++i) {
        Same(a.Keys()[i], b.Keys()[i], path + ".key" + std::to_string(i));
        Same(a.Values()[i], b.Values()[i], path + "." + std::to_string(i));
      }
    } else {
      for (size_t i = 0; i < a.size(); ++i) Same(a.Items()[i], b.Items()[i], path + "[" + std::to_string(i) + "]");
    }
  }

 private:
  static void SameTensor(const torch::Tensor& a, const torch::Tensor& b, const std::string& path) {
    FUZZ_CHECK(a.scalar_type() == b.scalar_type() && a.sizes() == b.sizes() && a.strides() == b.strides() &&
                   a.storage_offset() == b.storage_offset(),
               "%s: tensor geometry or dtype changed", path.c_str());
    const size_t n = a.storage().nbytes();
    FUZZ_CHECK(b.storage().nbytes() == n, "%s: storage of %zu bytes became %zu", path.c_str(), n,
               static_cast<size_t>(b.storage().nbytes()));
    if (n)
      FUZZ_CHECK(std::memcmp(a.storage().data(), b.storage().data(), n) == 0, "%s: storage bytes changed",
                 path.c_str());
  }

  std::set<std::pair<const void*, const void*>> seen_;
};

}  // namespace
}  // namespace stwam::fuzz

// c10::Error collects a symbolized backtrace (tens of milliseconds) whenever LibTorch's zip reader refuses an
// archive; fuzzing only needs the message.
extern "C" int LLVMFuzzerInitialize(int*, char***) {
  c10::SetStackTraceFetcher([] { return std::string(); });
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace stwam;
  if (size < 1) return 0;
  const std::string bytes = (data[0] & 1) ? fuzz::PackPickle(data + 1, size - 1)
                                          : std::string(reinterpret_cast<const char*>(data + 1), size - 1);
  CheckpointPayload payload;
  try {
    payload = ParseTorchCheckpoint(bytes, "fuzz.pt");
  } catch (const WeightError&) {
    return 0;
  }
  try {
    (void)FlattenStateDicts(payload);
  } catch (const WeightError&) {
  }
  try {
    (void)NonTensorEntries(payload);
  } catch (const WeightError&) {
  } catch (const std::invalid_argument&) {  // Too large or too deeply nested for JSON.
  }
  const std::string rewritten = SerializeTorchCheckpoint(payload.root, "rewritten");
  const CheckpointPayload again = ParseTorchCheckpoint(rewritten, "rewritten");
  fuzz::Comparer().Same(payload.root, again.root, "root");
  return 0;
}
