// The simulated robot: physics, the action interface (end-effector delta through damped
// least-squares IK, or joint positions) and the 8-D state. One SimEnv per thread.
//
// Control: 20 Hz; each control step runs 25 physics steps of 2 ms. Joint position servos track a
// target that is ramped linearly from the measured joints to the IK solution over those 25 steps,
// with gravity and Coriolis forces of the arm compensated exactly (qfrc_applied = qfrc_bias).
//
// Actions (7-D):
//   kEefDelta      dpos[3] (m, world frame, each clipped to +-kMaxDeltaPos), drot[3] (axis-angle in
//                  the world frame, norm clipped to kMaxDeltaRot): goal = (pos + dpos,
//                  exp(drot) * R), both relative to the eef pose measured at the step's start
//                  (robosuite/LIBERO delta semantics); gripper in [-1 open, +1 closed].
//   kJointPosition q[6] absolute joint targets (rad, clamped to the SDK limits); gripper as above.
// The gripper command maps linearly to the finger targets: each finger at 0.035 * (1 - g) / 2.
//
// State (8-D): eef position (3), eef rotation as axis-angle (3, angle in [0, pi]), finger qpos
// (left in [0, 0.035], right in [-0.035, 0]).
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "client/sim/scene.h"

namespace stwam::sim {

class Task;

enum class ActionMode { kEefDelta, kJointPosition };
// "eef_delta" / "joint_position".
std::string ActionModeName(ActionMode mode);
// Throws std::invalid_argument for another name.
ActionMode ParseActionMode(const std::string& name);

constexpr int kStateDim = 8;
constexpr int kActionDim = 7;
constexpr double kControlHz = 20.0;
constexpr int kSubsteps = 25;
constexpr double kMaxDeltaPos = 0.05;  // m per control step
constexpr double kMaxDeltaRot = 0.5;   // rad per control step

// A world-frame pose: position and row-major rotation matrix (MuJoCo's xmat layout).
struct Pose {
  std::array<double, 3> pos{};
  std::array<double, 9> rot{1, 0, 0, 0, 1, 0, 0, 0, 1};
};

struct IkOptions {
  int max_iterations = 60;
  double damping = 0.05;        // lambda of (J J^T + lambda^2 I)
  double rot_weight = 0.5;      // metres of position error worth one radian of rotation error
  double pos_tolerance = 2e-4;  // m
  double rot_tolerance = 2e-3;  // rad
};

struct IkResult {
  std::array<double, kArmJoints> q{};
  double pos_error = 0;  // m, at the returned q
  double rot_error = 0;  // rad
  int iterations = 0;
  bool converged = false;
};

// Damped least-squares inverse kinematics of the arm's "eef" site on a private mjData (kinematics
// only; the caller's data is never touched). Joint limits are enforced at every iteration.
class DlsIk {
 public:
  explicit DlsIk(const mjModel* model);  // `model` must outlive this object.
  IkResult Solve(const Pose& goal, const std::array<double, kArmJoints>& q_seed, const IkOptions& options = {}) const;
  // Forward kinematics of the eef site.
  Pose Fk(const std::array<double, kArmJoints>& q) const;

 private:
  const mjModel* m_;
  DataPtr d_;
  int site_ = -1;
  std::array<int, kArmJoints> qadr_{}, dadr_{};
};

struct EnvOptions {
  std::string task = "pick_place";
  ActionMode action_mode = ActionMode::kEefDelta;
  int offscreen_width = 320;  // Must cover every rendered camera size.
  int offscreen_height = 320;
};

class SimEnv {
 public:
  // Builds the task's scene. Throws std::invalid_argument (unknown task) or std::runtime_error.
  explicit SimEnv(const EnvOptions& options);
  ~SimEnv();
  SimEnv(const SimEnv&) = delete;
  SimEnv& operator=(const SimEnv&) = delete;

  // New episode: arm at the home pose (small seeded noise), task objects randomised from `seed`.
  void Reset(uint64_t seed);
  // One control step. Throws std::invalid_argument unless action.size() == 7 and finite.
  void Step(const std::vector<float>& action);
  std::array<float, kStateDim> State() const;
  bool Success() const;
  // The task's milestones (Task::MilestoneNames) that hold now.
  std::vector<bool> Milestones() const;

  const std::string& instruction() const { return instruction_; }
  const std::string& task_name() const { return task_name_; }
  ActionMode action_mode() const { return options_.action_mode; }
  int64_t step_count() const { return steps_; }

  // Privileged access (experts, renderer, shifts, tests).
  const mjModel* model() const { return model_.get(); }
  mjModel* mutable_model() { return model_.get(); }
  const mjData* data() const { return data_.get(); }
  mjData* mutable_data() { return data_.get(); }
  const Task& task() const { return *task_; }
  const DlsIk& ik() const { return *ik_; }
  Pose EefPose() const;
  std::array<double, kArmJoints> ArmQpos() const;
  double GripperOpening() const;  // Distance between the finger inner faces (m).
  const std::array<double, kArmJoints>& home_q() const { return home_q_; }
  // Sum of physics wall time spent in Step() since construction (seconds).
  double physics_seconds() const { return physics_seconds_; }

 private:
  void RunControl(const std::array<double, kArmJoints>& q_target, double gripper);

  EnvOptions options_;
  std::unique_ptr<Task> task_;
  ModelPtr model_;
  DataPtr data_;
  std::unique_ptr<DlsIk> ik_;
  std::string instruction_;
  std::string task_name_;
  int site_ = -1;
  std::array<int, kArmJoints> qadr_{}, dadr_{}, act_{};
  std::array<int, 2> finger_qadr_{}, finger_dadr_{}, finger_act_{};
  std::array<double, kArmJoints> home_q_{};
  int64_t steps_ = 0;
  double physics_seconds_ = 0;
};

// Rotation helpers (row-major 3x3).
std::array<double, 3> RotToAxisAngle(const std::array<double, 9>& rot);
std::array<double, 9> AxisAngleToRot(const std::array<double, 3>& aa);
std::array<double, 9> MulRot(const std::array<double, 9>& a, const std::array<double, 9>& b);
std::array<double, 9> Transpose(const std::array<double, 9>& r);
// A gripper-down orientation rotated by `yaw` about world z.
std::array<double, 9> DownRot(double yaw);

}  // namespace stwam::sim
