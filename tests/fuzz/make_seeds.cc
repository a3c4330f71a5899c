// Writes the seed corpora of the fuzzers into <dir>/<target>/ (tests/fuzz/corpus). Run once by hand
// after changing a fuzzer's input format (README.md); the output is deterministic.
//   stwam_fuzz_make_seeds tests/fuzz/corpus
// One positional argument and no flags, so it has no flag parsing (common/flags.h) and no --help.
#include <caffe2/serialize/inline_container.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <fstream>
#include <limits>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include "client/piper/piper_protocol.h"
#include "common/file_util.h"
#include "fuzz/checkpoint_storages.h"
#include "fuzz/observation_config.h"
#include "model/io/checkpoint.h"
#include "model/io/safetensors.h"
#include "stwam/v1/policy.pb.h"

namespace stwam::fuzz {
namespace {

std::string g_root;

void Write(const std::string& target, const std::string& name, const std::string& bytes) {
  const std::string dir = g_root + "/" + target;
  mkdir(dir.c_str(), 0755);
  const std::string path = dir + "/" + name;
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  if (!out) throw std::runtime_error("cannot write " + path);
  std::printf("%-60s %6zu bytes\n", path.c_str(), bytes.size());
}

// ---- observation / policy_service: selector byte + PushFramesRequest ----

// A smooth picture, with a little deterministic noise unless `smooth` (noise makes PNG seeds large).
cv::Mat Picture(int w, int h, int seed, int type = CV_8UC3, bool smooth = false) {
  cv::Mat m(h, w, CV_8UC3);
  uint32_t r = 12345u + static_cast<uint32_t>(seed) * 7919u;
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      r = r * 1664525u + 1013904223u;
      const int noise = smooth ? 0 : static_cast<int>(r >> 28) - 8;
      auto& px = m.at<cv::Vec3b>(y, x);
      px[0] = cv::saturate_cast<uint8_t>(x * 255 / w + noise);
      px[1] = cv::saturate_cast<uint8_t>(y * 255 / h + noise);
      px[2] = cv::saturate_cast<uint8_t>(128 + 100 * std::sin((x + y + seed) * 0.3) + noise);
    }
  }
  if (type == CV_8UC1) cv::cvtColor(m, m, cv::COLOR_BGR2GRAY);
  if (type == CV_8UC4) cv::cvtColor(m, m, cv::COLOR_BGR2BGRA);
  if (type == CV_16UC3) m.convertTo(m, CV_16UC3, 257.0);
  return m;
}

std::string Encode(const cv::Mat& m, const char* ext, std::vector<int> params = {}) {
  std::vector<uint8_t> buf;
  if (!cv::imencode(ext, m, buf, params)) throw std::runtime_error(std::string("imencode ") + ext);
  return std::string(buf.begin(), buf.end());
}

void AddImage(v1::Observation* obs, const CameraConfig& cam, v1::ImageEncoding enc, const std::string& data) {
  auto* img = obs->add_images();
  img->set_camera(cam.name);
  img->set_encoding(enc);
  img->set_width(cam.width);
  img->set_height(cam.height);
  img->set_data(data);
}

std::string Raw(const CameraConfig& cam, int seed) {
  cv::Mat m = Picture(cam.width, cam.height, seed);
  return std::string(reinterpret_cast<const char*>(m.data), m.total() * 3);
}

void AddState(v1::Observation* obs, int n, float base) {
  for (int i = 0; i < n; ++i) obs->add_state(base + 0.25f * static_cast<float>(i) - 1.0f);
}

void Observation(const std::string& name, uint8_t selector, const v1::PushFramesRequest& req) {
  std::string bytes(1, static_cast<char>(selector));
  bytes += req.SerializeAsString();
  Write("observation", name, bytes);
}

