#include "server/image_decoder.h"

#include <gtest/gtest.h>

#include <cmath>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "server/observation.h"

namespace stwam::server {
namespace {

ModelConfig TinyLayout() {
  ModelConfig c = PresetConfig("tiny");  // Two 48x64 cameras side by side: 96x64.
  return c;
}

// Camera image with pixel (r, c) = (r, c, r + c) in RGB.
std::string RawGradient(int w, int h) {
  std::string d(static_cast<size_t>(w) * h * 3, '\0');
  for (int r = 0; r < h; ++r)
    for (int c = 0; c < w; ++c) {
      size_t i = (static_cast<size_t>(r) * w + c) * 3;
      d[i] = static_cast<char>(r);
      d[i + 1] = static_cast<char>(c);
      d[i + 2] = static_cast<char>((r + c) & 255);
    }
  return d;
}

std::string Encode(const std::string& raw_rgb, int w, int h, const std::string& ext) {
  cv::Mat rgb(h, w, CV_8UC3, const_cast<char*>(raw_rgb.data())), bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  std::vector<unsigned char> buf;
  cv::imencode(ext, bgr, buf, ext == ".jpg" ? std::vector<int>{cv::IMWRITE_JPEG_QUALITY, 100} : std::vector<int>{});
  return std::string(buf.begin(), buf.end());
}

v1::CameraImage Image(const std::string& cam, v1::ImageEncoding enc, int w, int h, std::string data) {
  v1::CameraImage img;
  img.set_camera(cam);
  img.set_encoding(enc);
  img.set_width(w);
  img.set_height(h);
  img.set_data(std::move(data));
  return img;
}

google::protobuf::RepeatedPtrField<v1::CameraImage> Both(v1::ImageEncoding enc = v1::RAW_RGB8) {
  google::protobuf::RepeatedPtrField<v1::CameraImage> images;
  std::string raw = RawGradient(48, 64);
  std::string data = enc == v1::RAW_RGB8 ? raw : Encode(raw, 48, 64, enc == v1::PNG ? ".png" : ".jpg");
  *images.Add() = Image("front", enc, 48, 64, data);
  *images.Add() = Image("wrist", enc, 48, 64, data);
  return images;
}

float At(const std::vector<float>& chw, int ch, int y, int x, int w = 96, int h = 64) {
  return chw[static_cast<size_t>(ch) * w * h + static_cast<size_t>(y) * w + x];
}

float Px(int v) { return v / 127.5f - 1.0f; }

TEST(ImageAssembler, RawLayoutAndScaling) {
  ImageAssembler a(TinyLayout());
  std::vector<float> out;
  ASSERT_TRUE(a.Assemble(Both(), &out).ok());
  ASSERT_EQ(out.size(), 3u * 64 * 96);
  // front at x 0..47, wrist at x 48..95; pixel (r, c) = (r, c, r + c).
  EXPECT_FLOAT_EQ(At(out, 0, 10, 5), Px(10));
  EXPECT_FLOAT_EQ(At(out, 1, 10, 5), Px(5));
  EXPECT_FLOAT_EQ(At(out, 2, 10, 5), Px(15));
  EXPECT_FLOAT_EQ(At(out, 1, 10, 48 + 7), Px(7));
  EXPECT_FLOAT_EQ(At(out, 0, 63, 95), Px(63));
  EXPECT_FLOAT_EQ(At(out, 0, 0, 0), -1.0f);
}

TEST(ImageAssembler, Rotate180) {
  ModelConfig c = TinyLayout();
  c.cameras[1].rotate_180 = true;
  ImageAssembler a(c);
  std::vector<float> out;
  ASSERT_TRUE(a.Assemble(Both(), &out).ok());
  // Wrist pixel (r, c) lands at (63 - r, 48 + 47 - c).
  EXPECT_FLOAT_EQ(At(out, 0, 63 - 10, 48 + 47 - 5), Px(10));
  EXPECT_FLOAT_EQ(At(out, 1, 63 - 10, 48 + 47 - 5), Px(5));
  EXPECT_FLOAT_EQ(At(out, 0, 10, 5), Px(10));  // Front unrotated.
}

TEST(ImageAssembler, PngIsLosslessAndJpegClose) {
  ImageAssembler a(TinyLayout());
  std::vector<float> raw, png, jpg;
  ASSERT_TRUE(a.Assemble(Both(), &raw).ok());
  ASSERT_TRUE(a.Assemble(Both(v1::PNG), &png).ok());
  absl::Status st = a.Assemble(Both(v1::JPEG), &jpg);
  ASSERT_TRUE(st.ok()) << st;
  EXPECT_EQ(raw, png);
  double err = 0;
  for (size_t i = 0; i < raw.size(); ++i) err += std::abs(raw[i] - jpg[i]);
  EXPECT_LT(err / raw.size(), 0.05);  // Quality 100: mean error well under 3 gray levels.
}

void ExpectInvalid(const absl::Status& st, const std::string& needle) {
  EXPECT_EQ(st.code(), absl::StatusCode::kInvalidArgument) << st;
  EXPECT_NE(st.message().find(needle), std::string::npos) << "message: " << st.message() << "\nwanted: " << needle;
}

TEST(ImageAssembler, RejectsBadCameraSets) {
  ImageAssembler a(TinyLayout());
  std::vector<float> out;
  auto images = Both();
  images.Mutable(1)->set_camera("top");
  ExpectInvalid(a.Assemble(images, &out), "unknown camera 'top' (this model's cameras: front, wrist)");
  images = Both();
  images.RemoveLast();
  ExpectInvalid(a.Assemble(images, &out), "missing camera 'wrist'");
  images = Both();
  images.Mutable(1)->set_camera("front");
  ExpectInvalid(a.Assemble(images, &out), "camera 'front': appears more than once");
}

TEST(ImageAssembler, RejectsBadSizesAndData) {
  ImageAssembler a(TinyLayout());
  std::vector<float> out;
  auto images = Both();
  *images.Mutable(0) = Image("front", v1::RAW_RGB8, 50, 64, RawGradient(50, 64));
  ExpectInvalid(a.Assemble(images, &out),
                "camera 'front': image is 50x64 (width x height) but the model expects 48x64");
  images = Both();
  images.Mutable(0)->mutable_data()->pop_back();
  ExpectInvalid(a.Assemble(images, &out), "RAW_RGB8 data has 9215 bytes, expected width*height*3 = 9216");
  images = Both();
  images.Mutable(0)->set_width(100000);
  ExpectInvalid(a.Assemble(images, &out), "outside 1x1..8192x8192");
  images = Both();
  images.Mutable(1)->set_encoding(v1::IMAGE_ENCODING_UNSPECIFIED);
  ExpectInvalid(a.Assemble(images, &out), "camera 'wrist': encoding 0 is not one of RAW_RGB8, JPEG, PNG");
}

TEST(ImageAssembler, RejectsCorruptCompressedData) {
  ImageAssembler a(TinyLayout());
  std::vector<float> out;
  auto images = Both(v1::JPEG);
  images.Mutable(0)->set_data("this is not a jpeg at all");
  ExpectInvalid(a.Assemble(images, &out), "camera 'front': corrupt JPEG data");
  images = Both(v1::JPEG);
  images.Mutable(1)->mutable_data()->resize(images.Get(1).data().size() / 2);
  ExpectInvalid(a.Assemble(images, &out), "camera 'wrist': corrupt JPEG data (truncated");
  images = Both(v1::PNG);
  images.Mutable(0)->mutable_data()->resize(images.Get(0).data().size() - 20);
  ExpectInvalid(a.Assemble(images, &out), "camera 'front': corrupt PNG data");
  images = Both(v1::PNG);
  (*images.Mutable(0)->mutable_data())[images.Get(0).data().size() / 2] ^= 0x55;  // The IDAT CRC breaks.
  ExpectInvalid(a.Assemble(images, &out), "camera 'front': corrupt PNG data");
  // A valid PNG of another size: refused from its header, before decoding.
  images = Both(v1::PNG);
  images.Mutable(0)->set_data(Encode(RawGradient(40, 64), 40, 64, ".png"));
  ExpectInvalid(a.Assemble(images, &out), "PNG header says 40x64 but the model expects 48x64");
}

TEST(ImageHeaders, ProbeSizes) {
  int w = 0, h = 0;
  ASSERT_TRUE(PngHeaderSize(Encode(RawGradient(33, 17), 33, 17, ".png"), &w, &h));
  EXPECT_EQ(w, 33);
  EXPECT_EQ(h, 17);
  ASSERT_TRUE(JpegHeaderSize(Encode(RawGradient(33, 17), 33, 17, ".jpg"), &w, &h));
  EXPECT_EQ(w, 33);
  EXPECT_EQ(h, 17);
  EXPECT_FALSE(JpegHeaderSize("\xff\xd8\xff", &w, &h));
  EXPECT_FALSE(PngHeaderSize("\x89PNG", &w, &h));
}

TEST(ObservationDecoder, ValidatesState) {
  ObservationDecoder d(TinyLayout());
  v1::Observation obs;
  obs.set_step(3);
  *obs.mutable_images() = Both();
  for (int i = 0; i < 8; ++i) obs.add_state(0.1f * i);
  DecodedObservation out;
  ASSERT_TRUE(d.Decode(obs, true, "observation", &out).ok());
  EXPECT_EQ(out.step, 3);
  EXPECT_EQ(out.state.size(), 8u);
  EXPECT_FALSE(out.noise_seed.has_value());
  obs.set_noise_seed(42);
  ASSERT_TRUE(d.Decode(obs, true, "observation", &out).ok());
  EXPECT_EQ(out.noise_seed, 42u);

  auto bad = obs;
  bad.set_state(2, std::nanf(""));
  ExpectInvalid(d.Decode(bad, true, "observation", &out), "observation: state[2] is NaN");
  bad.set_state(2, -INFINITY);
  ExpectInvalid(d.Decode(bad, true, "observation", &out), "state[2] is -inf");
  bad = obs;
  bad.mutable_state()->RemoveLast();
  ExpectInvalid(d.Decode(bad, true, "observation", &out), "state has 7 values, the model's state_dim is 8");
  bad = obs;
  bad.clear_state();
  ExpectInvalid(d.Decode(bad, true, "observation", &out), "state has 0 values");
  EXPECT_TRUE(d.Decode(bad, false, "frames[0]", &out).ok());  // History frames may omit the state.
  bad = obs;
  bad.set_step(-2);
  ExpectInvalid(d.Decode(bad, true, "frames[4]", &out), "frames[4]: step -2 is negative");
  bad = obs;
  bad.mutable_images(0)->set_camera("nope");
  ExpectInvalid(d.Decode(bad, true, "frames[1]", &out), "frames[1]: images[0]: unknown camera 'nope'");
}

}  // namespace
}  // namespace stwam::server
