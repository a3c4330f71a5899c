#include "client/sim/tasks.h"

#include <algorithm>
#include <cmath>
#include <stdexcept>

namespace stwam::sim {

namespace {

constexpr double kPi = 3.14159265358979323846;

int Id(const mjModel* m, mjtObj type, const char* name) {
  const int id = mj_name2id(m, type, name);
  if (id < 0) throw std::runtime_error(std::string("scene has no object named '") + name + "'");
  return id;
}

std::array<double, 3> BodyPos(const mjData* d, int body) {
  return {d->xpos[3 * body], d->xpos[3 * body + 1], d->xpos[3 * body + 2]};
}

double Dist2(const std::array<double, 3>& a, const std::array<double, 3>& b) {
  return std::hypot(a[0] - b[0], a[1] - b[1]);
}

double Uniform(std::mt19937_64& rng, double lo, double hi) {
  return std::uniform_real_distribution<double>(lo, hi)(rng);
}

// Sets a free joint's pose: position and yaw about z.
void SetFreePose(const mjModel* m, mjData* d, int joint, double x, double y, double z, double yaw) {
  mjtNum* q = d->qpos + m->jnt_qposadr[joint];
  q[0] = x;
  q[1] = y;
  q[2] = z;
  q[3] = std::cos(yaw / 2);
  q[4] = 0;
  q[5] = 0;
  q[6] = std::sin(yaw / 2);
}

// Yaw about z of a body's frame.
double BodyYaw(const mjData* d, int body) {
  const mjtNum* r = d->xmat + 9 * body;
  return std::atan2(r[3], r[0]);
}

// Wraps an angle to [-period/2, period/2).
double Wrap(double a, double period) { return a - period * std::floor(a / period + 0.5); }

// Closed-loop motion primitive shared by the experts: a proportional step toward `target` (norm
// clipped to `max_step`), the gripper pointing down at `yaw`, and the gripper command.
struct Move {
  std::array<float, kActionDim> action{};
  double pos_error = 0;
  double yaw_error = 0;
};

Move MoveTo(const SimEnv& env, const std::array<double, 3>& target, double yaw, double gripper,
            double max_step = 0.02) {
  const Pose cur = env.EefPose();
  Move mv;
  double dp[3];
  for (int i = 0; i < 3; ++i) dp[i] = target[i] - cur.pos[i];
  const double n = std::sqrt(dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]);
  mv.pos_error = n;
  const double s = n > max_step ? max_step / n : 1.0;
  for (int i = 0; i < 3; ++i) mv.action[i] = static_cast<float>(dp[i] * s);
  auto dr = RotToAxisAngle(MulRot(DownRot(yaw), Transpose(cur.rot)));
  const double rn = std::sqrt(dr[0] * dr[0] + dr[1] * dr[1] + dr[2] * dr[2]);
  mv.yaw_error = rn;
  const double rs = rn > 0.15 ? 0.15 / rn : 1.0;
  for (int i = 0; i < 3; ++i) mv.action[3 + i] = static_cast<float>(dr[i] * rs);
  mv.action[6] = static_cast<float>(gripper);
  return mv;
}

// Approach of `point` (gripper down, yaw 0) through a funnel: the height kept above it shrinks from
// `height` (3.4 cm or more away horizontally) to 0 (within 4 mm), linearly between, so the
// demonstrated motion is continuous in the gripper position, with no hover-then-descend switch for
// a learned policy to detect. Sets `*arrived` once within 6 mm of the point.
Move FunnelTo(const SimEnv& env, const std::array<double, 3>& point, double height, double gripper, bool* arrived) {
  const auto eef = env.EefPose().pos;
  const double xy = Dist2(eef, point);
  const double above = height * std::clamp((xy - 0.004) / 0.03, 0.0, 1.0);
  const Move mv = MoveTo(env, {point[0], point[1], point[2] + above}, 0, gripper, above > 0.02 ? 0.02 : 0.015);
  *arrived = std::hypot(xy, eef[2] - point[2]) < 0.006;
  return mv;
}

// ---------------------------------------------------------------------------------------------
// pick_place

class PickPlaceTask : public Task {
 public:
  std::string name() const override { return "pick_place"; }
  std::string ObjectsXml() const override {
    return R"(
    <body name="cube" pos="0.3 0 0.02">
      <freejoint name="cube_joint"/>
      <geom name="cube" type="box" size="0.02 0.02 0.02" mass="0.05" rgba="0.85 0.12 0.1 1" condim="4"
            friction="1 0.01 0.0002"/>
    </body>
    <body name="plate" pos="0.35 0.15 0">
      <geom name="plate" type="cylinder" size="0.06 0.005" pos="0 0 0.005" rgba="0.12 0.28 0.85 1"/>
    </body>)";
  }
  void Bind(const mjModel* m) override {
    cube_ = Id(m, mjOBJ_BODY, "cube");
    plate_ = Id(m, mjOBJ_BODY, "plate");
    cube_joint_ = Id(m, mjOBJ_JOINT, "cube_joint");
    left_ = m->jnt_qposadr[Id(m, mjOBJ_JOINT, "finger_left")];
    right_ = m->jnt_qposadr[Id(m, mjOBJ_JOINT, "finger_right")];
  }
  std::string Randomize(std::mt19937_64& rng, mjModel* m, mjData* d) override {
    double cx, cy, px, py;
    do {
      cx = Uniform(rng, 0.24, 0.40);
      cy = Uniform(rng, -0.15, 0.15);
      px = Uniform(rng, 0.24, 0.40);
      py = Uniform(rng, -0.16, 0.16);
    } while (std::hypot(cx - px, cy - py) < 0.13);
    SetFreePose(m, d, cube_joint_, cx, cy, 0.0201, Uniform(rng, -kPi, kPi));
    m->body_pos[3 * plate_] = px;
    m->body_pos[3 * plate_ + 1] = py;
    return "put the red cube on the blue plate";
  }
  bool Success(const mjModel* m, const mjData* d) const override {
    const auto c = BodyPos(d, cube_), p = BodyPos(d, plate_);
    const double opening = d->qpos[left_] - d->qpos[right_];
    return Dist2(c, p) < 0.045 && c[2] - 0.02 < 0.01 + 0.015 && c[2] > 0.015 && opening > 0.05;
  }
  std::vector<std::string> MilestoneNames() const override { return {"lifted", "over_plate"}; }
  std::vector<bool> Milestones(const mjModel* m, const mjData* d) const override {
    const auto c = BodyPos(d, cube_);
    const bool lifted = c[2] > 0.02 + 0.025;
    return {lifted, lifted && Dist2(c, BodyPos(d, plate_)) < 0.045};
  }
  std::vector<int> ObjectGeoms(const mjModel* m) const override {
    return {Id(m, mjOBJ_GEOM, "cube"), Id(m, mjOBJ_GEOM, "plate")};
  }
  std::unique_ptr<Expert> MakeExpert() const override;

