#include "client/piper/piper_controller.h"

#include <algorithm>
#include <cmath>
#include <condition_variable>
#include <mutex>
#include <stdexcept>
#include <thread>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace stwam::piper {
namespace {

using Clock = std::chrono::steady_clock;
constexpr double kPi = 3.14159265358979323846;

double Seconds(Clock::duration d) { return std::chrono::duration<double>(d).count(); }

// Updates `arm` from one received frame; malformed frames are counted and ignored.
void ApplyFeedback(const CanFrame& f, ArmState* arm, int64_t* malformed) {
  if (f.id == kIdArmStatus) {
    if (auto s = DecodeArmStatus(f); s.ok()) {
      arm->status = *s;
      arm->have_status = true;
      return;
    }
  } else if (f.id >= kIdJointFeedback12 && f.id < kIdJointFeedback12 + 3) {
    if (auto p = DecodeJointPair(kIdJointFeedback12, f); p.ok()) {
      arm->q[2 * p->pair] = p->first;
      arm->q[2 * p->pair + 1] = p->second;
      arm->joint_frames_mask |= 1 << p->pair;
      if (arm->joint_frames_mask == 7) arm->last_joint_feedback = Clock::now();
      return;
    }
  } else if (f.id >= kIdEndPoseFeedbackXY && f.id < kIdEndPoseFeedbackXY + 3) {
    if (DecodeEndPoseFrame(kIdEndPoseFeedbackXY, f, &arm->pose).ok()) {
      arm->pose_frames_mask |= 1 << (f.id - kIdEndPoseFeedbackXY);
      if (arm->pose_frames_mask == 7) arm->last_pose_feedback = Clock::now();
      return;
    }
  } else if (f.id == kIdGripperFeedback) {
    if (auto g = DecodeGripperFeedback(f); g.ok()) {
      arm->gripper_m = g->stroke_m;
      return;
    }
  } else if (f.id >= kIdMotorLowSpeed1 && f.id < kIdMotorLowSpeed1 + 6) {
    if (auto m = DecodeMotorLowSpeed(f); m.ok()) {
      arm->motor_status[m->motor - 1] = m->status;
      arm->motor_status_mask |= 1 << (m->motor - 1);
      return;
    }
  } else {
    return;  // Other feedback (high-speed motor data) is not needed by the loop.
  }
  ++*malformed;
}

}  // namespace

bool ArmState::AllMotorsEnabled() const {
  if (motor_status_mask != 0x3F) return false;
  for (uint8_t s : motor_status)
    if (!(s & kMotorEnabledBit)) return false;
  return true;
}

bool ArmState::AllMotorsDisabled() const {
  if (motor_status_mask != 0x3F) return false;
  for (uint8_t s : motor_status)
    if (s & kMotorEnabledBit) return false;
  return true;
}

uint8_t ArmState::MotorErrors() const {
  uint8_t e = 0;
  for (uint8_t s : motor_status) e |= s & kMotorErrorBits;
  return e;
}

absl::StatusOr<ActionSpace> ParseActionSpace(const std::string& name) {
  if (name == "joint") return ActionSpace::kJoint;
  if (name == "eef_delta") return ActionSpace::kEefDelta;
  return absl::InvalidArgumentError(absl::StrCat("--action_space must be joint or eef_delta, got '", name, "'"));
}

absl::StatusOr<GripperUnits> ParseGripperUnits(const std::string& name) {
  if (name == "signed") return GripperUnits::kSigned;
  if (name == "meters") return GripperUnits::kMeters;
  return absl::InvalidArgumentError(absl::StrCat("--gripper_units must be signed or meters, got '", name, "'"));
}

Command PoseToCommand(const EndPose& p) { return {p.x, p.y, p.z, p.rx, p.ry, p.rz}; }

EndPose CommandToPose(const Command& c) {
  EndPose p;
  p.x = c[0];
  p.y = c[1];
  p.z = c[2];
  p.rx = c[3];
  p.ry = c[4];
  p.rz = c[5];
  return p;
}

double WrapAngle(double a) { return std::remainder(a, 2 * kPi); }

