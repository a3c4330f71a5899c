#include "client/piper/piper_controller.h"

#include <algorithm>
#include <cmath>
#include <mutex>
#include <stdexcept>
#include <thread>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"

namespace stwam::piper {
namespace {

using Clock = std::chrono::steady_clock;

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
    return;  // Other feedback (end pose, high-speed motor data) is not needed by the loop.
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

std::vector<float> StateFromArm(const ArmState& arm, GripperUnits units, double gripper_max_m, int state_dim) {
  std::vector<float> s(static_cast<size_t>(std::max(state_dim, 7)), 0.f);
  for (int j = 0; j < 6; ++j) s[j] = static_cast<float>(arm.q[j]);
  s[6] = static_cast<float>(units == GripperUnits::kSigned ? 1.0 - 2.0 * arm.gripper_m / gripper_max_m : arm.gripper_m);
  return s;
}

void TargetsFromAction(const std::vector<float>& action, GripperUnits units, double gripper_max_m, Joints* q,
                       double* gripper_m) {
  for (int j = 0; j < 6; ++j) (*q)[j] = action[j];
  *gripper_m = units == GripperUnits::kSigned ? gripper_max_m * (1.0 - action[6]) / 2.0 : action[6];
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
  if (options.action_space == ActionSpace::kEefDelta) {
    throw std::invalid_argument(
        "--action_space=eef_delta is not implemented by stwam-piper (only joint; see client/piper/README.md)");
  }
  if (info.action_dim() != 7) {
    throw std::invalid_argument(absl::StrCat("the served model has action_dim ", info.action_dim(),
                                             "; the joint action space needs 7 (6 joints + gripper)"));
  }
  if (info.state_dim() < 7) {
    throw std::invalid_argument(
        absl::StrCat("the served model has state_dim ", info.state_dim(), "; at least 7 (6 joints + gripper) needed"));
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
  const auto startup_deadline = Clock::now() + o.startup_timeout;
  while (Clock::now() < startup_deadline &&
         !(arm.have_status && arm.joint_frames_mask == 7 && arm.motor_status_mask == 0x3F)) {
    drain(std::chrono::milliseconds(10));
  }
  if (!(arm.have_status && arm.joint_frames_mask == 7 && arm.motor_status_mask == 0x3F)) {
    return finish(StopReason::kBusError,
                  absl::StrCat("no complete feedback (status 0x2A1, joints 0x2A5-0x2A7, motors 0x261-0x266) within ",
                               o.startup_timeout.count(), " ms", bus_error.empty() ? "" : ": " + bus_error));
  }
  if (arm.status.arm_status == kArmEmergencyStop && o.clear_estop && !o.dry_run) {
    send(EncodeEmergency(EmergencyAction::kResume));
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
    Joints q{};
    double gripper_m = 0;
  };
  std::mutex mu;
  Target slot;                       // Guarded by mu.
  ArmState shared_arm = arm;         // Guarded by mu: the servo loop's view, for observations.
  bool policy_done = false;          // Guarded by mu.
  absl::Status policy_status;        // Guarded by mu.
  client::ExecutorStats exec_stats;  // Guarded by mu.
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
          info_, t, views, StateFromArm(a, o.gripper_units, o.limits.gripper_max_m, info_.state_dim()), o.encode, seed);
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
      TargetsFromAction(*action, o.gripper_units, o.limits.gripper_max_m, &tg.q, &tg.gripper_m);
      bool finite = std::isfinite(tg.gripper_m);
      for (double v : tg.q) finite &= std::isfinite(v);
      if (!finite) {
        status = absl::InternalError(absl::StrCat("non-finite action at step ", t));
        break;
      }
      {
        std::lock_guard<std::mutex> lock(mu);
        tg.seq = slot.seq + 1;
        slot = tg;
        exec_stats = executor->stats();
      }
      next += std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(control_period));
      const auto now = Clock::now();
      if (next < now) next = now;  // Late (a query): keep the period from here, do not rush.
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
  const double max_grip_step = o.max_gripper_velocity / o.servo_hz;
  Joints lo, hi;
  for (int j = 0; j < 6; ++j) {
    lo[j] = o.limits.lower[j] + o.limit_margin;
    hi[j] = o.limits.upper[j] - o.limit_margin;
  }
  Joints cmd = arm.q, seg_start = arm.q, seg_target = arm.q;
  double grip = std::clamp(arm.gripper_m, 0.0, o.limits.gripper_max_m), grip_start = grip, grip_target = grip;
  int64_t seen_seq = 0;
  const auto run_start = Clock::now();
  auto seg_t0 = run_start, last_target = run_start;
  bool holding = false;
  StopReason reason = StopReason::kCompleted;
  std::string message;
  auto next_tick = Clock::now();
  MotionControl mc;
  mc.speed_percent = o.speed_percent;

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
      if (slot.seq != seen_seq) {
        seen_seq = slot.seq;
        result.steps++;
        seg_start = cmd;
        seg_target = slot.q;
        grip_start = grip;
        grip_target = slot.gripper_m;
        seg_t0 = last_target = now;
        if (holding) message += absl::StrCat("; targets resumed after ", Seconds(now - run_start), " s");
        holding = false;
      }
    }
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
    if (done && seen_seq == slot.seq) {
      if (!pst.ok()) {
        reason = StopReason::kPolicyError;
        message = pst.ToString();
      } else {
        reason = StopReason::kCompleted;
        message = absl::StrCat(result.steps, " control steps");
      }
      break;
    }
    // Watchdog.
    const auto since = now - last_target;
    if (seen_seq == 0) {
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
    for (int j = 0; j < 6; ++j) {
      double desired = seg_start[j] + (seg_target[j] - seg_start[j]) * alpha;
      if (desired < lo[j] || desired > hi[j]) {
        desired = std::clamp(desired, lo[j], hi[j]);
        pos_clamped = true;
      }
      double step = desired - cmd[j];
      if (std::abs(step) > max_step) {
        step = std::copysign(max_step, step);
        vel_clamped = true;
      }
      // The hard limits bound the command even while it converges from a start pose outside the
      // margin (the real arm rests at J2 = J3 = 0, on their limits).
      cmd[j] = std::clamp(cmd[j] + step, o.limits.lower[j], o.limits.upper[j]);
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
    if (!o.dry_run) {
      send(EncodeMotionControl(mc));
      for (const auto& f : EncodeJointTargets(cmd)) send(f);
      GripperCommand g;
      g.stroke_m = grip;
      g.effort = o.gripper_effort;
      g.code = 0x01;
      send(EncodeGripperCommand(g));
      result.motion_frames += 5;
    }
    result.last_command = cmd;
    if (o.on_tick) o.on_tick(cmd, grip, holding);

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
  }
  if (malformed > 0) message += absl::StrCat(" (", malformed, " malformed feedback frames ignored)");
  return finish(reason, message);
}

}  // namespace stwam::piper