void ObservationSeeds() {
  const ModelConfig tiny = ObservationLayout(0), small = ObservationLayout(1);
  const auto& front = tiny.cameras[0];
  const auto& wrist = tiny.cameras[1];
  {  // A query: JPEG both cameras, state, noise seed.
    v1::PushFramesRequest req;
    auto* obs = req.add_frames();
    obs->set_step(5);
    AddImage(obs, front, v1::JPEG,
             Encode(Picture(front.width, front.height, 1), ".jpg", {cv::IMWRITE_JPEG_QUALITY, 60}));
    AddImage(obs, wrist, v1::JPEG,
             Encode(Picture(wrist.width, wrist.height, 2), ".jpg", {cv::IMWRITE_JPEG_QUALITY, 40}));
    AddState(obs, tiny.state_dim, 0.5f);
    obs->set_noise_seed(7);
    Observation("tiny_jpeg_query", 0, req);
  }
  {  // History then query: PNG RGB, grayscale and RGBA.
    v1::PushFramesRequest req;
    auto* h0 = req.add_frames();
    h0->set_step(0);
    AddImage(h0, front, v1::PNG, Encode(Picture(front.width, front.height, 3, CV_8UC1, true), ".png"));
    AddImage(h0, wrist, v1::PNG, Encode(Picture(wrist.width, wrist.height, 4, CV_8UC4, true), ".png"));
    auto* q = req.add_frames();
    q->set_step(8);
    AddImage(q, wrist, v1::PNG,
             Encode(Picture(wrist.width, wrist.height, 5, CV_8UC3, true), ".png",
                    {cv::IMWRITE_PNG_STRATEGY, cv::IMWRITE_PNG_STRATEGY_FILTERED}));
    AddImage(q, front, v1::PNG,
             Encode(Picture(front.width, front.height, 6, CV_8UC3, true), ".png", {cv::IMWRITE_PNG_COMPRESSION, 9}));
    AddState(q, tiny.state_dim, 0.0f);
    Observation("tiny_png_history", 2, req);
  }
  {  // Progressive JPEG, restart markers, optimized Huffman tables, separate quality tables, grayscale.
    v1::PushFramesRequest req;
    auto* h = req.add_frames();
    h->set_step(1);
    AddImage(h, front, v1::JPEG,
             Encode(Picture(front.width, front.height, 7), ".jpg",
                    {cv::IMWRITE_JPEG_PROGRESSIVE, 1, cv::IMWRITE_JPEG_QUALITY, 50}));
    AddImage(h, wrist, v1::JPEG,
             Encode(Picture(wrist.width, wrist.height, 8), ".jpg",
                    {cv::IMWRITE_JPEG_RST_INTERVAL, 2, cv::IMWRITE_JPEG_QUALITY, 50}));
    auto* q = req.add_frames();
    q->set_step(2);
    AddImage(
        q, front, v1::JPEG,
        Encode(Picture(front.width, front.height, 9), ".jpg",
               {cv::IMWRITE_JPEG_OPTIMIZE, 1, cv::IMWRITE_JPEG_LUMA_QUALITY, 30, cv::IMWRITE_JPEG_CHROMA_QUALITY, 80}));
    AddImage(q, wrist, v1::JPEG,
             Encode(Picture(wrist.width, wrist.height, 10, CV_8UC1), ".jpg", {cv::IMWRITE_JPEG_QUALITY, 50}));
    AddState(q, tiny.state_dim, 2.0f);
    Observation("tiny_jpeg_variants", 0, req);
  }
  {  // Small layout: RAW for all three cameras (two rotated).
    v1::PushFramesRequest req;
    auto* q = req.add_frames();
    q->set_step(3);
    for (size_t i = 0; i < small.cameras.size(); ++i)
      AddImage(q, small.cameras[i], v1::RAW_RGB8, Raw(small.cameras[i], 20 + static_cast<int>(i)));
    AddState(q, small.state_dim, 1.0f);
    Observation("small_raw_query", 1, req);
  }
  {  // Small layout: mixed encodings (16-bit PNG too), cameras out of order, a history frame without state.
    v1::PushFramesRequest req;
    auto* h = req.add_frames();
    h->set_step(10);
    AddImage(h, small.cameras[2], v1::PNG, Encode(Picture(6, 8, 30), ".png"));
    AddImage(h, small.cameras[0], v1::JPEG, Encode(Picture(16, 12, 31), ".jpg", {cv::IMWRITE_JPEG_QUALITY, 70}));
    AddImage(h, small.cameras[1], v1::RAW_RGB8, Raw(small.cameras[1], 32));
    auto* q = req.add_frames();
    q->set_step(11);
    AddImage(q, small.cameras[1], v1::PNG, Encode(Picture(16, 12, 33, CV_16UC3), ".png"));  // 16-bit.
    AddImage(q, small.cameras[0], v1::RAW_RGB8, Raw(small.cameras[0], 34));
    AddImage(q, small.cameras[2], v1::JPEG, Encode(Picture(6, 8, 35), ".jpg"));
    AddState(q, small.state_dim, -3.0f);
    q->set_noise_seed(1234567890123ull);
    Observation("small_mixed_history", 3, req);
  }
  {  // Invalid on purpose: unknown and duplicate cameras, wrong sizes, bad state, bad step.
    v1::PushFramesRequest req;
    auto* a = req.add_frames();
    a->set_step(-1);
    AddImage(a, small.cameras[0], v1::RAW_RGB8, Raw(small.cameras[0], 40));
    auto* b = req.add_frames();
    CameraConfig other = small.cameras[0];
    other.name = "elbow";
    AddImage(b, other, v1::RAW_RGB8, Raw(other, 41));
    AddImage(b, small.cameras[0], v1::RAW_RGB8, Raw(small.cameras[0], 42));
    AddImage(b, small.cameras[0], v1::RAW_RGB8, Raw(small.cameras[0], 43));
    auto* c = req.add_frames();
    AddImage(c, small.cameras[2], v1::PNG, Encode(Picture(7, 8, 44), ".png"));
    AddImage(c, small.cameras[1], v1::IMAGE_ENCODING_UNSPECIFIED, "x");
    AddState(c, small.state_dim, 0.0f);
    c->set_state(3, std::numeric_limits<float>::quiet_NaN());
    Observation("small_invalid", 1, req);
  }
}