std::vector<float> StateFromArm(const ArmState& arm, GripperUnits units, double gripper_max_m, int state_dim,
                                ActionSpace space) {
  std::vector<float> s(static_cast<size_t>(std::max(state_dim, 7)), 0.f);
  const Command v = space == ActionSpace::kEefDelta ? PoseToCommand(arm.pose) : arm.q;
  for (int j = 0; j < 6; ++j) s[j] = static_cast<float>(v[j]);
  s[6] = static_cast<float>(units == GripperUnits::kSigned ? 1.0 - 2.0 * arm.gripper_m / gripper_max_m : arm.gripper_m);
  return s;
}

void TargetsFromAction(const std::vector<float>& action, GripperUnits units, double gripper_max_m, Joints* q,
                       double* gripper_m) {
  for (int j = 0; j < 6; ++j) (*q)[j] = action[j];
  *gripper_m = units == GripperUnits::kSigned ? gripper_max_m * (1.0 - action[6]) / 2.0 : action[6];
}

bool EefTargetFromAction(const std::vector<float>& action, const EndPose& measured, const EefLimits& limits,
                         GripperUnits units, double gripper_max_m, EndPose* target, double* gripper_m) {
  double d[6];
  for (int k = 0; k < 6; ++k) d[k] = action[k];
  bool limited = false;
  // Translation: scaled as a vector (keeps the direction); rotation: the three angles scaled
  // together so that none exceeds the limit.
  const double norm = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
  if (norm > limits.max_delta_m) {
    for (int k = 0; k < 3; ++k) d[k] *= limits.max_delta_m / norm;
    limited = true;
  }
  const double rmax = std::max({std::abs(d[3]), std::abs(d[4]), std::abs(d[5])});
  if (rmax > limits.max_delta_rad) {
    for (int k = 3; k < 6; ++k) d[k] *= limits.max_delta_rad / rmax;
    limited = true;
  }
  Command t = PoseToCommand(measured);
  for (int k = 0; k < 6; ++k) t[k] += d[k];
  for (int k = 3; k < 6; ++k) t[k] = WrapAngle(t[k]);
  *target = CommandToPose(t);
  *gripper_m = units == GripperUnits::kSigned ? gripper_max_m * (1.0 - action[6]) / 2.0 : action[6];
  return limited;
}

const char* StopReasonName(StopReason r) {
  switch (r) {
    case StopReason::kCompleted:
      return "completed";
    case StopReason::kOperatorStop:
      return "operator stop";
    case StopReason::kEmergencyStop:
      return "emergency stop";
    case StopReason::kWatchdog:
      return "watchdog";
    case StopReason::kArmFault:
      return "arm fault";
    case StopReason::kPolicyError:
      return "policy error";
    case StopReason::kBusError:
      return "bus error";
    case StopReason::kNotConfirmed:
      return "not confirmed";
  }
  return "?";
}

