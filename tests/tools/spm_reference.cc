// spm_reference: a torch-free helper that exposes the real sentencepiece library to the tests.
//
// The model library cannot link libsentencepiece (its bundled protobuf-lite clashes with the
// libprotobuf that LibTorch loads), so the native tokenizer is checked against this separate
// process instead.
//
//   spm_reference train <trainer args>      e.g. "--input=c.txt --model_prefix=m --vocab_size=300"
//   spm_reference encode <model> <hexfile>  one hex-encoded UTF-8 string per line -> ids per line
//   spm_reference info <model>              vocab size and special ids
//   spm_reference libs                      the shared objects mapped into this process
//
// Subcommands, not abseil flags (common/flags.h): `train` hands its arguments, which look like flags,
// to sentencepiece's own trainer, and the tests are its only callers.
#include <sentencepiece_processor.h>
#include <sentencepiece_trainer.h>

#include <cstdio>
#include <fstream>
#include <iostream>
#include <set>
#include <string>
#include <vector>

namespace {

int Fail(const std::string& message) {
  std::cerr << "spm_reference: " << message << "\n";
  return 1;
}

bool DecodeHex(const std::string& hex, std::string* out) {
  if (hex.size() % 2 != 0) return false;
  out->clear();
  for (size_t i = 0; i < hex.size(); i += 2) {
    int value = 0;
    for (size_t k = i; k < i + 2; ++k) {
      const char c = hex[k];
      int digit;
      if (c >= '0' && c <= '9') {
        digit = c - '0';
      } else if (c >= 'a' && c <= 'f') {
        digit = c - 'a' + 10;
      } else if (c >= 'A' && c <= 'F') {
        digit = c - 'A' + 10;
      } else {
        return false;
      }
      value = value * 16 + digit;
    }
    out->push_back(static_cast<char>(value));
  }
  return true;
}

int Train(const std::string& args) {
  const auto status = sentencepiece::SentencePieceTrainer::Train(args);
  if (!status.ok()) return Fail("training failed: " + status.ToString());
  return 0;
}

int Encode(const std::string& model, const std::string& hex_file) {
  sentencepiece::SentencePieceProcessor processor;
  const auto status = processor.Load(model);
  if (!status.ok()) return Fail("cannot load " + model + ": " + status.ToString());
  std::ifstream in(hex_file);
  if (!in) return Fail("cannot open " + hex_file);
  std::string line, text;
  while (std::getline(in, line)) {
    if (!DecodeHex(line, &text)) return Fail("bad hex line: " + line);
    std::vector<int> ids;
    const auto encoded = processor.Encode(text, &ids);
    if (!encoded.ok()) return Fail("encode failed: " + encoded.ToString());
    for (size_t i = 0; i < ids.size(); ++i) std::cout << (i ? " " : "") << ids[i];
    std::cout << "\n";
  }
  return 0;
}

int Info(const std::string& model) {
  sentencepiece::SentencePieceProcessor processor;
  const auto status = processor.Load(model);
  if (!status.ok()) return Fail("cannot load " + model + ": " + status.ToString());
  std::cout << "vocab_size " << processor.GetPieceSize() << "\n"
            << "unk_id " << processor.unk_id() << "\n"
            << "bos_id " << processor.bos_id() << "\n"
            << "eos_id " << processor.eos_id() << "\n"
            << "pad_id " << processor.pad_id() << "\n";
  return 0;
}

// Prints each distinct file mapped into this process, so a test can prove that neither LibTorch
// nor a shared libprotobuf is loaded next to libsentencepiece.
int Libs() {
  std::ifstream maps("/proc/self/maps");
  if (!maps) return Fail("cannot read /proc/self/maps");
  std::set<std::string> files;
  std::string line;
  while (std::getline(maps, line)) {
    const auto slash = line.find('/');
    if (slash != std::string::npos) files.insert(line.substr(slash));
  }
  for (const auto& f : files) std::cout << f << "\n";
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  const std::vector<std::string> args(argv + 1, argv + argc);
  if (args.size() == 2 && args[0] == "train") return Train(args[1]);
  if (args.size() == 3 && args[0] == "encode") return Encode(args[1], args[2]);
  if (args.size() == 2 && args[0] == "info") return Info(args[1]);
  if (args.size() == 1 && args[0] == "libs") return Libs();
  return Fail("usage: spm_reference train <args> | encode <model> <hexfile> | info <model> | libs");
}
