#include "model/io/zip_guard.h"

#include <algorithm>
#include <cstdint>

#include "model/io/checkpoint_internal.h"
#include "model/io/tensor_map.h"

namespace stwam {
namespace {

constexpr uint64_t kEocdSize = 22, kLocatorSize = 20, kZip64EocdSize = 56, kHeaderSize = 46;
constexpr uint64_t kMaxInflateRatio = 1032, kInflateSlack = 1024, kSaturated = 0xFFFFFFFF;
constexpr uint64_t kEocdSignature = 0x06054b50, kLocatorSignature = 0x07064b50, kZip64EocdSignature = 0x06064b50;
constexpr uint64_t kHeaderSignature = 0x02014b50, kZip64ExtraId = 0x0001;

// The little-endian field of `n` bytes at `at` in `b`; the caller has checked the bounds.
uint64_t Le(const std::string& b, size_t at, int n) {
  uint64_t v = 0;
  for (int i = n; i-- > 0;) v = (v << 8) | static_cast<uint8_t>(b[at + static_cast<size_t>(i)]);
  return v;
}

// Bounds-checked reads of the archive.
class ArchiveBytes {
 public:
  explicit ArchiveBytes(const caffe2::serialize::ReadAdapterInterface& in) : in_(in), size_(in.size()) {}

  uint64_t size() const { return size_; }

  // Reads bytes [pos, pos + n) into *out; false when they lie outside the archive or cannot be read.
  bool Read(uint64_t pos, uint64_t n, std::string* out) const {
    if (pos > size_ || n > size_ - pos) return false;
    out->assign(static_cast<size_t>(n), '\0');
    return n == 0 || in_.read(pos, out->data(), static_cast<size_t>(n), "zip central directory") == n;
  }

 private:
  const caffe2::serialize::ReadAdapterInterface& in_;
  const uint64_t size_;
};

struct CentralDirectory {
  uint64_t entries = 0;
  uint64_t size = 0;
  uint64_t offset = 0;
};

// Locates the central directory as miniz does; false when miniz would refuse the archive.
bool FindCentralDirectory(const ArchiveBytes& in, CentralDirectory* dir) {
  const uint64_t size = in.size();
  if (size < kEocdSize) return false;
  std::string tail;  // miniz looks back at most 64 KiB + 22 bytes (plus part of a 4 KiB read).
  const uint64_t tail_start = size - std::min<uint64_t>(size, 0xFFFF + kEocdSize + 4096);
  if (!in.Read(tail_start, size - tail_start, &tail)) return false;
  size_t eocd = tail.size() - kEocdSize + 1;
  do {
    if (eocd-- == 0) return false;
  } while (Le(tail, eocd, 4) != kEocdSignature);
  *dir = {Le(tail, eocd + 10, 2), Le(tail, eocd + 12, 4), Le(tail, eocd + 16, 4)};
  std::string rec;
  if (tail_start + eocd >= kLocatorSize + kZip64EocdSize &&
      in.Read(tail_start + eocd - kLocatorSize, kLocatorSize, &rec) && Le(rec, 0, 4) == kLocatorSignature) {
    const uint64_t ofs = Le(rec, 8, 8);
    if (ofs > size - kZip64EocdSize) return false;
    if (in.Read(ofs, kZip64EocdSize, &rec) && Le(rec, 0, 4) == kZip64EocdSignature) {
      *dir = {Le(rec, 32, 8), Le(rec, 40, 8), Le(rec, 48, 8)};
      if (dir->entries > UINT32_MAX || dir->size > UINT32_MAX) return false;
    }
  }
  return true;
}

// Replaces the saturated ones of *uncomp and *comp by the values in the zip64 extended information
// field among the `left` bytes of extra fields at `x` in `dir`. False when miniz's mz_zip_reader_file_stat
// fails on these fields (then getRecord fails before allocating).
bool ApplyZip64Sizes(const std::string& dir, size_t x, size_t left, uint64_t* uncomp, uint64_t* comp) {
  while (left > 0) {
    if (left < 4) return false;
    const size_t field_len = Le(dir, x + 2, 2);
    if (field_len + 4 > left) return false;
    if (Le(dir, x, 2) == kZip64ExtraId) {  // The saturated sizes, in this order.
      size_t f = x + 4, f_left = field_len;
      for (uint64_t* v : {uncomp, comp}) {
        if (*v != kSaturated) continue;
        if (f_left < 8) return false;
        *v = Le(dir, f, 8);
        f += 8;
        f_left -= 8;
      }
      return true;
    }
    x += 4 + field_len;
    left -= 4 + field_len;
  }
  return true;
}

// The most bytes a record of `comp` bytes may hold: `comp` stored, or what deflate can expand it to.
uint64_t MaxUncompressedSize(uint64_t method, uint64_t comp) {
  uint64_t cap = comp;
  if (method != 0 &&
      (__builtin_mul_overflow(comp, kMaxInflateRatio, &cap) || __builtin_add_overflow(cap, kInflateSlack, &cap))) {
    cap = UINT64_MAX;
  }
  return cap;
}

}  // namespace

void CheckClaimedRecordSizes(const caffe2::serialize::ReadAdapterInterface& archive, const std::string& what) {
  const ArchiveBytes in(archive);
  const uint64_t size = in.size();
  CentralDirectory cd;
  if (!FindCentralDirectory(in, &cd)) return;
  std::string dir;
  if (cd.entries == 0 || cd.size > size || cd.offset > size - cd.size || !in.Read(cd.offset, cd.size, &dir)) return;
  size_t p = 0;
  for (uint64_t i = 0; i < cd.entries; ++i) {
    if (dir.size() - p < kHeaderSize || Le(dir, p, 4) != kHeaderSignature) return;
    const size_t name_len = Le(dir, p + 28, 2), extra_len = Le(dir, p + 30, 2);
    const size_t entry_len = kHeaderSize + name_len + extra_len + Le(dir, p + 32, 2);
    if (dir.size() - p < entry_len) return;
    const uint64_t method = Le(dir, p + 10, 2);
    uint64_t comp = Le(dir, p + 20, 4), uncomp = Le(dir, p + 24, 4);
    bool stat_ok = true;  // miniz's mz_zip_reader_file_stat succeeds (else getRecord fails before allocating).
    if (std::max({comp, uncomp, Le(dir, p + 42, 4)}) == kSaturated)
      stat_ok = ApplyZip64Sizes(dir, p + kHeaderSize + name_len, extra_len, &uncomp, &comp);
    if (stat_ok && (comp > size || uncomp > MaxUncompressedSize(method, comp))) {
      throw WeightError(what + ": zip record '" + Printable(dir.substr(p + kHeaderSize, name_len)) + "' claims " +
                        std::to_string(uncomp) + " bytes from " + std::to_string(comp) +
                        (method == 0 ? " stored" : " compressed") + " bytes in a " + std::to_string(size) +
                        "-byte archive (corrupt archive or zip bomb)");
    }
    p += entry_len;
  }
}

}  // namespace stwam