  int cube_ = -1, plate_ = -1, cube_joint_ = -1, left_ = -1, right_ = -1;
};

class PickPlaceExpert : public Expert {
 public:
  explicit PickPlaceExpert(const PickPlaceTask& t) : t_(t) {}
  std::array<float, kActionDim> Act(const SimEnv& env) override {
    const mjData* d = env.data();
    const auto cube = BodyPos(d, t_.cube_);
    const auto plate = BodyPos(d, t_.plate_);
    const double cube_yaw = Wrap(BodyYaw(d, t_.cube_), kPi / 2);
    const auto eef = env.EefPose().pos;
    constexpr double kHigh = 0.14;
    switch (phase_) {
      case kApproach: {
        const Move mv = MoveTo(env, {cube[0], cube[1], cube[2] + 0.10}, cube_yaw, -1);
        if (mv.pos_error < 0.012 && mv.yaw_error < 0.05) phase_ = kDescend;
        return mv.action;
      }
      case kDescend: {
        const Move mv = MoveTo(env, {cube[0], cube[1], std::max(cube[2], 0.017)}, cube_yaw, -1, 0.015);
        if (mv.pos_error < 0.006) {
          phase_ = kGrasp;
          timer_ = 0;
        }
        return mv.action;
      }
      case kGrasp: {
        Move mv = MoveTo(env, {cube[0], cube[1], std::max(cube[2], 0.017)}, cube_yaw, 1, 0.005);
        if (++timer_ >= 6) phase_ = kLift;
        return mv.action;
      }
      case kLift: {
        const Move mv = MoveTo(env, {eef[0], eef[1], kHigh}, grasp_yaw(env), 1);
        if (eef[2] > kHigh - 0.03) {
          // The cube must have come along; otherwise try again from the top.
          phase_ = cube[2] > 0.06 ? kTransport : kApproach;
        }
        return mv.action;
      }
      case kTransport: {
        if (cube[2] < 0.04) phase_ = kApproach;  // Dropped.
        const Move mv = MoveTo(env, {plate[0], plate[1], kHigh}, grasp_yaw(env), 1);
        if (Dist2(cube, plate) < 0.012) phase_ = kLower;
        return mv.action;
      }
      case kLower: {
        // Centre the cube (not the eef) over the plate.
        const std::array<double, 3> target = {eef[0] + plate[0] - cube[0], eef[1] + plate[1] - cube[1],
                                              eef[2] + (0.01 + 0.024) - cube[2]};
        const Move mv = MoveTo(env, target, grasp_yaw(env), 1, 0.015);
        if (cube[2] < 0.01 + 0.028) {
          phase_ = kRelease;
          timer_ = 0;
        }
        return mv.action;
      }
      case kRelease: {
        const Move mv = MoveTo(env, eef, grasp_yaw(env), -1, 0.0);
        if (++timer_ >= 6) phase_ = kRetreat;
        return mv.action;
      }
      case kRetreat:
      default:
        return MoveTo(env, {eef[0], eef[1], kHigh}, grasp_yaw(env), -1).action;
    }
  }

