#include "server/auth.h"

#include <fstream>
#include <set>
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

namespace {

std::string_view Trim(std::string_view s) {
  const auto first = s.find_first_not_of(" \t\r\n");
  if (first == std::string_view::npos) return {};
  const auto last = s.find_last_not_of(" \t\r\n");
  return s.substr(first, last - first + 1);
}

}  // namespace

TokenAuthenticator::TokenAuthenticator(std::string token) {
  if (!token.empty()) credentials_.push_back({"default", std::move(token)});
}

absl::StatusOr<TokenAuthenticator> TokenAuthenticator::FromCredentials(std::vector<Credential> credentials) {
  std::set<std::string> identities, tokens;
  for (size_t i = 0; i < credentials.size(); ++i) {
    const Credential& c = credentials[i];
    const std::string where = "credential " + std::to_string(i + 1);
    if (c.identity.empty()) return absl::InvalidArgumentError(where + " has an empty identity");
    if (c.token.empty()) return absl::InvalidArgumentError(where + " ('" + c.identity + "') has an empty token");
    if (!identities.insert(c.identity).second) {
      return absl::InvalidArgumentError(where + ": identity '" + c.identity + "' is given twice");
    }
    // Two identities with one token could not be told apart.
    if (!tokens.insert(c.token).second) {
      return absl::InvalidArgumentError(where + " ('" + c.identity + "') repeats the token of another identity");
    }
  }
  TokenAuthenticator a;
  a.credentials_ = std::move(credentials);
  return a;
}

absl::StatusOr<TokenAuthenticator> TokenAuthenticator::FromFile(const std::string& path) {
  std::ifstream in(path);
  if (!in) return absl::NotFoundError("cannot read auth token file '" + path + "'");
  struct Line {
    int number;
    std::string identity, token;
  };
  std::vector<Line> lines;
  std::string raw;
  for (int number = 1; std::getline(in, raw); ++number) {
    const std::string_view line = Trim(raw);
    if (line.empty() || line[0] == '#') continue;
    const auto space = line.find_first_of(" \t");
    if (space == std::string_view::npos) {
      lines.push_back({number, "", std::string(line)});
      continue;
    }
    const std::string_view token = Trim(line.substr(space));
    if (token.find_first_of(" \t") != std::string_view::npos) {
      return absl::InvalidArgumentError("auth token file '" + path + "' line " + std::to_string(number) +
                                        ": expected 'TOKEN' or 'IDENTITY TOKEN', found more fields");
    }
    lines.push_back({number, std::string(line.substr(0, space)), std::string(token)});
  }
  if (lines.empty()) return absl::InvalidArgumentError("auth token file '" + path + "' holds no token");
  std::vector<Credential> credentials;
  for (const Line& l : lines) {
    std::string identity = l.identity;
    if (identity.empty()) identity = lines.size() == 1 ? "default" : "token" + std::to_string(l.number);
    credentials.push_back({std::move(identity), l.token});
  }
  auto a = FromCredentials(std::move(credentials));
  if (!a.ok())
    return absl::InvalidArgumentError("auth token file '" + path + "': " + std::string(a.status().message()));
  return a;
}

std::vector<std::string> TokenAuthenticator::WeakIdentities(size_t min_length) const {
  std::vector<std::string> weak;
  for (const Credential& c : credentials_) {
    if (c.token.size() < min_length) weak.push_back(c.identity);
  }
  return weak;
}

absl::StatusOr<std::string> TokenAuthenticator::Authenticate(std::optional<std::string_view> authorization) const {
  if (!enabled()) return std::string();
  if (!authorization) return absl::UnauthenticatedError("missing 'authorization: Bearer <token>' metadata");
  constexpr std::string_view kScheme = "Bearer ";
  std::string_view v = *authorization;
  if (v.size() < kScheme.size() || v.substr(0, kScheme.size()) != kScheme) {
    return absl::UnauthenticatedError("the 'authorization' metadata is not of the form 'Bearer <token>'");
  }
  const std::string_view presented = v.substr(kScheme.size());
  const Credential* match = nullptr;
  for (const Credential& c : credentials_) {
    // No early exit: every token is compared whatever matched before.
    if (ConstantTimeEquals(presented, c.token)) match = &c;
  }
  if (!match) return absl::UnauthenticatedError("invalid bearer token");
  return match->identity;
}

}  // namespace stwam::server
