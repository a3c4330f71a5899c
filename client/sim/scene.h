// MJCF scenes of the simulator: an Agilex-Piper-like 6-DoF arm with a parallel gripper on a table,
// a front and a wrist camera, two fixed colour markers, and per-task objects.
//
// Frames and conventions (all world units are metres and radians):
//   - The table top is z = 0; the robot base stands on a 10 cm pedestal at the origin (the Piper's
//     wrist limit J5 +-1.22 only allows top-down grasps below shoulder height); +x points away from
//     the robot across the table, +z up. The front camera stands across the table and looks back.
//   - Joint zero = arm pointing straight up. J1 yaw about z; J2 shoulder pitch in [0, 3.14] tilts the
//     upper arm forward; J3 elbow in [-2.967, 0] bends the forearm further forward/down; J4 forearm
//     roll; J5 wrist pitch; J6 tool roll (the Piper SDK limits).
//   - Site "eef" sits between the fingertips. Its frame is the identity when the gripper points
//     straight down with the fingers opening along world y (J1 = J4 = J6 = 0): the state's
//     axis-angle is then near zero in the usual top-down work, with no wrap-around at pi.
//   - Finger slide joints: left in [0, 0.035], right in [-0.035, 0] (opening = left - right).
#pragma once

#include <mujoco/mujoco.h>

#include <array>
#include <memory>
#include <string>

namespace stwam::sim {

constexpr int kArmJoints = 6;
constexpr double kFingerTravel = 0.035;  // Per finger; the Piper's 0.07 m stroke split in two.
// Piper SDK joint limits (rad).
constexpr std::array<double, kArmJoints> kJointLower = {-2.618, 0.0, -2.967, -1.745, -1.22, -2.094};
constexpr std::array<double, kArmJoints> kJointUpper = {2.618, 3.14, 0.0, 1.745, 1.22, 2.094};

// Owning pointers for MuJoCo objects.
struct ModelDeleter {
  void operator()(mjModel* m) const { mj_deleteModel(m); }
};
struct DataDeleter {
  void operator()(mjData* d) const { mj_deleteData(d); }
};
using ModelPtr = std::unique_ptr<mjModel, ModelDeleter>;
using DataPtr = std::unique_ptr<mjData, DataDeleter>;

// The full MJCF document: arm, table, room, cameras, markers, plus `task_xml` (bodies placed inside
// <worldbody>) and `task_assets` (inside <asset>). The offscreen buffer is offwidth x offheight.
std::string BuildSceneXml(const std::string& task_xml, const std::string& task_assets, int offwidth, int offheight);

// Compiles MJCF text. Throws std::runtime_error carrying MuJoCo's error message.
ModelPtr LoadModelFromString(const std::string& xml);

// "x y z x y z" for an MJCF `xyaxes` attribute: a camera at `pos` looking at `target`, with image
// up as close to `up` as possible.
std::string LookAtXyAxes(const std::array<double, 3>& pos, const std::array<double, 3>& target,
                         const std::array<double, 3>& up);

// Formats numbers for MJCF attributes ("0.1 0.2 0.3").
std::string Vec(std::initializer_list<double> v);

}  // namespace stwam::sim