 private:
  // Keep the current yaw while holding the cube.
  double grasp_yaw(const SimEnv& env) const {
    const auto r = env.EefPose().rot;
    return std::atan2(r[3], r[0]);
  }
  enum Phase { kApproach, kDescend, kGrasp, kLift, kTransport, kLower, kRelease, kRetreat };
  const PickPlaceTask& t_;
  Phase phase_ = kApproach;
  int timer_ = 0;
};

std::unique_ptr<Expert> PickPlaceTask::MakeExpert() const { return std::make_unique<PickPlaceExpert>(*this); }

// ---------------------------------------------------------------------------------------------
// push

constexpr double kPuckRadius = 0.025;

class PushTask : public Task {
 public:
  std::string name() const override { return "push"; }
  std::string ObjectsXml() const override {
    return R"(
    <body name="puck" pos="0.3 0 0.02">
      <freejoint name="puck_joint"/>
      <geom name="puck" type="cylinder" size="0.025 0.02" mass="0.08" rgba="0.1 0.7 0.2 1" friction="0.4 0.005 0.0001"/>
    </body>
    <body name="target" pos="0.35 0.1 0">
      <geom name="target" type="cylinder" size="0.035 0.0008" pos="0 0 0.0008" rgba="0.95 0.85 0.1 1" class="visual"/>
    </body>)";
  }
  void Bind(const mjModel* m) override {
    puck_ = Id(m, mjOBJ_BODY, "puck");
    target_ = Id(m, mjOBJ_BODY, "target");
    puck_joint_ = Id(m, mjOBJ_JOINT, "puck_joint");
  }
  std::string Randomize(std::mt19937_64& rng, mjModel* m, mjData* d) override {
    double px, py, tx, ty;
    for (;;) {
      px = Uniform(rng, 0.26, 0.40);
      py = Uniform(rng, -0.12, 0.12);
      const double dist = Uniform(rng, 0.08, 0.15), ang = Uniform(rng, -kPi, kPi);
      tx = px + dist * std::cos(ang);
      ty = py + dist * std::sin(ang);
      // Target on the reachable part of the table, and room behind the puck for the pusher.
      const double bx = px - 0.075 * std::cos(ang), by = py - 0.075 * std::sin(ang);
      if (tx >= 0.24 && tx <= 0.42 && std::fabs(ty) <= 0.16 && bx >= 0.2 && bx <= 0.45 && std::fabs(by) <= 0.2) break;
    }
    SetFreePose(m, d, puck_joint_, px, py, 0.0201, 0);
    m->body_pos[3 * target_] = tx;
    m->body_pos[3 * target_ + 1] = ty;
    start_ = {px, py, 0.0201};
    start_distance_ = std::hypot(tx - px, ty - py);
    return "push the green puck onto the yellow target";
  }
  bool Success(const mjModel* m, const mjData* d) const override {
    return Dist2(BodyPos(d, puck_), BodyPos(d, target_)) < 0.03;
  }
  std::vector<std::string> MilestoneNames() const override { return {"moved", "halfway"}; }
  std::vector<bool> Milestones(const mjModel* m, const mjData* d) const override {
    const auto p = BodyPos(d, puck_);
    return {Dist2(p, start_) > 0.01, Dist2(p, BodyPos(d, target_)) < 0.5 * start_distance_};
  }
  std::vector<int> ObjectGeoms(const mjModel* m) const override {
    return {Id(m, mjOBJ_GEOM, "puck"), Id(m, mjOBJ_GEOM, "target")};
  }
  std::unique_ptr<Expert> MakeExpert() const override;

  int puck_ = -1, target_ = -1, puck_joint_ = -1;
  std::array<double, 3> start_{};  // The puck's starting position, for the milestones.
  double start_distance_ = 0;
};

