// spdlog set-up for the server binaries: human-readable text or one JSON object per line.
#pragma once

#include <string>

#include "absl/status/status.h"

namespace stwam::server {

// `format`: "text" or "json"; `level`: trace, debug, info, warn, error. Replaces the default
// logger (stderr). INVALID_ARGUMENT for unknown values.
absl::Status ConfigureLogging(const std::string& format, const std::string& level);

// `s` as the body of a JSON string (quotes, backslashes and control characters escaped).
std::string JsonEscape(const std::string& s);

}  // namespace stwam::server
