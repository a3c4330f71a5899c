#include "model/io/safetensors.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cstdio>
#include <cstring>
#include <fstream>
#include <nlohmann/json.hpp>

namespace stwam {

namespace {

struct DtypeInfo {
  const char* name;
  torch::ScalarType type;
  size_t size;
};

constexpr DtypeInfo kDtypes[] = {
    {"F64", torch::kFloat64, 8},   {"F32", torch::kFloat32, 4}, {"F16", torch::kFloat16, 2},
    {"BF16", torch::kBFloat16, 2}, {"I64", torch::kInt64, 8},   {"I32", torch::kInt32, 4},
    {"I16", torch::kInt16, 2},     {"I8", torch::kInt8, 1},     {"U8", torch::kUInt8, 1},
    {"BOOL", torch::kBool, 1},
};

const DtypeInfo* FindDtype(const std::string& name) {
  for (const auto& d : kDtypes)
    if (name == d.name) return &d;
  return nullptr;
}

const DtypeInfo* FindDtype(torch::ScalarType type) {
  for (const auto& d : kDtypes)
    if (type == d.type) return &d;
  return nullptr;
}

// Non-string metadata values are kept as their JSON text, and nlohmann's dump() recurses once per nesting
// level: a header of a few hundred kilobytes like {"__metadata__": {"a": [[[[...]]]]}} overflowed the stack
// (found by tests/fuzz/safetensors_fuzz). Parsing does not recurse, so the depth is measured here, without
// recursion either, before dumping.
constexpr size_t kMaxMetadataDepth = 64;

bool NestedDeeperThan(const nlohmann::json& root, size_t limit) {
  std::vector<std::pair<const nlohmann::json*, size_t>> todo{{&root, 1}};
  while (!todo.empty()) {
    const auto [j, depth] = todo.back();
    todo.pop_back();
    if (depth > limit) return true;
    if (j->is_structured())
      for (const auto& child : *j) todo.emplace_back(&child, depth + 1);
  }
  return false;
}

// Read-only mapping of a whole file; unmapped when the last tensor referring to it goes away.
class Mapping {
 public:
  Mapping(void* data, size_t size) : data_(data), size_(size) {}
  ~Mapping() {
    if (data_ && size_) munmap(data_, size_);
  }
  Mapping(const Mapping&) = delete;
  Mapping& operator=(const Mapping&) = delete;
  const uint8_t* bytes() const { return static_cast<const uint8_t*>(data_); }