class PushExpert : public Expert {
 public:
  explicit PushExpert(const PushTask& t) : t_(t) {}
  std::array<float, kActionDim> Act(const SimEnv& env) override {
    const mjData* d = env.data();
    const auto p = BodyPos(d, t_.puck_);
    const auto g = BodyPos(d, t_.target_);
    const auto eef = env.EefPose().pos;
    double dx = g[0] - p[0], dy = g[1] - p[1];
    const double dist = std::hypot(dx, dy);
    if (dist > 1e-6) {
      dx /= dist;
      dy /= dist;
    }
    constexpr double kPushZ = 0.022, kHigh = 0.08;
    // Where the pusher (the closed fingers, ~1 cm half width) should stand behind the puck.
    auto behind = [&](double gap) {
      return std::array<double, 3>{p[0] - dx * (kPuckRadius + gap), p[1] - dy * (kPuckRadius + gap), kPushZ};
    };
    switch (phase_) {
      case kUp: {
        const Move mv = MoveTo(env, {eef[0], eef[1], kHigh}, 0, 1);
        if (eef[2] > kHigh - 0.015) phase_ = kApproach;
        return mv.action;
      }
      case kApproach: {
        bool arrived = false;
        const Move mv = FunnelTo(env, behind(0.045), kHigh - kPushZ, 1, &arrived);
        if (arrived) phase_ = kPush;
        return mv.action;
      }
      case kPush: {
        if (dist < 0.012) {
          phase_ = kDone;
          return MoveTo(env, eef, 0, 1, 0).action;
        }
        // Off the push line, or no longer behind the puck: back off and line up again.
        const double vx = eef[0] - p[0], vy = eef[1] - p[1];
        const double lateral = std::fabs(vx * dy - vy * dx), along = -(vx * dx + vy * dy);
        if (lateral > 0.014 || along < kPuckRadius - 0.004) {
          phase_ = kUp;
          return MoveTo(env, {eef[0] - dx * 0.01, eef[1] - dy * 0.01, kHigh}, 0, 1).action;
        }
        // Aim through the puck centre, a little past contact; slow down near the target.
        const double lead = std::min(0.015, 0.004 + dist * 0.5);
        auto aim = behind(0.01 - lead);
        return MoveTo(env, aim, 0, 1, 0.008).action;
      }
      case kDone:
      default:
        if (dist > 0.02) phase_ = kUp;
        return MoveTo(env, {eef[0], eef[1], eef[2]}, 0, 1, 0).action;
    }
  }

