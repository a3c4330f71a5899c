// Image encoding and observation building for the wire.
#include "client/image_encoding.h"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>

namespace stwam::client {
namespace {

std::vector<uint8_t> Gradient(int w, int h) {
  std::vector<uint8_t> d(static_cast<size_t>(w) * h * 3);
  for (int r = 0; r < h; ++r)
    for (int c = 0; c < w; ++c) {
      uint8_t* p = &d[(static_cast<size_t>(r) * w + c) * 3];
      p[0] = static_cast<uint8_t>(c * 255 / std::max(1, w - 1));  // red grows to the right
      p[1] = static_cast<uint8_t>(r * 255 / std::max(1, h - 1));  // green grows downward
      p[2] = 60;
    }
  return d;
}

v1::PolicyInfo TinyInfo() {
  v1::PolicyInfo info;
  info.set_state_dim(8);
  info.set_action_dim(7);
  for (const char* n : {"front", "wrist"}) {
    auto* c = info.add_cameras();
    c->set_name(n);
    c->set_width(48);
    c->set_height(64);
  }
  info.add_encodings(v1::RAW_RGB8);
  info.add_encodings(v1::JPEG);
  return info;
}

TEST(ImageEncoding, RawResizesToTheAnnouncedSize) {
  const auto img = Gradient(96, 96);
  auto ci = EncodeCameraImage("front", {img.data(), 96, 96}, 48, 64, {});
  ASSERT_TRUE(ci.ok()) << ci.status();
  EXPECT_EQ(ci->camera(), "front");
  EXPECT_EQ(ci->encoding(), v1::RAW_RGB8);
  EXPECT_EQ(ci->width(), 48);
  EXPECT_EQ(ci->height(), 64);
  ASSERT_EQ(ci->data().size(), 48u * 64u * 3u);
  // Orientation survives: left column dark red, right column bright red; top row no green.
  const auto px = [&](int r, int c, int ch) { return static_cast<uint8_t>(ci->data()[(r * 48 + c) * 3 + ch]); };
  EXPECT_LT(px(32, 0, 0), 20);
  EXPECT_GT(px(32, 47, 0), 235);
  EXPECT_LT(px(0, 24, 1), 20);
  EXPECT_GT(px(63, 24, 1), 235);
}

TEST(ImageEncoding, SameSizeIsAnExactCopy) {
  const auto img = Gradient(48, 64);
  auto ci = EncodeCameraImage("wrist", {img.data(), 48, 64}, 48, 64, {});
  ASSERT_TRUE(ci.ok());
  EXPECT_EQ(std::string(img.begin(), img.end()), ci->data());
}

TEST(ImageEncoding, JpegAndPngRoundTrip) {
  const auto img = Gradient(48, 64);
  EncodeOptions jpeg{v1::JPEG, 95};
  auto j = EncodeCameraImage("front", {img.data(), 48, 64}, 48, 64, jpeg);
  ASSERT_TRUE(j.ok()) << j.status();
  EXPECT_LT(j->data().size(), img.size());
  auto jd = DecodeCameraImage(*j);
  ASSERT_TRUE(jd.ok()) << jd.status();
  double err = 0;
  for (size_t i = 0; i < img.size(); ++i) err += std::abs(int((*jd)[i]) - int(img[i]));
  EXPECT_LT(err / img.size(), 4.0) << "JPEG mean abs error";

  auto p = EncodeCameraImage("front", {img.data(), 48, 64}, 48, 64, {v1::PNG, 0});
  ASSERT_TRUE(p.ok());
  auto pd = DecodeCameraImage(*p);
  ASSERT_TRUE(pd.ok());
  EXPECT_EQ(*pd, img);  // Lossless, and RGB order preserved through OpenCV's BGR.
}

TEST(ImageEncoding, RejectsBadInput) {
  const auto img = Gradient(8, 8);
  EXPECT_FALSE(EncodeCameraImage("front", {nullptr, 8, 8}, 8, 8, {}).ok());
  EXPECT_FALSE(EncodeCameraImage("front", {img.data(), 8, 8}, 0, 8, {}).ok());
  EXPECT_FALSE(EncodeCameraImage("front", {img.data(), 8, 8}, 8, 8, {v1::JPEG, 0}).ok());
  EXPECT_FALSE(EncodeCameraImage("front", {img.data(), 8, 8}, 8, 8, {v1::IMAGE_ENCODING_UNSPECIFIED, 90}).ok());
  EXPECT_FALSE(ParseEncoding("webp").ok());
  EXPECT_EQ(*ParseEncoding("jpeg"), v1::JPEG);
}

TEST(ImageEncoding, BuildObservationFollowsTheServerLayout) {
  const auto info = TinyInfo();
  const auto a = Gradient(96, 96), b = Gradient(64, 64);
  std::vector<float> state(8, 0.25f);
  auto obs = BuildObservation(info, 7, {{a.data(), 96, 96}, {b.data(), 64, 64}}, state, {}, 42);
  ASSERT_TRUE(obs.ok()) << obs.status();
  EXPECT_EQ(obs->step(), 7);
  ASSERT_EQ(obs->images_size(), 2);
  EXPECT_EQ(obs->images(0).camera(), "front");
  EXPECT_EQ(obs->images(1).camera(), "wrist");
  for (const auto& im : obs->images()) {
    EXPECT_EQ(im.width(), 48);
    EXPECT_EQ(im.height(), 64);
  }
  EXPECT_EQ(obs->state_size(), 8);
  EXPECT_EQ(obs->noise_seed(), 42u);
}

TEST(ImageEncoding, BuildObservationValidates) {
  const auto info = TinyInfo();
  const auto a = Gradient(48, 64);
  const RgbView v{a.data(), 48, 64};
  std::vector<float> state(8, 0.f);
  EXPECT_FALSE(BuildObservation(info, 0, {v}, state, {}).ok());  // One camera short.
  EXPECT_FALSE(BuildObservation(info, 0, {v, v}, std::vector<float>(7, 0.f), {}).ok());
  state[3] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_FALSE(BuildObservation(info, 0, {v, v}, state, {}).ok());
  state[3] = 0;
  auto png = BuildObservation(info, 0, {v, v}, state, {v1::PNG, 0});  // Not in info.encodings.
  ASSERT_FALSE(png.ok());
  EXPECT_EQ(png.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_TRUE(BuildObservation(info, 0, {v, v}, state, {v1::JPEG, 80}).ok());
}

}  // namespace
}  // namespace stwam::client