// ---- safetensors: whole files ----

std::string ReadSeed(const std::string& path) {
  std::string bytes;
  if (!ReadFile(path, &bytes)) throw std::runtime_error("cannot read " + path);
  return bytes;
}

void SafetensorsSeeds() {
  const std::string tmp = "/tmp/stwam-make-seeds-" + std::to_string(getpid()) + ".safetensors";
  auto opts = [](torch::ScalarType t) { return torch::TensorOptions().dtype(t); };
  {
    TensorMap m;
    m["blocks.0.attn.q.weight"] = torch::arange(6, opts(torch::kFloat32)).reshape({2, 3});
    m["blocks.0.attn.q.bias"] = torch::arange(4, opts(torch::kFloat16));
    m["blocks.0.norm.weight"] = torch::ones({2, 2}, opts(torch::kBFloat16));
    m["step"] = torch::tensor(int64_t{1000});
    m["empty"] = torch::empty({0, 3}, opts(torch::kInt8));
    m["mask"] = torch::tensor({true, false, true});
    m["bytes"] = torch::arange(4, opts(torch::kUInt8)).reshape({1, 2, 2});
    m["f64"] = torch::tensor({1.5}, opts(torch::kFloat64));
    m["i32"] = torch::tensor({-7, 9}, opts(torch::kInt32));
    m["i16"] = torch::tensor({-300}, opts(torch::kInt16));
    WriteSafetensors(tmp, m, {{"format", "pt"}, {"note", "fuzz seed"}});
    Write("safetensors", "all_dtypes", ReadSeed(tmp));
  }
  {
    TensorMap m;
    m["w"] = torch::arange(8, opts(torch::kFloat32));
    WriteSafetensors(tmp, m);
    Write("safetensors", "one_tensor", ReadSeed(tmp));
  }
  {  // Hand-made: metadata with a non-string value, tensors out of order, unpadded header.
    const std::string header =
        R"({"__metadata__":{"a":"b","n":[1,{"x":null}]},"z":{"dtype":"U8","shape":[2],"data_offsets":[4,6]},)"
        R"("a":{"dtype":"I16","shape":[2,1],"data_offsets":[0,4]}})";
    std::string bytes(8, '\0');
    for (int i = 0; i < 8; ++i) bytes[i] = static_cast<char>((header.size() >> (8 * i)) & 0xff);
    bytes += header;
    bytes += std::string("\x01\x02\x03\x04\x05\x06", 6);
    Write("safetensors", "handmade", bytes);
  }
  std::remove(tmp.c_str());
}

// ---- checkpoint: selector 0 + archive, or selector 1 + data.pkl ----

std::string PickleOf(const std::string& archive) {
  std::istringstream in(archive);
  caffe2::serialize::PyTorchStreamReader reader(&in);
  auto [ptr, size] = reader.getRecord("data.pkl");
  return std::string(static_cast<const char*>(ptr.get()), size);
}

