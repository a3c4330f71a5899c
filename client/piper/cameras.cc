#include "client/piper/cameras.h"

#include <atomic>
#include <cctype>
#include <condition_variable>
#include <filesystem>
#include <mutex>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <set>
#include <thread>

#include "absl/status/status.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"

namespace stwam::piper {
namespace {

RgbImage FromBgr(const cv::Mat& bgr) {
  cv::Mat rgb;
  if (bgr.channels() == 1) {
    cv::cvtColor(bgr, rgb, cv::COLOR_GRAY2RGB);
  } else if (bgr.channels() == 4) {
    cv::cvtColor(bgr, rgb, cv::COLOR_BGRA2RGB);
  } else {
    cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  }
  RgbImage out;
  out.width = rgb.cols;
  out.height = rgb.rows;
  out.data.assign(rgb.data, rgb.data + rgb.total() * 3);
  if (!rgb.isContinuous()) {
    out.data.clear();
    for (int r = 0; r < rgb.rows; ++r) out.data.insert(out.data.end(), rgb.ptr(r), rgb.ptr(r) + rgb.cols * 3);
  }
  return out;
}

class SyntheticCamera : public Camera {
 public:
  SyntheticCamera(int w, int h) : w_(w), h_(h) {}
  absl::StatusOr<RgbImage> Read() override {
    RgbImage img;
    img.width = w_;
    img.height = h_;
    img.data.resize(static_cast<size_t>(w_) * h_ * 3);
    for (int y = 0; y < h_; ++y) {
      for (int x = 0; x < w_; ++x) {
        uint8_t* p = &img.data[(static_cast<size_t>(y) * w_ + x) * 3];
        p[0] = static_cast<uint8_t>(x * 2 + frame_);
        p[1] = static_cast<uint8_t>(y * 2);
        p[2] = static_cast<uint8_t>((x + y + 3 * frame_) & 255);
      }
    }
    ++frame_;
    return img;
  }

 private:
  int w_, h_, frame_ = 0;
};

class FileCamera : public Camera {
 public:
  FileCamera(std::string path, cv::VideoCapture cap) : path_(std::move(path)), cap_(std::move(cap)) {}
  absl::StatusOr<RgbImage> Read() override {
    cv::Mat frame;
    if (!cap_.read(frame) || frame.empty()) {
      cap_.set(cv::CAP_PROP_POS_FRAMES, 0);  // Loop the recording.
      if (!cap_.read(frame) || frame.empty()) {
        cap_.release();
        cap_.open(path_);
        if (!cap_.read(frame) || frame.empty())
          return absl::UnavailableError(absl::StrCat("camera file ", path_, ": no frame"));
      }
    }
    return FromBgr(frame);
  }

 private:
  std::string path_;
  cv::VideoCapture cap_;
};

// Grabs continuously on its own thread so Read returns the newest frame: V4L2 buffers several
// frames, and a control loop reading slower than the camera would otherwise see the past.
class DeviceCamera : public Camera {
 public:
  DeviceCamera(std::string spec, cv::VideoCapture cap) : spec_(std::move(spec)), cap_(std::move(cap)) {
    thread_ = std::thread([this] {
      cv::Mat frame;
      while (!stop_) {
        if (!cap_.read(frame) || frame.empty()) {
          std::this_thread::sleep_for(std::chrono::milliseconds(5));
          continue;
        }
        std::lock_guard<std::mutex> lock(mu_);
        frame.copyTo(latest_);
        ++count_;
        cv_.notify_all();
      }
    });
  }
  ~DeviceCamera() override {
    stop_ = true;
    thread_.join();
  }
  absl::StatusOr<RgbImage> Read() override {
    std::unique_lock<std::mutex> lock(mu_);
    if (!cv_.wait_for(lock, std::chrono::seconds(2), [&] { return count_ > 0; })) {
      return absl::UnavailableError(absl::StrCat("camera ", spec_, ": no frame within 2 s"));
    }
    return FromBgr(latest_);
  }

 private:
  std::string spec_;
  cv::VideoCapture cap_;
  std::mutex mu_;
  std::condition_variable cv_;
  cv::Mat latest_;
  int64_t count_ = 0;
  std::atomic<bool> stop_{false};
  std::thread thread_;
};

}  // namespace

absl::StatusOr<std::unique_ptr<Camera>> OpenCamera(const std::string& spec) {
  if (spec == "synthetic" || spec.rfind("synthetic:", 0) == 0) {
    int w = 128, h = 96;
    if (spec.size() > 10) {
      std::vector<std::string> wh = absl::StrSplit(spec.substr(10), 'x');
      if (wh.size() != 2 || !absl::SimpleAtoi(wh[0], &w) || !absl::SimpleAtoi(wh[1], &h) || w < 1 || h < 1 ||
          w > 4096 || h > 4096) {
        return absl::InvalidArgumentError(absl::StrCat("camera '", spec, "': expected synthetic:WxH"));
      }
    }
    return std::unique_ptr<Camera>(new SyntheticCamera(w, h));
  }
  int index = -1;
  const bool is_index = absl::SimpleAtoi(spec, &index) && index >= 0;
  const bool is_device = is_index || spec.rfind("/dev/", 0) == 0;
  if (!is_device && !std::filesystem::exists(spec)) {
    return absl::NotFoundError(absl::StrCat("camera '", spec, "': no such file or device"));
  }
  cv::VideoCapture cap;
  if (is_index) {
    cap.open(index, cv::CAP_V4L2);
  } else if (is_device) {
    cap.open(spec, cv::CAP_V4L2);
  } else {
    cap.open(spec);
  }
  if (!cap.isOpened()) return absl::NotFoundError(absl::StrCat("camera '", spec, "': OpenCV cannot open it"));
  if (is_device) return std::unique_ptr<Camera>(new DeviceCamera(spec, std::move(cap)));
  return std::unique_ptr<Camera>(new FileCamera(spec, std::move(cap)));
}

absl::StatusOr<std::vector<std::pair<std::string, std::string>>> ParseCameraSpecs(const std::string& flag) {
  std::vector<std::pair<std::string, std::string>> out;
  std::set<std::string> seen;
  for (absl::string_view entry : absl::StrSplit(flag, ',', absl::SkipEmpty())) {
    const size_t eq = entry.find('=');
    if (eq == absl::string_view::npos || eq == 0 || eq + 1 == entry.size()) {
      return absl::InvalidArgumentError(absl::StrCat("--cameras entry '", entry, "' must be name=source"));
    }
    std::string name(entry.substr(0, eq)), spec(entry.substr(eq + 1));
    if (!seen.insert(name).second) return absl::InvalidArgumentError(absl::StrCat("camera '", name, "' given twice"));
    out.emplace_back(std::move(name), std::move(spec));
  }
  return out;
}

}  // namespace stwam::piper
