// stwam-config: writes a preset's config.json (model/config.h) to stdout, so that tools outside
// this build (scripts/bench-official.py --config) construct the same model as `--preset=NAME`.
//
//   stwam-config --preset=paper-libero > paper-libero.json
#include <cstdio>
#include <iostream>
#include <stdexcept>
#include <string>

#include "model/config.h"

namespace {

[[noreturn]] void Usage(const std::string& error) {
  if (!error.empty()) std::cerr << "stwam-config: " << error << "\n\n";
  std::string names;
  for (const auto& n : stwam::PresetNames()) names += (names.empty() ? "" : ", ") + n;
  std::cerr << "usage: stwam-config --preset=NAME\n"
               "writes the preset's config.json to stdout; presets: "
            << names << "\n";
  std::exit(error.empty() ? 0 : 2);
}

}  // namespace

int main(int argc, char** argv) {
  std::string preset;
  for (int i = 1; i < argc; ++i) {
    const std::string arg = argv[i];
    if (arg == "--help" || arg == "-h") Usage("");
    if (arg.rfind("--preset=", 0) != 0) Usage("unexpected argument " + arg);
    preset = arg.substr(9);
  }
  if (preset.empty()) Usage("--preset=NAME is required");
  try {
    const stwam::ModelConfig config = stwam::PresetConfig(preset);
    config.Validate();
    std::cout << stwam::ConfigToJson(config) << "\n";
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "stwam-config: %s\n", e.what());
    return 1;
  }
}