// A payload whose storages, in order of first use, have exactly kStorageSizes bytes, so its pickle
// also parses against the records checkpoint_fuzz packs.
PickleValue StoragePayload() {
  auto opts = [](torch::ScalarType t) { return torch::TensorOptions().dtype(t); };
  const torch::Tensor s0 = torch::arange(16, opts(torch::kFloat32));
  const torch::Tensor s1 = torch::arange(32, opts(torch::kInt64));
  const torch::Tensor s2 = torch::tensor(42, opts(torch::kInt32));  // 0-dim.
  const torch::Tensor s3 = torch::empty({0}, opts(torch::kFloat32));
  const torch::Tensor s4 = torch::zeros({512}, opts(torch::kBFloat16));
  const torch::Tensor s5 = torch::tensor({0.5, -2.0, 1e300}, opts(torch::kFloat64));
  const torch::Tensor s6 = torch::zeros({1}, opts(torch::kComplexFloat));
  const torch::Tensor s7 = torch::tensor({true, false});
  PickleValue mot = PickleValue::Dict(true);
  mot.Set("blocks.0.self_attn.q.weight", PickleValue::Tensor(s0.reshape({4, 4})));
  mot.Set("blocks.0.self_attn.q.bias", PickleValue::Tensor(s0.as_strided({2, 3}, {4, 1}, 8)));  // A view.
  mot.Set("blocks.0.ffn.0.weight", PickleValue::Tensor(s1.reshape({8, 4})));
  PickleValue nested = PickleValue::Dict(true);
  nested.Set("scale", PickleValue::Tensor(s2));
  nested.Set("empty", PickleValue::Tensor(s3));
  mot.Set("head", nested);
  PickleValue proprio = PickleValue::Dict(true);
  proprio.Set("proj.weight", PickleValue::Tensor(s4.as_strided({4, 8}, {0, 2}, 3)));  // Stride 0.
  proprio.Set("proj.bias", PickleValue::Tensor(s5));
  PickleValue semantic = PickleValue::Dict(false);
  semantic.Set("c", PickleValue::Tensor(s6));
  semantic.Set("m", PickleValue::Tensor(s7));
  PickleValue loss = PickleValue::Dict(false);
  loss.Set("weights", PickleValue::List({PickleValue::Double(1.5), PickleValue::Int(-3), PickleValue()}));
  loss.Set("pair", PickleValue::Tuple({PickleValue::Bool(true), PickleValue::String("ü"),
                                       PickleValue::Tuple({PickleValue::Int(int64_t{1} << 40)})}));
  PickleValue root = PickleValue::Dict(false);
  root.Set("mot", mot);
  root.Set("step", PickleValue::Int(70000));
  root.Set("torch_dtype", PickleValue::String("torch.bfloat16"));
  root.Set("loss_config", loss);
  root.Set("proprio_encoder", proprio);
  root.Set("semantic_history_encoder", semantic);
  PickleValue ints = PickleValue::Dict(false);
  ints.Set(PickleValue::Int(-5), PickleValue::Int(INT64_MIN));
  ints.Set(PickleValue::Int(300), PickleValue::Double(-0.0));
  root.Set("int_keys", ints);
  return root;
}