PiperController::PiperController(CanBus* bus, std::vector<Camera*> cameras, const v1::PolicyInfo& info,
                                 client::ChunkSource* source, const ControllerOptions& options)
    : bus_(bus), cameras_(std::move(cameras)), info_(info), source_(source), options_(options) {
  const bool eef = options.action_space == ActionSpace::kEefDelta;
  if (info.action_dim() != 7) {
    throw std::invalid_argument(absl::StrCat(
        "the served model has action_dim ", info.action_dim(), "; the ",
        eef ? "eef_delta action space needs 7 (6 pose deltas" : "joint action space needs 7 (6 joints", " + gripper)"));
  }
  if (info.state_dim() < 7) {
    throw std::invalid_argument(absl::StrCat("the served model has state_dim ", info.state_dim(), "; at least 7 (6 ",
                                             eef ? "pose values" : "joints", " + gripper) needed"));
  }
  if (eef) {
    const EefLimits& e = options.eef;
    if (!(e.max_delta_m > 0) || !(e.max_delta_rad > 0) || !(e.max_linear_velocity > 0) ||
        !(e.max_angular_velocity > 0)) {
      throw std::invalid_argument(
          "eef max_delta_m, max_delta_rad, max_linear_velocity and max_angular_velocity must be > 0");
    }
    for (int k = 0; k < 3; ++k) {
      if (!(e.workspace_lower[k] < e.workspace_upper[k]) || !std::isfinite(e.workspace_lower[k]) ||
          !std::isfinite(e.workspace_upper[k])) {
        throw std::invalid_argument(absl::StrCat("workspace ", std::string(1, "xyz"[k]), " range [",
                                                 e.workspace_lower[k], ", ", e.workspace_upper[k],
                                                 "] is empty or not finite"));
      }
    }
  }
  if (static_cast<int>(cameras_.size()) != info.cameras_size()) {
    throw std::invalid_argument(absl::StrCat("the server has ", info.cameras_size(), " cameras, ", cameras_.size(),
                                             " camera sources were given"));
  }
  if (!(options.servo_hz >= 1 && options.servo_hz <= 2000)) throw std::invalid_argument("servo_hz must be 1..2000");
  if (!(options.max_joint_velocity > 0) || !(options.max_gripper_velocity > 0)) {
    throw std::invalid_argument("max_joint_velocity and max_gripper_velocity must be > 0");
  }
  for (int j = 0; j < 6; ++j) {
    if (!(options.limits.lower[j] + options.limit_margin < options.limits.upper[j] - options.limit_margin)) {
      throw std::invalid_argument(
          absl::StrCat("limit_margin ", options.limit_margin, " leaves no range for joint ", j + 1));
    }
  }
  if (options.limit_margin < 0) throw std::invalid_argument("limit_margin must be >= 0");
  if (options.watchdog_disable < options.watchdog_hold) {
    throw std::invalid_argument("watchdog_disable must be >= watchdog_hold");
  }
  if (info.control_hz() <= 0) throw std::invalid_argument("the server reports control_hz <= 0");
}

