// The servo loop's safety clamps as pure functions: each takes the newest desired command and the
// command sent last tick, and returns the command to send this tick.
#pragma once

#include <array>
#include <optional>

#include "client/piper/piper_protocol.h"

namespace stwam::piper {

// A servo command: joint angles (rad) in the joint action space; x, y, z (m), rx, ry, rz (rad) in
// the eef_delta one.
using Command = std::array<double, 6>;

// `a` wrapped to [-pi, pi].
double WrapAngle(double a);

// Limits of the eef_delta action space.
struct EefLimits {
  double max_delta_m = 0.01;          // Per control step: the norm of (dx, dy, dz); longer deltas are scaled down.
  double max_delta_rad = 0.05;        // Per control step: each of droll, dpitch, dyaw (scaled down together).
  double max_linear_velocity = 0.1;   // m/s of the commanded position (vector norm).
  double max_angular_velocity = 0.5;  // rad/s of each commanded angle.
  // The commanded position stays in this box (m, the arm's base frame). The defaults are about the
  // Piper's reach above its mounting plane; set the box of your table and fixtures.
  std::array<double, 3> workspace_lower{-0.6, -0.6, 0.05};
  std::array<double, 3> workspace_upper{0.6, 0.6, 0.6};
};

// Which clamps shortened this tick's command.
struct Clamped {
  bool position = false;  // A limit (joint limit, workspace box, gripper stroke) moved the target.
  bool velocity = false;  // The per-tick step was shortened.
};

// The SDK limits narrowed to the limits the arm reported itself (0x473, any missing motor keeps
// the SDK's). A motor whose reported range does not overlap the SDK's by more than 2 * `margin`
// keeps the SDK's too (a bogus answer must not remove the joint's range); `ignored` (may be null)
// gets the number of such motors.
JointLimits NarrowedLimits(const JointLimits& sdk, const std::array<std::optional<MotorLimits>, 6>& reported,
                           double margin, int* ignored);

// Joints: `desired` into [lo, hi] (the limits shrunk by the margin), then each joint moves at most
// `max_step` from `*cmd`; the result stays inside `hard` (the arm may start outside [lo, hi], e.g.
// resting on J2 = J3 = 0, and converges from there).
Clamped ClampJoints(const Command& desired, const Joints& lo, const Joints& hi, const JointLimits& hard,
                    double max_step, Command* cmd);

// End pose: the position into the workspace box, then at most `max_linear_step` along the straight
// line (direction kept); each angle moves at most `max_angular_step` (angles unwrapped: the caller
// keeps desired and *cmd on the same branch).
Clamped ClampEef(const Command& desired, const EefLimits& limits, double max_linear_step, double max_angular_step,
                 Command* cmd);

// Gripper stroke: `desired` into [0, max_m], then at most `max_step` from `*grip`.
Clamped ClampGripper(double desired, double max_m, double max_step, double* grip);

}  // namespace stwam::piper