// A hand-written protocol-4 style pickle with the opcodes Python emits that the writer does not:
// FRAME, MEMOIZE, STACK_GLOBAL, SHORT_BINUNICODE, BINUNICODE8, NEWOBJ, BUILD, _rebuild_parameter,
// LONG4, BINSTRING, SHORT_BINSTRING, DICT, LIST, POP, POP_MARK, DUP, LONG_BINPUT / LONG_BINGET.
std::string HandPickle() {
  std::string p;
  auto op = [&](int c) { p.push_back(static_cast<char>(c)); };
  auto le = [&](uint64_t v, int n) {
    for (int i = 0; i < n; ++i) p.push_back(static_cast<char>((v >> (8 * i)) & 0xff));
  };
  auto sstr = [&](const std::string& s) {  // SHORT_BINUNICODE + MEMOIZE
    op(0x8c);
    le(s.size(), 1);
    p += s;
    op(0x94);
  };
  op(0x80), le(4, 1);
  op(0x95), le(0, 8);  // FRAME (length is informational).
  op('}'), op(0x94);   // root dict, memo 0
  op('(');             // MARK for SETITEMS
  sstr("mot");
  sstr("collections"), sstr("OrderedDict"), op(0x93), op(0x94);  // STACK_GLOBAL
  op(')'), op(0x81), op(0x94);                                   // NEWOBJ -> OrderedDict
  op('(');
  sstr("w");
  sstr("torch._utils"), sstr("_rebuild_parameter"), op(0x93), op(0x94);
  sstr("torch._utils"), sstr("_rebuild_tensor_v2"), op(0x93), op(0x94);
  op('(');  // _rebuild_tensor_v2's arguments
  op('(');  // the persistent id
  sstr("storage");
  sstr("torch"), sstr("FloatStorage"), op(0x93), op(0x94);
  sstr("0"), sstr("cpu");
  op('K'), le(16, 1);
  op('t'), op(0x94), op('Q');  // persistent id -> storage 0 (64 bytes)
  op('K'), le(0, 1);
  op('K'), le(4, 1), op('K'), le(4, 1), op(0x86), op(0x94);  // size (4, 4)
  op('K'), le(4, 1), op('K'), le(1, 1), op(0x86), op(0x94);  // stride (4, 1)
  op(0x89);
  sstr("collections"), sstr("OrderedDict"), op(0x93), op(')'), op('R');
  op('t'), op(0x94), op('R'), op(0x94);                      // _rebuild_tensor_v2(...)
  op(0x88), op('}'), op(0x87), op(0x94), op('R'), op(0x94);  // _rebuild_parameter(t, True, {})
  op('u');
  op('}'), op('b');  // BUILD with an (empty) _metadata state
  sstr("big");
  op(0x8b), le(5, 4), le(0x0102030405ull, 5);  // LONG4
  sstr("old");
  op('T'), le(3, 4), p += "abc";  // BINSTRING
  sstr("short");
  op('U'), le(2, 1), p += "hi";  // SHORT_BINSTRING
  sstr("wide");
  op(0x8d), le(3, 8), p += "xyz";  // BINUNICODE8
  sstr("list");
  op('('), op('K'), le(1, 1), op('J'), le(static_cast<uint32_t>(-2), 4), op('l');  // LIST
  op('2'), op('r'), le(300, 4), op('0');                                           // DUP, LONG_BINPUT, POP
  op('K'), le(7, 1), op('a');                                                      // APPEND
  sstr("dict");
  op('('), op('M'), le(500, 2), op('N'), op('d');  // DICT {500: None}
  op('('), op('K'), le(9, 1), op('1');             // MARK, POP_MARK
  sstr("again");
  op('j'), le(300, 4);  // LONG_BINGET
  sstr("float");
  op('G');
  for (int i = 7; i >= 0; --i) p.push_back(static_cast<char>((0x400921fb54442d18ull >> (8 * i)) & 0xff));
  op('u');
  op('.');
  return p;
}

void CheckpointSeeds() {
  const PickleValue root = StoragePayload();
  const std::string archive = SerializeTorchCheckpoint(root, "seed");
  // The storages must line up with kStorageSizes for the pickle-only seeds.
  std::istringstream in(archive);
  caffe2::serialize::PyTorchStreamReader reader(&in);
  for (size_t i = 0; i < kNumStorages; ++i) {
    auto [ptr, size] = reader.getRecord("data/" + std::to_string(i));
    if (size != kStorageSizes[i]) throw std::runtime_error("storage " + std::to_string(i) + " has the wrong size");
  }
  Write("checkpoint", "archive_state_dicts", std::string(1, '\0') + archive);
  Write("checkpoint", "pickle_state_dicts", std::string(1, '\1') + PickleOf(archive));
  Write("checkpoint", "pickle_protocol4", std::string(1, '\1') + HandPickle());
  // An archive with only non-tensor entries (no storage records).
  PickleValue small = PickleValue::Dict(false);
  small.Set("step", PickleValue::Int(1));
  small.Set("dino_future_mode", PickleValue::String("latent"));
  small.Set("semantic_history_config", PickleValue());
  Write("checkpoint", "archive_no_tensors", std::string(1, '\0') + SerializeTorchCheckpoint(small, "seed"));
  // The pickle-only seeds must parse (a typo in HandPickle would make a shallow seed).
  for (const std::string& name : {"pickle_state_dicts", "pickle_protocol4"}) {
    const std::string seed = ReadSeed(g_root + "/checkpoint/" + name);
    std::string packed;
    {
      caffe2::serialize::PyTorchStreamWriter writer([&packed](const void* d, size_t n) {
        packed.append(static_cast<const char*>(d), n);
        return n;
      });
      writer.writeRecord("data.pkl", seed.data() + 1, seed.size() - 1);
      for (size_t i = 0; i < kNumStorages; ++i) {
        const std::string bytes = StorageBytes(i);
        writer.writeRecord("data/" + std::to_string(i), bytes.data(), bytes.size());
      }
      writer.writeEndOfFile();
    }
    (void)ParseTorchCheckpoint(packed, name);
  }
}