 private:
  enum Phase { kUp, kApproach, kPush, kDone };
  const PushTask& t_;
  Phase phase_ = kUp;
};

std::unique_ptr<Expert> PushTask::MakeExpert() const { return std::make_unique<PushExpert>(*this); }

// ---------------------------------------------------------------------------------------------
// open_drawer

class DrawerTask : public Task {
 public:
  std::string name() const override { return "open_drawer"; }
  std::string AssetsXml() const override {
    return R"(
    <material name="mat_cabinet" rgba="0.55 0.36 0.2 1" specular="0.1"/>
    <material name="mat_drawer" rgba="0.78 0.62 0.42 1" specular="0.1"/>
    <material name="mat_handle" rgba="0.2 0.2 0.22 1" specular="0.5"/>)";
  }
  std::string ObjectsXml() const override {
    // Cabinet frame at the table top; the drawer opens toward the robot (-x). Collision bits:
    // cabinet contype 2, drawer contype 4, both conaffinity 1, so each collides with the gripper
    // (1/1) but not with the other (the slide joint alone carries the drawer).
    return R"(
    <body name="cabinet" pos="0.52 0 0">
      <geom name="cab_bottom" type="box" pos="0 0 0.005" size="0.1 0.13 0.005" material="mat_cabinet" contype="2" conaffinity="1"/>
      <geom name="cab_top" type="box" pos="0 0 0.125" size="0.1 0.13 0.005" material="mat_cabinet" contype="2" conaffinity="1"/>
      <geom name="cab_left" type="box" pos="0 0.125 0.065" size="0.1 0.005 0.055" material="mat_cabinet" contype="2" conaffinity="1"/>
      <geom name="cab_right" type="box" pos="0 -0.125 0.065" size="0.1 0.005 0.055" material="mat_cabinet" contype="2" conaffinity="1"/>
      <geom name="cab_back" type="box" pos="0.095 0 0.065" size="0.005 0.12 0.055" material="mat_cabinet" contype="2" conaffinity="1"/>
      <body name="drawer" pos="0 0 0.011">
        <joint name="drawer_slide" type="slide" axis="-1 0 0" range="0 0.16" damping="2" frictionloss="0.3" armature="0.05"/>
        <inertial pos="0 0 0.04" mass="0.3" diaginertia="0.002 0.002 0.002"/>
        <geom name="drawer_bottom" type="box" pos="0 0 0.005" size="0.09 0.115 0.005" material="mat_drawer" mass="0" contype="4" conaffinity="1"/>
        <geom name="drawer_front" type="box" pos="-0.095 0 0.05" size="0.005 0.118 0.05" material="mat_drawer" mass="0" contype="4" conaffinity="1"/>
        <geom name="drawer_left" type="box" pos="0 0.11 0.04" size="0.09 0.005 0.035" material="mat_drawer" mass="0" contype="4" conaffinity="1"/>
        <geom name="drawer_right" type="box" pos="0 -0.11 0.04" size="0.09 0.005 0.035" material="mat_drawer" mass="0" contype="4" conaffinity="1"/>
        <geom name="drawer_back" type="box" pos="0.08 0 0.04" size="0.005 0.105 0.035" material="mat_drawer" mass="0" contype="4" conaffinity="1"/>
        <geom name="handle" type="capsule" fromto="-0.15 -0.05 0.06 -0.15 0.05 0.06" size="0.008" material="mat_handle" mass="0" contype="4" conaffinity="1"/>
        <geom name="handle_post_l" type="box" pos="-0.125 0.045 0.06" size="0.025 0.006 0.006" material="mat_handle" mass="0" contype="4" conaffinity="1"/>
        <geom name="handle_post_r" type="box" pos="-0.125 -0.045 0.06" size="0.025 0.006 0.006" material="mat_handle" mass="0" contype="4" conaffinity="1"/>
      </body>
    </body>)";
  }
  void Bind(const mjModel* m) override {
    cabinet_ = Id(m, mjOBJ_BODY, "cabinet");
    handle_ = Id(m, mjOBJ_GEOM, "handle");
    slide_ = m->jnt_qposadr[Id(m, mjOBJ_JOINT, "drawer_slide")];
  }
  std::string Randomize(std::mt19937_64& rng, mjModel* m, mjData* d) override {
    m->body_pos[3 * cabinet_] = Uniform(rng, 0.50, 0.55);
    m->body_pos[3 * cabinet_ + 1] = Uniform(rng, -0.12, 0.12);
    d->qpos[slide_] = Uniform(rng, 0.0, 0.02);
    start_ = d->qpos[slide_];
    return "open the drawer";
  }
  bool Success(const mjModel* m, const mjData* d) const override { return d->qpos[slide_] >= 0.10; }
  std::vector<std::string> MilestoneNames() const override { return {"moved", "half_open"}; }
  std::vector<bool> Milestones(const mjModel* m, const mjData* d) const override {
    return {d->qpos[slide_] > start_ + 0.02, d->qpos[slide_] >= 0.05};
  }
  std::vector<int> ObjectGeoms(const mjModel* m) const override {
    std::vector<int> g;
    for (const char* n : {"cab_bottom", "cab_top", "cab_left", "cab_right", "cab_back", "drawer_bottom", "drawer_front",
                          "drawer_left", "drawer_right", "drawer_back", "handle", "handle_post_l", "handle_post_r"}) {
      g.push_back(Id(m, mjOBJ_GEOM, n));
    }
    return g;
  }
  std::unique_ptr<Expert> MakeExpert() const override;

  int cabinet_ = -1, handle_ = -1, slide_ = -1;
  double start_ = 0;  // The drawer's starting opening, for the milestones.
};

