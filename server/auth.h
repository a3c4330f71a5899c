// Bearer-token authentication: `authorization: Bearer <token>` request metadata, compared in
// constant time. Each token names an identity; sessions belong to the identity that created them
// (see SessionStore). Health and reflection services stay open (probes carry no token).
#pragma once

#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"

namespace stwam::server {

// Equal contents, in time that depends only on the lengths.
bool ConstantTimeEquals(std::string_view a, std::string_view b);

// Thread-safe (immutable after construction).
class TokenAuthenticator {
 public:
  struct Credential {
    std::string identity;
    std::string token;
  };

  // No credentials: authentication disabled, every call passes as the anonymous identity "".
  TokenAuthenticator() = default;
  // One token, identity "default".
  explicit TokenAuthenticator(std::string token);
  // Several identities. INVALID_ARGUMENT for an empty token or identity, or a token or identity
  // given twice.
  static absl::StatusOr<TokenAuthenticator> FromCredentials(std::vector<Credential> credentials);

  // Reads credentials from `path`: one per line, either `TOKEN` (identity "default" for a file of one
  // line, else "token<line number>") or `IDENTITY TOKEN`; blank lines and lines starting with '#'
  // are skipped; surrounding whitespace is removed. Errors: unreadable file (NOT_FOUND), no token,
  // a malformed line, duplicates (INVALID_ARGUMENT, naming the line).
  static absl::StatusOr<TokenAuthenticator> FromFile(const std::string& path);

  bool enabled() const { return !credentials_.empty(); }
  size_t size() const { return credentials_.size(); }
  // Identities whose token is shorter than `min_length` bytes (the server warns about them).
  std::vector<std::string> WeakIdentities(size_t min_length) const;

  // `authorization`: the metadata value, if the call carried one. Returns the caller's identity
  // ("" when authentication is disabled); UNAUTHENTICATED when missing, not a Bearer credential, or
  // no token matches. Every token is compared (no early exit), so the time taken does not reveal
  // which token or how much of one matched.
  absl::StatusOr<std::string> Authenticate(std::optional<std::string_view> authorization) const;
  // Authenticate without the identity.
  absl::Status Check(std::optional<std::string_view> authorization) const {
    return Authenticate(authorization).status();
  }

 private:
  std::vector<Credential> credentials_;
};

}  // namespace stwam::server