// ---- piper_protocol: 11-byte frames (id BE16, len, 8 data bytes) ----

void AddFrame(std::string* out, const piper::CanFrame& f) {
  out->push_back(static_cast<char>(f.id >> 8));
  out->push_back(static_cast<char>(f.id & 0xff));
  out->push_back(static_cast<char>(f.len));
  for (uint8_t b : f.data) out->push_back(static_cast<char>(b));
}

void PiperSeeds() {
  using namespace piper;
  std::string commands, feedback;
  AddFrame(&commands, EncodeMotorEnable({kAllMotors, true}));
  AddFrame(&commands, EncodeMotorEnable({3, false}));
  MotionControl mc;
  mc.install_pos = 0x01;
  AddFrame(&commands, EncodeMotionControl(mc));
  for (const auto& f : EncodeJointTargets({0.1, 1.2, -1.0, 0.5, -0.3, 2.0})) AddFrame(&commands, f);
  for (const auto& f : EncodeEndPose(kIdEndPoseXY, {0.2, -0.1, 0.3, 3.1, -0.2, 1.0})) AddFrame(&commands, f);
  AddFrame(&commands, EncodeGripperCommand({0.035, 1000, 0x01, false}));
  AddFrame(&commands, EncodeGripperCommand({0.0, 0, 0x03, true}));
  AddFrame(&commands, EncodeEmergency(EmergencyAction::kStop));
  AddFrame(&commands, EncodeEmergency(EmergencyAction::kReset));
  Write("piper_protocol", "commands", commands);

  ArmStatus s;
  s.arm_status = kArmCollision;
  s.err_code = 0x0201;
  AddFrame(&feedback, EncodeArmStatus(s));
  AddFrame(&feedback, EncodeArmStatus({}));
  for (const auto& f : EncodeJointFeedback({-2.6, 3.1, -2.9, 1.7, -1.2, 2.09})) AddFrame(&feedback, f);
  for (const auto& f : EncodeEndPose(kIdEndPoseFeedbackXY, {-0.5, 0.5, 0.0, -3.1, 0.0, 0.1})) AddFrame(&feedback, f);
  AddFrame(&feedback, EncodeGripperFeedback({0.07, -1200, 0xC0}));
  for (int m = 1; m <= 6; ++m) {
    AddFrame(&feedback, EncodeMotorHighSpeed({m, -1.5 * m, 0.25 * m, -100000 * m}));
    AddFrame(&feedback, EncodeMotorLowSpeed({m, 240, static_cast<int16_t>(30 + m), static_cast<int8_t>(-m), 0x40,
                                             static_cast<uint16_t>(1000 * m)}));
  }
  Write("piper_protocol", "feedback", feedback);

  std::string odd;  // Short frames, foreign ids, out-of-range enumerations.
  CanFrame f = EncodeMotorEnable({1, true});
  f.len = 2;
  AddFrame(&odd, f);
  f = EncodeArmStatus({});
  f.data[1] = 0x10;
  AddFrame(&odd, f);
  f.id = 0x7FF;
  AddFrame(&odd, f);
  Write("piper_protocol", "malformed", odd);
}

}  // namespace
}  // namespace stwam::fuzz

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: %s <corpus dir, e.g. tests/fuzz/corpus>\n", argv[0]);
    return 2;
  }
  stwam::fuzz::g_root = argv[1];
  mkdir(argv[1], 0755);
  stwam::fuzz::ObservationSeeds();
  stwam::fuzz::SafetensorsSeeds();
  stwam::fuzz::CheckpointSeeds();
  stwam::fuzz::PiperSeeds();
  return 0;
}