class DrawerExpert : public Expert {
 public:
  explicit DrawerExpert(const DrawerTask& t) : t_(t) {}
  std::array<float, kActionDim> Act(const SimEnv& env) override {
    const mjData* d = env.data();
    const std::array<double, 3> h = {d->geom_xpos[3 * t_.handle_], d->geom_xpos[3 * t_.handle_ + 1],
                                     d->geom_xpos[3 * t_.handle_ + 2]};
    const auto eef = env.EefPose().pos;
    // The closed fingers hook into the gap between the bar and the drawer front.
    const std::array<double, 3> hook = {h[0] + 0.025, h[1], h[2] - 0.002};
    switch (phase_) {
      case kApproach: {
        // A funnel: with the old hover-then-descend approach the learned policy hovered over the
        // handle and never committed to the descent.
        bool arrived = false;
        const Move mv = FunnelTo(env, hook, 0.09, 1, &arrived);
        if (arrived) phase_ = kPull;
        return mv.action;
      }
      case kPull: {
        if (d->qpos[t_.slide_] >= 0.125) phase_ = kRetreat;
        // Lost the handle (slipped over it): start again.
        if (eef[2] > hook[2] + 0.025 || eef[0] > hook[0] + 0.02) phase_ = kApproach;
        return MoveTo(env, {hook[0] - 0.03, hook[1], hook[2]}, 0, 1, 0.01).action;
      }
      case kRetreat:
      default:
        return MoveTo(env, {eef[0] + 0.01, eef[1], hook[2] + 0.1}, 0, 1).action;
    }
  }

 private:
  enum Phase { kApproach, kPull, kRetreat };
  const DrawerTask& t_;
  Phase phase_ = kApproach;
};

std::unique_ptr<Expert> DrawerTask::MakeExpert() const { return std::make_unique<DrawerExpert>(*this); }

}  // namespace

std::vector<std::string> TaskNames() { return {"pick_place", "push", "open_drawer"}; }

std::unique_ptr<Task> MakeTask(const std::string& name) {
  if (name == "pick_place") return std::make_unique<PickPlaceTask>();
  if (name == "push") return std::make_unique<PushTask>();
  if (name == "open_drawer") return std::make_unique<DrawerTask>();
  std::string known;
  for (const auto& n : TaskNames()) known += (known.empty() ? "" : ", ") + n;
  throw std::invalid_argument("unknown task '" + name + "' (known: " + known + ")");
}

}  // namespace stwam::sim
