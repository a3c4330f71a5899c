#include "common/file_util.h"

#include <fstream>
#include <sstream>

namespace stwam {

bool ReadFile(const std::string& path, std::string* out) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return false;
  std::ostringstream bytes;
  bytes << in.rdbuf();
  if (in.bad()) return false;
  *out = bytes.str();
  return true;
}

}  // namespace stwam