 private:
  void* data_;
  size_t size_;
};

// Parses header + data held in [bytes, bytes+size). `make_tensor` turns a validated region into
// a tensor (zero-copy for mmap, copy for in-memory parsing).
template <typename MakeTensor>
SafetensorsFile Parse(const uint8_t* bytes, size_t size, const std::string& what, MakeTensor make_tensor) {
  auto fail = [&](const std::string& why) -> WeightError { return WeightError(what + ": " + why); };
  if (size < 8) throw fail("file too short for a safetensors header (" + std::to_string(size) + " bytes)");
  uint64_t header_len = 0;
  for (int i = 7; i >= 0; --i) header_len = (header_len << 8) | bytes[i];
  if (header_len > size - 8) {
    throw fail("header length " + std::to_string(header_len) + " exceeds the file size " + std::to_string(size) +
               " (truncated or not a safetensors file)");
  }
  const size_t data_start = 8 + header_len;
  const size_t data_size = size - data_start;
  nlohmann::json header;
  try {
    header = nlohmann::json::parse(bytes + 8, bytes + data_start);
  } catch (const std::exception& e) {
    throw fail(std::string("header is not valid JSON: ") + e.what());
  }
  if (!header.is_object()) throw fail("header is not a JSON object");

  SafetensorsFile out;
  for (auto it = header.begin(); it != header.end(); ++it) {
    const std::string& name = it.key();
    const auto& entry = it.value();
    if (name == "__metadata__") {
      if (!entry.is_object()) throw fail("__metadata__ is not an object");
      for (auto m = entry.begin(); m != entry.end(); ++m) {
        if (!m.value().is_string() && NestedDeeperThan(m.value(), kMaxMetadataDepth)) {
          throw fail("__metadata__ entry '" + m.key() + "' is nested deeper than " + std::to_string(kMaxMetadataDepth) +
                     " levels");
        }
        out.metadata[m.key()] = m.value().is_string() ? m.value().get<std::string>() : m.value().dump();
      }
      continue;
    }
    auto bad = [&](const std::string& why) { return fail("tensor '" + name + "': " + why); };
    if (!entry.is_object() || !entry.contains("dtype") || !entry.contains("shape") || !entry.contains("data_offsets"))
      throw bad("entry needs dtype, shape and data_offsets");
    if (!entry["dtype"].is_string()) throw bad("dtype is not a string");
    const DtypeInfo* dtype = FindDtype(entry["dtype"].get<std::string>());
    if (!dtype) throw bad("unsupported dtype " + entry["dtype"].get<std::string>());
    const auto& shape_json = entry["shape"];
    const auto& offsets = entry["data_offsets"];
    if (!shape_json.is_array() || !offsets.is_array() || offsets.size() != 2) throw bad("malformed shape or offsets");
    std::vector<int64_t> shape;
    uint64_t numel = 1;
    for (const auto& d : shape_json) {
      if (!d.is_number_unsigned()) throw bad("shape entries must be non-negative integers");
      uint64_t dim = d.get<uint64_t>();
      if (dim > (1ull << 40) || (dim && numel > (1ull << 40) / dim)) throw bad("shape too large");
      numel *= dim;
      shape.push_back(static_cast<int64_t>(dim));
    }
    if (!offsets[0].is_number_unsigned() || !offsets[1].is_number_unsigned()) throw bad("offsets must be integers");
    const uint64_t begin = offsets[0].get<uint64_t>(), end = offsets[1].get<uint64_t>();
    if (begin > end || end > data_size) {
      throw bad("data [" + std::to_string(begin) + ", " + std::to_string(end) + ") lies outside the " +
                std::to_string(data_size) + "-byte data section (file truncated?)");
    }
    if (end - begin != numel * dtype->size) {
      throw bad("holds " + std::to_string(end - begin) + " bytes but shape and dtype need " +
                std::to_string(numel * dtype->size));
    }
    out.tensors.emplace(name, make_tensor(bytes + data_start + begin, shape, dtype->type));
  }
  return out;
}

}  // namespace

SafetensorsFile ReadSafetensors(const std::string& path) {
  int fd = open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) throw WeightError(path + ": cannot open: " + std::strerror(errno));
  struct stat st {};
  if (fstat(fd, &st) != 0) {
    close(fd);
    throw WeightError(path + ": cannot stat: " + std::strerror(errno));
  }
  const size_t size = static_cast<size_t>(st.st_size);
  void* data = nullptr;
  if (size > 0) {
    data = mmap(nullptr, size, PROT_READ, MAP_PRIVATE, fd, 0);
    if (data == MAP_FAILED) {
      close(fd);
      throw WeightError(path + ": mmap failed: " + std::strerror(errno));
    }
  }
  close(fd);
  auto mapping = std::make_shared<Mapping>(data, size);
  return Parse(mapping->bytes(), size, path,
               [&](const uint8_t* p, const std::vector<int64_t>& shape, torch::ScalarType t) {
                 // from_blob needs a mutable pointer; the mapping is read-only, so tensors must not be written.
                 // Everything that loads weights copies them into module parameters.
                 auto keep = mapping;
                 return torch::from_blob(
                     const_cast<uint8_t*>(p), shape, [keep](void*) {}, torch::TensorOptions().dtype(t));
               });
}

SafetensorsFile ParseSafetensors(const std::string& bytes, const std::string& what) {
  const auto* data = reinterpret_cast<const uint8_t*>(bytes.data());
  return Parse(data, bytes.size(), what, [](const uint8_t* p, const std::vector<int64_t>& shape, torch::ScalarType t) {
    auto tensor = torch::empty(shape, torch::TensorOptions().dtype(t));
    if (tensor.nbytes()) std::memcpy(tensor.data_ptr(), p, tensor.nbytes());
    return tensor;
  });
}

void WriteSafetensors(const std::string& path, const TensorMap& tensors,
                      const std::map<std::string, std::string>& metadata) {
  nlohmann::json header = nlohmann::json::object();
  if (!metadata.empty()) header["__metadata__"] = metadata;
  std::vector<torch::Tensor> payload;
  uint64_t offset = 0;
  for (const auto& [name, tensor] : tensors) {
    const DtypeInfo* dtype = FindDtype(tensor.scalar_type());
    if (!dtype) throw WeightError(path + ": tensor '" + name + "' has an unsupported dtype");
    auto cpu = tensor.detach().to(torch::kCPU).contiguous();
    header[name] = {{"dtype", dtype->name},
                    {"shape", cpu.sizes().vec()},
                    {"data_offsets", {offset, offset + static_cast<uint64_t>(cpu.nbytes())}}};
    offset += cpu.nbytes();
    payload.push_back(cpu);
  }
  std::string header_text = header.dump();
  header_text.append((8 - header_text.size() % 8) % 8, ' ');  // Align data to 8 bytes.
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
    if (!out) throw WeightError(path + ": cannot write " + tmp);
    uint64_t n = header_text.size();
    char len[8];
    for (int i = 0; i < 8; ++i) len[i] = static_cast<char>((n >> (8 * i)) & 0xff);
    out.write(len, 8);
    out.write(header_text.data(), static_cast<std::streamsize>(n));
    for (const auto& t : payload)
      out.write(static_cast<const char*>(t.data_ptr()), static_cast<std::streamsize>(t.nbytes()));
    if (!out) throw WeightError(path + ": write failed");
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) throw WeightError(path + ": rename failed: " + std::strerror(errno));
}

}  // namespace stwam
