#include "client/sim/env.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <stdexcept>

#include "client/sim/tasks.h"

namespace stwam::sim {

namespace {

const char* kArmJointNames[kArmJoints] = {"j1", "j2", "j3", "j4", "j5", "j6"};

int Id(const mjModel* m, mjtObj type, const char* name) {
  const int id = mj_name2id(m, type, name);
  if (id < 0) throw std::runtime_error(std::string("scene has no object named '") + name + "'");
  return id;
}

std::array<double, 9> SiteRot(const mjData* d, int site) {
  std::array<double, 9> r;
  for (int i = 0; i < 9; ++i) r[i] = d->site_xmat[9 * site + i];
  return r;
}

// World-frame rotation error: axis * angle of goal * cur^T.
std::array<double, 3> RotError(const std::array<double, 9>& goal, const std::array<double, 9>& cur) {
  return RotToAxisAngle(MulRot(goal, Transpose(cur)));
}

double Norm3(const double* v) { return std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]); }

}  // namespace

std::string ActionModeName(ActionMode mode) { return mode == ActionMode::kEefDelta ? "eef_delta" : "joint_position"; }

ActionMode ParseActionMode(const std::string& name) {
  if (name == "eef_delta") return ActionMode::kEefDelta;
  if (name == "joint_position") return ActionMode::kJointPosition;
  throw std::invalid_argument("unknown action mode '" + name + "' (known: eef_delta, joint_position)");
}

std::array<double, 3> RotToAxisAngle(const std::array<double, 9>& rot) {
  mjtNum q[4];
  mju_mat2Quat(q, rot.data());
  if (q[0] < 0) mju_scl(q, q, -1, 4);  // Angle in [0, pi].
  mjtNum v[3];
  mju_quat2Vel(v, q, 1.0);
  return {v[0], v[1], v[2]};
}

std::array<double, 9> AxisAngleToRot(const std::array<double, 3>& aa) {
  mjtNum axis[3] = {aa[0], aa[1], aa[2]};
  const mjtNum angle = mju_normalize3(axis);
  std::array<double, 9> r{1, 0, 0, 0, 1, 0, 0, 0, 1};
  if (angle < 1e-12) return r;
  mjtNum q[4];
  mju_axisAngle2Quat(q, axis, angle);
  mju_quat2Mat(r.data(), q);
  return r;
}

std::array<double, 9> MulRot(const std::array<double, 9>& a, const std::array<double, 9>& b) {
  std::array<double, 9> r;
  mju_mulMatMat(r.data(), a.data(), b.data(), 3, 3, 3);
  return r;
}

std::array<double, 9> Transpose(const std::array<double, 9>& r) {
  return {r[0], r[3], r[6], r[1], r[4], r[7], r[2], r[5], r[8]};
}

std::array<double, 9> DownRot(double yaw) {
  const double c = std::cos(yaw), s = std::sin(yaw);
  return {c, -s, 0, s, c, 0, 0, 0, 1};
}

// ---------------------------------------------------------------------------------------------
// DlsIk

DlsIk::DlsIk(const mjModel* model) : m_(model), d_(mj_makeData(model)) {
  site_ = Id(m_, mjOBJ_SITE, "eef");
  for (int j = 0; j < kArmJoints; ++j) {
    const int jid = Id(m_, mjOBJ_JOINT, kArmJointNames[j]);
    qadr_[j] = m_->jnt_qposadr[jid];
    dadr_[j] = m_->jnt_dofadr[jid];
  }
}

Pose DlsIk::Fk(const std::array<double, kArmJoints>& q) const {
  for (int j = 0; j < kArmJoints; ++j) d_->qpos[qadr_[j]] = q[j];
  mj_kinematics(m_, d_.get());
  Pose p;
  for (int i = 0; i < 3; ++i) p.pos[i] = d_->site_xpos[3 * site_ + i];
  p.rot = SiteRot(d_.get(), site_);
  return p;
}

