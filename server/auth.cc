#include "server/auth.h"

#include <fstream>
#include <sstream>

namespace stwam::server {

bool ConstantTimeEquals(std::string_view a, std::string_view b) {
  // Touch every byte of the longer input; the length difference is folded into the result.
  const size_t n = a.size() > b.size() ? a.size() : b.size();
  unsigned char diff = a.size() == b.size() ? 0 : 1;
  for (size_t i = 0; i < n; ++i) {
    const unsigned char x = i < a.size() ? static_cast<unsigned char>(a[i]) : 0;
    const unsigned char y = i < b.size() ? static_cast<unsigned char>(b[i]) : 0;
    diff |= static_cast<unsigned char>(x ^ y);
  }
  return diff == 0;
}

absl::StatusOr<TokenAuthenticator> TokenAuthenticator::FromFile(const std::string& path) {
  std::ifstream in(path);
  if (!in) return absl::NotFoundError("cannot read auth token file '" + path + "'");
  std::string line;
  std::getline(in, line);
  const auto first = line.find_first_not_of(" \t\r\n");
  if (first == std::string::npos) return absl::InvalidArgumentError("auth token file '" + path + "' is empty");
  const auto last = line.find_last_not_of(" \t\r\n");
  return TokenAuthenticator(line.substr(first, last - first + 1));
}

absl::Status TokenAuthenticator::Check(std::optional<std::string_view> authorization) const {
  if (!enabled()) return absl::OkStatus();
  if (!authorization) return absl::UnauthenticatedError("missing 'authorization: Bearer <token>' metadata");
  constexpr std::string_view kScheme = "Bearer ";
  std::string_view v = *authorization;
  if (v.size() < kScheme.size() || v.substr(0, kScheme.size()) != kScheme) {
    return absl::UnauthenticatedError("the 'authorization' metadata is not of the form 'Bearer <token>'");
  }
  if (!ConstantTimeEquals(v.substr(kScheme.size()), token_)) {
    return absl::UnauthenticatedError("invalid bearer token");
  }
  return absl::OkStatus();
}

}  // namespace stwam::server