RunResult PiperController::Run() {
  const ControllerOptions& o = options_;
  const bool eef = o.action_space == ActionSpace::kEefDelta;
  RunResult result;
  ArmState arm;
  int64_t malformed = 0;
  std::string bus_error;

  auto send = [&](const CanFrame& f) {
    if (o.dry_run) return;
    if (absl::Status st = bus_->Send(f); !st.ok() && bus_error.empty()) bus_error = std::string(st.message());
  };
  auto drain = [&](std::chrono::microseconds first_wait) {
    for (int n = 0; n < 1000; ++n) {
      auto f = bus_->Receive(n == 0 ? first_wait : std::chrono::microseconds(0));
      if (!f.ok()) {
        if (bus_error.empty()) bus_error = std::string(f.status().message());
        return;
      }
      if (!f->has_value()) return;
      ApplyFeedback(**f, &arm, &malformed);
    }
  };
  // Sends disable until the arm reports all motors off (at most startup_timeout).
  auto disable = [&]() {
    const auto deadline = Clock::now() + o.startup_timeout;
    auto next_send = Clock::now();
    while (Clock::now() < deadline) {
      if (!o.dry_run && Clock::now() >= next_send) {
        send(EncodeMotorEnable({kAllMotors, false}));
        next_send = Clock::now() + std::chrono::milliseconds(20);
      }
      drain(std::chrono::milliseconds(5));
      if (arm.AllMotorsDisabled()) break;
    }
    result.motors_disabled = arm.AllMotorsDisabled();
  };
  auto finish = [&](StopReason r, std::string msg) {
    result.reason = r;
    result.message = std::move(msg);
    result.final_state = arm;
    return result;
  };

  // 1. Healthy feedback before anything else.
  auto complete = [&] {
    return arm.have_status && arm.joint_frames_mask == 7 && arm.motor_status_mask == 0x3F &&
           (!eef || arm.pose_frames_mask == 7);
  };
  const auto startup_deadline = Clock::now() + o.startup_timeout;
  while (Clock::now() < startup_deadline && !complete()) drain(std::chrono::milliseconds(10));
  if (!complete()) {
    return finish(StopReason::kBusError,
                  absl::StrCat("no complete feedback (status 0x2A1, joints 0x2A5-0x2A7, ",
                               eef ? "end pose 0x2A2-0x2A4, " : "", "motors 0x261-0x266) within ",
                               o.startup_timeout.count(), " ms", bus_error.empty() ? "" : ": " + bus_error));
  }
  if (arm.status.arm_status == kArmEmergencyStop && o.clear_estop && !o.dry_run) {
    send(EncodeEmergency(EmergencyAction::kReset));
    const auto d = Clock::now() + o.startup_timeout;
    while (Clock::now() < d && arm.status.arm_status == kArmEmergencyStop) drain(std::chrono::milliseconds(10));
  }
  if (IsFault(arm.status) || arm.MotorErrors()) {
    result.motors_disabled = arm.AllMotorsDisabled();
    return finish(StopReason::kArmFault,
                  absl::StrCat("the arm reports a fault before start: ", DescribeArmStatus(arm.status),
                               ", motor error bits 0x", absl::Hex(arm.MotorErrors())));
  }

  // 2. The operator.
  if (o.confirm && !o.confirm(arm)) {
    result.motors_disabled = arm.AllMotorsDisabled();
    return finish(StopReason::kNotConfirmed, "the operator did not confirm; nothing was sent");
  }

  // 3. Enable (not in a dry run: the arm stays as it is).
  if (!o.dry_run) {
    const auto d = Clock::now() + o.startup_timeout;
    auto next_send = Clock::now();
    while (Clock::now() < d && !arm.AllMotorsEnabled() && bus_error.empty()) {
      if (Clock::now() >= next_send) {
        send(EncodeMotorEnable({kAllMotors, true}));
        next_send = Clock::now() + std::chrono::milliseconds(20);
      }
      drain(std::chrono::milliseconds(5));
    }
    if (!arm.AllMotorsEnabled()) {
      disable();
      return finish(StopReason::kBusError,
                    absl::StrCat("the motors did not report enabled within ", o.startup_timeout.count(), " ms",
                                 bus_error.empty() ? "" : ": " + bus_error));
    }
  }

  // 4. The policy thread: one observation per control step, targets into `slot`.
  struct Target {
    int64_t seq = 0;
    int64_t step = 0;
    Command v{};  // Joints, or the pose (kEefDelta).
    double gripper_m = 0;
  };
  std::mutex mu;
  Target slot;                       // Guarded by mu.
  int64_t taken_seq = 0;             // The last seq the servo loop took: it writes it under mu.
  std::condition_variable taken_cv;  // Signalled when taken_seq changes.
  constexpr auto kTakeWait = std::chrono::seconds(1);
  ArmState shared_arm = arm;         // Guarded by mu: the servo loop's view, for observations.
  bool policy_done = false;          // Guarded by mu.
  absl::Status policy_status;        // Guarded by mu.
  client::ExecutorStats exec_stats;  // Guarded by mu.
  int64_t delta_clamps = 0;          // Guarded by mu.
  std::atomic<bool> policy_stop{false};
  const double control_period = 1.0 / info_.control_hz();

  std::thread policy([&] {
    absl::Status status;
    std::unique_ptr<client::ChunkExecutor> executor;
    try {
      executor = std::make_unique<client::ChunkExecutor>(source_, info_.action_dim(), info_.action_horizon(),
                                                         info_.replan_steps(), o.executor);
    } catch (const std::exception& e) {
      status = absl::InvalidArgumentError(e.what());
    }
    auto next = Clock::now();
    for (int64_t t = 0; status.ok() && !policy_stop && (o.max_steps == 0 || t < o.max_steps); ++t) {
      ArmState a;
      {
        std::lock_guard<std::mutex> lock(mu);
        a = shared_arm;
      }
      std::vector<RgbImage> images(cameras_.size());
      std::vector<client::RgbView> views;
      for (size_t i = 0; i < cameras_.size() && status.ok(); ++i) {
        auto img = cameras_[i]->Read();
        if (!img.ok()) {
          status = img.status();
          break;
        }
        images[i] = std::move(*img);
        views.push_back({images[i].data.data(), images[i].width, images[i].height});
      }
      if (!status.ok()) break;
      std::optional<uint64_t> seed;
      if (o.act_seed) seed = *o.act_seed + static_cast<uint64_t>(t);
      auto obs = client::BuildObservation(
          info_, t, views, StateFromArm(a, o.gripper_units, o.limits.gripper_max_m, info_.state_dim(), o.action_space),
          o.encode, seed);
      if (!obs.ok()) {
        status = obs.status();
        break;
      }
      auto action = executor->Step(*obs);
      if (!action.ok()) {
        status = action.status();
        break;
      }
      Target tg;
      tg.step = t;
      bool limited = false;
      if (eef) {
        // The delta is relative to the pose the observation's state reported.
        EndPose p;
        limited =
            EefTargetFromAction(*action, a.pose, o.eef, o.gripper_units, o.limits.gripper_max_m, &p, &tg.gripper_m);
        tg.v = PoseToCommand(p);
      } else {
        TargetsFromAction(*action, o.gripper_units, o.limits.gripper_max_m, &tg.v, &tg.gripper_m);
      }
      bool finite = std::isfinite(tg.gripper_m);
      for (double v : tg.v) finite &= std::isfinite(v);
      if (!finite) {
        status = absl::InternalError(absl::StrCat("non-finite action at step ", t));
        break;
      }
      {
        // A servo loop starved of CPU may not have taken the previous target yet: wait for it (a
        // bounded while, so a stalled servo loop cannot stall the policy) rather than overwrite it,
        // which would lose a step (in eef_delta a lost delta).
        std::unique_lock<std::mutex> lock(mu);
        const auto give_up = Clock::now() + kTakeWait;
        while (taken_seq != slot.seq && !policy_stop && Clock::now() < give_up) {
          taken_cv.wait_for(lock, std::chrono::milliseconds(5));
        }
        tg.seq = slot.seq + 1;
        slot = tg;
        exec_stats = executor->stats();
        delta_clamps += limited;
      }
      const auto period = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(control_period));
      next += period;
      // Late (a query): keep the period from here, do not rush. Publishing the next step at once
      // would overwrite this target before the servo loop took it (a lost step; in eef_delta a
      // lost delta).
      const auto now = Clock::now();
      if (next < now) next = now + period;
      while (!policy_stop && Clock::now() < next) {
        std::this_thread::sleep_for(std::min<Clock::duration>(next - Clock::now(), std::chrono::milliseconds(5)));
      }
    }
    executor.reset();  // Waits for a prefetch still in flight.
    std::lock_guard<std::mutex> lock(mu);
    policy_done = true;
    policy_status = status;
  });

  // 5. The servo loop.
  const auto tick = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(1.0 / o.servo_hz));
  const double max_step = o.max_joint_velocity / o.servo_hz;
  const double max_lin_step = o.eef.max_linear_velocity / o.servo_hz;
  const double max_ang_step = o.eef.max_angular_velocity / o.servo_hz;
  const double max_grip_step = o.max_gripper_velocity / o.servo_hz;
  Joints lo, hi;
  for (int j = 0; j < 6; ++j) {
    lo[j] = o.limits.lower[j] + o.limit_margin;
    hi[j] = o.limits.upper[j] - o.limit_margin;
  }
  // kEefDelta keeps the command's angles unwrapped within a segment (so interpolation never jumps
  // at +-pi) and wraps them for sending.
  auto as_sent = [&](const Command& c) {
    Command out = c;
    if (eef)
      for (int k = 3; k < 6; ++k) out[k] = WrapAngle(out[k]);
    return out;
  };
  Command cmd = eef ? PoseToCommand(arm.pose) : arm.q;
  Command seg_start = cmd, seg_target = cmd;
  double grip = std::clamp(arm.gripper_m, 0.0, o.limits.gripper_max_m), grip_start = grip, grip_target = grip;
  const auto run_start = Clock::now();
  auto seg_t0 = run_start, last_target = run_start;
  bool holding = false;
  StopReason reason = StopReason::kCompleted;
  std::string message;
  auto next_tick = Clock::now();
  MotionControl mc;
  mc.move_mode = eef ? kMoveModeP : kMoveModeJ;
  mc.speed_percent = o.speed_percent;
  Target taken;  // The target taken this tick (seq 0: none), reported outside the lock.

  for (;; ++result.servo_ticks) {
    drain(std::chrono::microseconds(0));
    const auto now = Clock::now();
    bool done = false;
    absl::Status pst;
    {
      std::lock_guard<std::mutex> lock(mu);
      shared_arm = arm;
      done = policy_done;
      pst = policy_status;
      result.executor = exec_stats;
      result.delta_clamps = delta_clamps;
      taken.seq = 0;
      if (slot.seq != taken_seq) {
        taken_seq = slot.seq;
        taken_cv.notify_one();
        taken = slot;
        result.steps++;
        if (eef) {
          // Go the short way round to each target angle.
          for (int k = 3; k < 6; ++k) cmd[k] = WrapAngle(cmd[k]);
        }
        seg_start = cmd;
        seg_target = slot.v;
        if (eef)
          for (int k = 3; k < 6; ++k) seg_target[k] = cmd[k] + WrapAngle(slot.v[k] - cmd[k]);
        grip_start = grip;
        grip_target = slot.gripper_m;
        seg_t0 = last_target = now;
        if (holding) message += absl::StrCat("; targets resumed after ", Seconds(now - run_start), " s");
        holding = false;
      }
    }
    if (taken.seq != 0 && o.on_target) o.on_target(taken.step, taken.v, taken.gripper_m);
    if (!bus_error.empty()) {
      reason = StopReason::kBusError;
      message = bus_error;
      break;
    }
    if (now - arm.last_joint_feedback > o.feedback_timeout) {
      reason = StopReason::kBusError;
      message = absl::StrCat("no joint feedback for ", Seconds(now - arm.last_joint_feedback), " s");
      break;
    }
    if (eef && now - arm.last_pose_feedback > o.feedback_timeout) {
      reason = StopReason::kBusError;
      message = absl::StrCat("no end-pose feedback for ", Seconds(now - arm.last_pose_feedback), " s");
      break;
    }
    if (IsFault(arm.status) || arm.MotorErrors()) {
      reason = StopReason::kArmFault;
      message = absl::StrCat(DescribeArmStatus(arm.status), ", motor error bits 0x", absl::Hex(arm.MotorErrors()));
      break;
    }
    if (estop_requested_) {
      reason = StopReason::kEmergencyStop;
      message = "emergency stop requested";
      break;
    }
    if (stop_requested_) {
      reason = StopReason::kOperatorStop;
      message = "stop requested";
      break;
    }
    const auto since = now - last_target;
    if (done && taken_seq == slot.seq) {
      if (pst.ok()) {
        reason = StopReason::kCompleted;
        message = absl::StrCat(result.steps, " control steps");
        break;
      }
      // The policy failed (e.g. the server went away): no target will come. Hold as the watchdog
      // would and disable no sooner than it would: a disabled Piper drops.
      if (taken_seq == 0 || since > o.watchdog_disable) {
        reason = StopReason::kPolicyError;
        message = absl::StrCat(pst.ToString(), taken_seq == 0 ? "" : absl::StrCat(" (held ", Seconds(since), " s)"));
        break;
      }
      if (!holding) {
        holding = true;
        result.watchdog_held = true;
        seg_start = seg_target = cmd;
        grip_start = grip_target = grip;
      }
    }
    // Watchdog.
    if (taken_seq == 0) {
      if (since > o.first_chunk_timeout) {
        reason = StopReason::kWatchdog;
        message = absl::StrCat("no first action within ", o.first_chunk_timeout.count(), " ms");
        break;
      }
    } else if (since > o.watchdog_disable) {
      reason = StopReason::kWatchdog;
      message = absl::StrCat("no new target for ", Seconds(since), " s (hold after ", o.watchdog_hold.count(),
                             " ms, disable after ", o.watchdog_disable.count(), " ms)");
      break;
    } else if (since > o.watchdog_hold && !holding) {
      holding = true;
      result.watchdog_held = true;
      seg_start = seg_target = cmd;  // Freeze where the command is now.
      grip_start = grip_target = grip;
    }

    // Interpolate towards the newest target over one control period, then clamp.
    const double alpha = std::clamp(Seconds(now - seg_t0) / control_period, 0.0, 1.0);
    bool pos_clamped = false, vel_clamped = false;
    Command desired;
    for (int k = 0; k < 6; ++k) desired[k] = seg_start[k] + (seg_target[k] - seg_start[k]) * alpha;
    if (!eef) {
      for (int j = 0; j < 6; ++j) {
        if (desired[j] < lo[j] || desired[j] > hi[j]) {
          desired[j] = std::clamp(desired[j], lo[j], hi[j]);
          pos_clamped = true;
        }
        double step = desired[j] - cmd[j];
        if (std::abs(step) > max_step) {
          step = std::copysign(max_step, step);
          vel_clamped = true;
        }
        // The hard limits bound the command even while it converges from a start pose outside the
        // margin (the real arm rests at J2 = J3 = 0, on their limits).
        cmd[j] = std::clamp(cmd[j] + step, o.limits.lower[j], o.limits.upper[j]);
      }
    } else {
      // Position: into the workspace box, then at most max_lin_step along the straight line.
      double d[3], norm2 = 0;
      for (int k = 0; k < 3; ++k) {
        if (desired[k] < o.eef.workspace_lower[k] || desired[k] > o.eef.workspace_upper[k]) {
          desired[k] = std::clamp(desired[k], o.eef.workspace_lower[k], o.eef.workspace_upper[k]);
          pos_clamped = true;
        }
        d[k] = desired[k] - cmd[k];
        norm2 += d[k] * d[k];
      }
      double scale = 1.0;
      if (std::sqrt(norm2) > max_lin_step) {
        scale = max_lin_step / std::sqrt(norm2);
        vel_clamped = true;
      }
      for (int k = 0; k < 3; ++k) cmd[k] += d[k] * scale;
      for (int k = 3; k < 6; ++k) {
        double step = desired[k] - cmd[k];
        if (std::abs(step) > max_ang_step) {
          step = std::copysign(max_ang_step, step);
          vel_clamped = true;
        }
        cmd[k] += step;
      }
    }
    {
      double desired = grip_start + (grip_target - grip_start) * alpha;
      if (desired < 0 || desired > o.limits.gripper_max_m) {
        desired = std::clamp(desired, 0.0, o.limits.gripper_max_m);
        pos_clamped = true;
      }
      double step = desired - grip;
      if (std::abs(step) > max_grip_step) {
        step = std::copysign(max_grip_step, step);
        vel_clamped = true;
      }
      grip = std::clamp(grip + step, 0.0, o.limits.gripper_max_m);
    }
    result.position_clamps += pos_clamped;
    result.velocity_clamps += vel_clamped;
    const Command sent = as_sent(cmd);
    if (!o.dry_run) {
      send(EncodeMotionControl(mc));
      if (eef) {
        for (const auto& f : EncodeEndPose(kIdEndPoseXY, CommandToPose(sent))) send(f);
      } else {
        for (const auto& f : EncodeJointTargets(sent)) send(f);
      }
      GripperCommand g;
      g.stroke_m = grip;
      g.effort = o.gripper_effort;
      g.code = 0x01;
      send(EncodeGripperCommand(g));
      result.motion_frames += 5;
    }
    result.last_command = sent;
    if (o.on_tick) o.on_tick(sent, grip, holding);

    next_tick += tick;
    if (next_tick < Clock::now()) next_tick = Clock::now();  // Overran: no burst of catch-up ticks.
    while (Clock::now() < next_tick) {
      drain(std::chrono::duration_cast<std::chrono::microseconds>(next_tick - Clock::now()));
    }
  }

  // 6. Stop: e-stop frame when asked, then disable; only then wait for the policy thread (an Act
  // in flight ends with its deadline or retries).
  if (reason == StopReason::kEmergencyStop) send(EncodeEmergency(EmergencyAction::kStop));
  policy_stop = true;
  disable();
  policy.join();
  {
    std::lock_guard<std::mutex> lock(mu);
    result.executor = exec_stats;
    result.delta_clamps = delta_clamps;
  }
  if (malformed > 0) message += absl::StrCat(" (", malformed, " malformed feedback frames ignored)");
  return finish(reason, message);
}

}  // namespace stwam::piper