IkResult DlsIk::Solve(const Pose& goal, const std::array<double, kArmJoints>& q_seed, const IkOptions& o) const {
  IkResult r;
  r.q = q_seed;
  for (int j = 0; j < kArmJoints; ++j) r.q[j] = std::clamp(r.q[j], kJointLower[j], kJointUpper[j]);
  std::vector<mjtNum> jacp(3 * m_->nv), jacr(3 * m_->nv);
  for (int it = 0;; ++it) {
    const Pose cur = Fk(r.q);
    double e[6];
    for (int i = 0; i < 3; ++i) e[i] = goal.pos[i] - cur.pos[i];
    const auto er = RotError(goal.rot, cur.rot);
    for (int i = 0; i < 3; ++i) e[3 + i] = er[i];
    r.pos_error = Norm3(e);
    r.rot_error = Norm3(e + 3);
    r.iterations = it;
    if (r.pos_error < o.pos_tolerance && r.rot_error < o.rot_tolerance) {
      r.converged = true;
      return r;
    }
    if (it >= o.max_iterations) return r;
    mj_comPos(m_, d_.get());
    mj_jacSite(m_, d_.get(), jacp.data(), jacr.data(), site_);
    // Weighted task: rows 3..5 scaled so one radian counts like `rot_weight` metres.
    double J[6 * kArmJoints];
    for (int j = 0; j < kArmJoints; ++j) {
      for (int i = 0; i < 3; ++i) {
        J[i * kArmJoints + j] = jacp[i * m_->nv + dadr_[j]];
        J[(3 + i) * kArmJoints + j] = o.rot_weight * jacr[i * m_->nv + dadr_[j]];
      }
    }
    for (int i = 0; i < 3; ++i) e[3 + i] *= o.rot_weight;
    // dq = J^T (J J^T + lambda^2 I)^-1 e.
    double A[36];
    mju_mulMatMatT(A, J, J, 6, kArmJoints, 6);
    for (int i = 0; i < 6; ++i) A[i * 6 + i] += o.damping * o.damping;
    mju_cholFactor(A, 6, 1e-12);
    double y[6], dq[kArmJoints];
    mju_cholSolve(y, A, e, 6);
    mju_mulMatTVec(dq, J, y, 6, kArmJoints);
    // Bound the step so the linearisation stays valid far from the goal.
    double n = 0;
    for (double v : dq) n = std::max(n, std::fabs(v));
    const double scale = n > 0.3 ? 0.3 / n : 1.0;
    for (int j = 0; j < kArmJoints; ++j) {
      r.q[j] = std::clamp(r.q[j] + scale * dq[j], kJointLower[j], kJointUpper[j]);
    }
  }
}

// ---------------------------------------------------------------------------------------------
// SimEnv

SimEnv::SimEnv(const EnvOptions& options) : options_(options), task_(MakeTask(options.task)) {
  model_ = LoadModelFromString(
      BuildSceneXml(task_->ObjectsXml(), task_->AssetsXml(), options.offscreen_width, options.offscreen_height));
  data_.reset(mj_makeData(model_.get()));
  task_name_ = task_->name();
  task_->Bind(model_.get());
  ik_ = std::make_unique<DlsIk>(model_.get());
  site_ = Id(model_.get(), mjOBJ_SITE, "eef");
  for (int j = 0; j < kArmJoints; ++j) {
    const int jid = Id(model_.get(), mjOBJ_JOINT, kArmJointNames[j]);
    qadr_[j] = model_->jnt_qposadr[jid];
    dadr_[j] = model_->jnt_dofadr[jid];
    act_[j] = Id(model_.get(), mjOBJ_ACTUATOR, (std::string("a_") + kArmJointNames[j]).c_str());
  }
  const char* fingers[2] = {"finger_left", "finger_right"};
  for (int f = 0; f < 2; ++f) {
    const int jid = Id(model_.get(), mjOBJ_JOINT, fingers[f]);
    finger_qadr_[f] = model_->jnt_qposadr[jid];
    finger_dadr_[f] = model_->jnt_dofadr[jid];
    finger_act_[f] = Id(model_.get(), mjOBJ_ACTUATOR, (std::string("a_") + fingers[f]).c_str());
  }
  // Home: gripper pointing down 18 cm above the table, 28 cm in front of the base.
  Pose home;
  home.pos = {0.28, 0.0, 0.18};
  home.rot = DownRot(0);
  const IkResult ik = ik_->Solve(home, {0, 0.3, -1.8, 0, 0.6, 0});
  if (!ik.converged) throw std::runtime_error("SimEnv: home pose unreachable (scene/IK bug)");
  home_q_ = ik.q;
  Reset(0);
}

SimEnv::~SimEnv() = default;

void SimEnv::Reset(uint64_t seed) {
  mjModel* m = model_.get();
  mjData* d = data_.get();
  mj_resetData(m, d);
  std::mt19937_64 rng(seed * 0x9E3779B97F4A7C15ull + 0x1234567ull);
  std::uniform_real_distribution<double> noise(-0.02, 0.02);
  for (int j = 0; j < kArmJoints; ++j) {
    const double q = std::clamp(home_q_[j] + noise(rng), kJointLower[j], kJointUpper[j]);
    d->qpos[qadr_[j]] = q;
    d->ctrl[act_[j]] = q;
  }
  d->qpos[finger_qadr_[0]] = kFingerTravel;
  d->qpos[finger_qadr_[1]] = -kFingerTravel;
  d->ctrl[finger_act_[0]] = kFingerTravel;
  d->ctrl[finger_act_[1]] = -kFingerTravel;
  instruction_ = task_->Randomize(rng, m, d);
  mj_forward(m, d);
  // Let objects settle onto the table with the arm held (0.2 s).
  std::array<double, kArmJoints> q = ArmQpos();
  for (int i = 0; i < 4; ++i) RunControl(q, -1.0);
  d->time = 0;
  steps_ = 0;
}

