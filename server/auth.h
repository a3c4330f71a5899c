// Bearer-token authentication: `authorization: Bearer <token>` request metadata, compared in
// constant time. Health and reflection services stay open (probes carry no token).
#pragma once

#include <optional>
#include <string>
#include <string_view>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace stwam::server {

// Equal contents, in time that depends only on the lengths.
bool ConstantTimeEquals(std::string_view a, std::string_view b);

class TokenAuthenticator {
 public:
  // Empty token: authentication disabled, every call passes.
  explicit TokenAuthenticator(std::string token = "") : token_(std::move(token)) {}

  // Reads the token from the first line of `path` (surrounding whitespace removed). Errors: the
  // file cannot be read, or it holds no token.
  static absl::StatusOr<TokenAuthenticator> FromFile(const std::string& path);

  bool enabled() const { return !token_.empty(); }

  // `authorization`: the metadata value, if the call carried one. UNAUTHENTICATED when missing,
  // not a Bearer credential, or a different token.
  absl::Status Check(std::optional<std::string_view> authorization) const;

 private:
  std::string token_;
};

}  // namespace stwam::server
