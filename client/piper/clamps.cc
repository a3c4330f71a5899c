#include "client/piper/clamps.h"

#include <algorithm>
#include <cmath>

namespace stwam::piper {
namespace {
constexpr double kPi = 3.14159265358979323846;

// Moves `*x` towards `target` by at most `max_step`; true when the step was shortened.
bool StepTowards(double target, double max_step, double* x) {
  double step = target - *x;
  const bool shortened = std::abs(step) > max_step;
  if (shortened) step = std::copysign(max_step, step);
  *x += step;
  return shortened;
}

// `*v` into [lo, hi]; true when it moved.
bool ClampInto(double lo, double hi, double* v) {
  if (*v >= lo && *v <= hi) return false;
  *v = std::clamp(*v, lo, hi);
  return true;
}
}  // namespace

double WrapAngle(double a) { return std::remainder(a, 2 * kPi); }

JointLimits NarrowedLimits(const JointLimits& sdk, const std::array<std::optional<MotorLimits>, 6>& reported,
                           double margin, int* ignored) {
  JointLimits out = sdk;
  int bad = 0;
  for (int j = 0; j < kNumJoints; ++j) {
    if (!reported[j]) continue;
    const double lo = std::max(sdk.lower[j], reported[j]->min_angle_rad);
    const double hi = std::min(sdk.upper[j], reported[j]->max_angle_rad);
    if (hi - lo > 2 * margin) {
      out.lower[j] = lo;
      out.upper[j] = hi;
    } else {
      ++bad;
    }
  }
  if (ignored) *ignored = bad;
  return out;
}

Clamped ClampJoints(const Command& desired, const Joints& lo, const Joints& hi, const JointLimits& hard,
                    double max_step, Command* cmd) {
  Clamped c;
  for (int j = 0; j < kNumJoints; ++j) {
    double d = desired[j];
    c.position |= ClampInto(lo[j], hi[j], &d);
    c.velocity |= StepTowards(d, max_step, &(*cmd)[j]);
    (*cmd)[j] = std::clamp((*cmd)[j], hard.lower[j], hard.upper[j]);
  }
  return c;
}

Clamped ClampEef(const Command& desired, const EefLimits& limits, double max_linear_step, double max_angular_step,
                 Command* cmd) {
  Clamped c;
  double d[3], norm2 = 0;
  for (int k = 0; k < 3; ++k) {
    double v = desired[k];
    c.position |= ClampInto(limits.workspace_lower[k], limits.workspace_upper[k], &v);
    d[k] = v - (*cmd)[k];
    norm2 += d[k] * d[k];
  }
  double scale = 1.0;
  if (std::sqrt(norm2) > max_linear_step) {
    scale = max_linear_step / std::sqrt(norm2);
    c.velocity = true;
  }
  for (int k = 0; k < 3; ++k) (*cmd)[k] += d[k] * scale;
  for (int k = 3; k < 6; ++k) c.velocity |= StepTowards(desired[k], max_angular_step, &(*cmd)[k]);
  return c;
}

Clamped ClampGripper(double desired, double max_m, double max_step, double* grip) {
  Clamped c;
  c.position = ClampInto(0.0, max_m, &desired);
  c.velocity = StepTowards(desired, max_step, grip);
  *grip = std::clamp(*grip, 0.0, max_m);
  return c;
}

}  // namespace stwam::piper