void SimEnv::Step(const std::vector<float>& action) {
  if (action.size() != static_cast<size_t>(kActionDim)) {
    throw std::invalid_argument("SimEnv::Step: action has " + std::to_string(action.size()) + " values, want 7");
  }
  for (float a : action) {
    if (!std::isfinite(a)) throw std::invalid_argument("SimEnv::Step: action is not finite");
  }
  const auto t0 = std::chrono::steady_clock::now();
  std::array<double, kArmJoints> q_target;
  if (options_.action_mode == ActionMode::kEefDelta) {
    const Pose cur = EefPose();
    Pose goal;
    for (int i = 0; i < 3; ++i) goal.pos[i] = cur.pos[i] + std::clamp<double>(action[i], -kMaxDeltaPos, kMaxDeltaPos);
    std::array<double, 3> drot = {action[3], action[4], action[5]};
    const double n = std::sqrt(drot[0] * drot[0] + drot[1] * drot[1] + drot[2] * drot[2]);
    if (n > kMaxDeltaRot) {
      for (auto& v : drot) v *= kMaxDeltaRot / n;
    }
    goal.rot = MulRot(AxisAngleToRot(drot), cur.rot);
    IkOptions o;
    o.max_iterations = 20;
    q_target = ik_->Solve(goal, ArmQpos(), o).q;
  } else {
    for (int j = 0; j < kArmJoints; ++j) q_target[j] = std::clamp<double>(action[j], kJointLower[j], kJointUpper[j]);
  }
  RunControl(q_target, std::clamp<double>(action[6], -1.0, 1.0));
  ++steps_;
  physics_seconds_ += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

void SimEnv::RunControl(const std::array<double, kArmJoints>& q_target, double gripper) {
  mjModel* m = model_.get();
  mjData* d = data_.get();
  const double finger = kFingerTravel * (1.0 - gripper) / 2.0;
  d->ctrl[finger_act_[0]] = finger;
  d->ctrl[finger_act_[1]] = -finger;
  const std::array<double, kArmJoints> q0 = ArmQpos();
  for (int k = 0; k < kSubsteps; ++k) {
    const double a = static_cast<double>(k + 1) / kSubsteps;
    for (int j = 0; j < kArmJoints; ++j) d->ctrl[act_[j]] = q0[j] + a * (q_target[j] - q0[j]);
    mj_step1(m, d);
    // Exact gravity/Coriolis compensation for the robot (2.2.2 has no gravcomp attribute).
    for (int j = 0; j < kArmJoints; ++j) d->qfrc_applied[dadr_[j]] = d->qfrc_bias[dadr_[j]];
    for (int f = 0; f < 2; ++f) d->qfrc_applied[finger_dadr_[f]] = d->qfrc_bias[finger_dadr_[f]];
    mj_step2(m, d);
  }
}

Pose SimEnv::EefPose() const {
  Pose p;
  for (int i = 0; i < 3; ++i) p.pos[i] = data_->site_xpos[3 * site_ + i];
  p.rot = SiteRot(data_.get(), site_);
  return p;
}

std::array<double, kArmJoints> SimEnv::ArmQpos() const {
  std::array<double, kArmJoints> q;
  for (int j = 0; j < kArmJoints; ++j) q[j] = data_->qpos[qadr_[j]];
  return q;
}

double SimEnv::GripperOpening() const { return data_->qpos[finger_qadr_[0]] - data_->qpos[finger_qadr_[1]]; }

std::array<float, kStateDim> SimEnv::State() const {
  const Pose p = EefPose();
  const auto aa = RotToAxisAngle(p.rot);
  return {static_cast<float>(p.pos[0]),
          static_cast<float>(p.pos[1]),
          static_cast<float>(p.pos[2]),
          static_cast<float>(aa[0]),
          static_cast<float>(aa[1]),
          static_cast<float>(aa[2]),
          static_cast<float>(data_->qpos[finger_qadr_[0]]),
          static_cast<float>(data_->qpos[finger_qadr_[1]])};
}

bool SimEnv::Success() const { return task_->Success(model_.get(), data_.get()); }

std::vector<bool> SimEnv::Milestones() const { return task_->Milestones(model_.get(), data_.get()); }

}  // namespace stwam::sim
