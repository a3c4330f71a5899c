// The zip guard: checks a torch.save zip archive's central directory before LibTorch's reader opens it.
//
// PyTorchStreamReader::getRecord (its constructor too, for the `version` record) allocates the size the
// central directory claims for a record before inflating it, and miniz 2.1 (bundled with LibTorch)
// checks that claim only for stored records with 32-bit sizes, so a 4 KB archive can make the reader
// allocate gigabytes. The guard reads the directory the way miniz does and refuses such claims.
#pragma once

#include <caffe2/serialize/read_adapter_interface.h>

#include <string>

namespace stwam {

// Finds the central directory as miniz does (the last end-of-central-directory signature with a whole
// record after it, the zip64 records when present, zip64 extra fields for saturated sizes) and throws
// WeightError "<what>: zip record '<name>' claims <n> bytes from <m> stored|compressed bytes in a
// <size>-byte archive (corrupt archive or zip bomb)" for the first record claiming more bytes than it
// stores (stored) or than its compressed bytes can inflate to (deflate expands at most 1032:1).
// Archives or entries that miniz refuses anyway are left to it: the guard then returns without error.
// Reads `archive` (borrowed for the call) and nothing else; thread-safe when its read() is.
void CheckClaimedRecordSizes(const caffe2::serialize::ReadAdapterInterface& archive, const std::string& what);

}  // namespace stwam
