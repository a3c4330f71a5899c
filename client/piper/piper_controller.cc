#include "client/piper/piper_controller.h"

#include <algorithm>
#include <cmath>
#include <mutex>
#include <stdexcept>
#include <thread>

#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "client/piper/target_mailbox.h"

namespace stwam::piper {
namespace {

using Clock = std::chrono::steady_clock;

double Seconds(Clock::duration d) { return std::chrono::duration<double>(d).count(); }

absl::Status ValidateEef(const EefLimits& e) {
  if (!(e.max_delta_m > 0) || !(e.max_delta_rad > 0) || !(e.max_linear_velocity > 0) || !(e.max_angular_velocity > 0)) {
    return absl::InvalidArgumentError(
        "eef max_delta_m, max_delta_rad, max_linear_velocity and max_angular_velocity must be > 0");
  }
  for (int k = 0; k < 3; ++k) {
    if (!(e.workspace_lower[k] < e.workspace_upper[k]) || !std::isfinite(e.workspace_lower[k]) ||
        !std::isfinite(e.workspace_upper[k])) {
      return absl::InvalidArgumentError(absl::StrCat("workspace ", std::string(1, "xyz"[k]), " range [",
                                                     e.workspace_lower[k], ", ", e.workspace_upper[k],
                                                     "] is empty or not finite"));
    }
  }
  return absl::OkStatus();
}

absl::Status ValidateServo(const ControllerOptions& o) {
  if (!(o.servo_hz >= 1 && o.servo_hz <= 2000)) return absl::InvalidArgumentError("servo_hz must be 1..2000");
  if (!(o.max_joint_velocity > 0) || !(o.max_gripper_velocity > 0)) {
    return absl::InvalidArgumentError("max_joint_velocity and max_gripper_velocity must be > 0");
  }
  if (!(o.limit_margin >= 0)) return absl::InvalidArgumentError("limit_margin must be >= 0");
  for (int j = 0; j < kNumJoints; ++j) {
    if (!(o.limits.lower[j] + o.limit_margin < o.limits.upper[j] - o.limit_margin)) {
      return absl::InvalidArgumentError(
          absl::StrCat("limit_margin ", o.limit_margin, " leaves no range for joint ", j + 1));
    }
  }
  if (o.watchdog_disable < o.watchdog_hold) {
    return absl::InvalidArgumentError("watchdog_disable must be >= watchdog_hold");
  }
  return absl::OkStatus();
}

}  // namespace

absl::Status Validate(const ControllerOptions& options, const v1::PolicyInfo& info, int num_cameras) {
  const bool eef = options.action_space == ActionSpace::kEefDelta;
  if (info.action_dim() != 7) {
    return absl::InvalidArgumentError(absl::StrCat(
        "the served model has action_dim ", info.action_dim(), "; the ",
        eef ? "eef_delta action space needs 7 (6 pose deltas" : "joint action space needs 7 (6 joints", " + gripper)"));
  }
  if (info.state_dim() < 7) {
    return absl::InvalidArgumentError(absl::StrCat("the served model has state_dim ", info.state_dim(),
                                                   "; at least 7 (6 ", eef ? "pose values" : "joints",
                                                   " + gripper) needed"));
  }
  if (eef) {
    if (absl::Status st = ValidateEef(options.eef); !st.ok()) return st;
  }
  if (num_cameras != info.cameras_size()) {
    return absl::InvalidArgumentError(
        absl::StrCat("the server has ", info.cameras_size(), " cameras, ", num_cameras, " camera sources were given"));
  }
  if (absl::Status st = ValidateServo(options); !st.ok()) return st;
  if (info.control_hz() <= 0) return absl::InvalidArgumentError("the server reports control_hz <= 0");
  return absl::OkStatus();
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

// One Run: startup (feedback, e-stop recovery, checks, confirmation, enable), the policy thread,
// the servo loop and the shutdown, sharing the link, the mailbox and the result.
struct PiperController::Impl {
  explicit Impl(PiperController* c)
      : ctl(*c),
        o(c->options_),
        eef(o.action_space == ActionSpace::kEefDelta),
        link(c->bus_, o.dry_run),
        control_period(1.0 / c->info_.control_hz()) {}

  // ---- Startup ----
  std::optional<Stop> Startup();
  std::optional<Stop> WaitForFeedback();
  std::optional<Stop> RecoverFromEstop();
  std::optional<Stop> Enable();

  // ---- Policy thread ----
  void PolicyLoop();
  absl::Status PolicyStep(client::ChunkExecutor* executor, int64_t t);

  // ---- Servo loop ----
  Stop ServoLoop();
  void BeginSegment(const Target& t, Clock::time_point now);
  void Freeze();
  void ServoTick(Clock::time_point now);
  void SendCommand(const Command& sent);

  // ---- Shutdown ----
  RunResult Finish(const Stop& stop);

  PiperController& ctl;
  const ControllerOptions& o;
  const bool eef;
  ArmLink link;
  RunResult result;
  TargetMailbox mailbox;
  const double control_period;
  std::atomic<bool> policy_stop{false};
  std::mutex mu;        // Guards the four below.
  ArmState shared_arm;  // The servo loop's view, for observations.
  bool policy_done = false;
  absl::Status policy_status;
  client::ExecutorStats exec_stats;
  int64_t delta_clamps = 0;

  // Servo state. kEefDelta keeps the command's angles unwrapped within a segment (so interpolation
  // never jumps at +-pi) and wraps them for sending.
  JointLimits limits;  // o.limits narrowed to the arm's own.
  Joints lo{}, hi{};   // `limits` shrunk by the margin.
  Command cmd{}, seg_start{}, seg_target{};
  double grip = 0, grip_start = 0, grip_target = 0;
  Clock::time_point seg_t0;
  std::string notes;  // Appended to the stop message.
  bool enable_sent = false;
};

std::optional<Stop> PiperController::Impl::WaitForFeedback() {
  auto complete = [&](const ArmState& a) {
    return a.have_status && a.joint_frames_mask == 7 && a.motor_status_mask == 0x3F &&
           (!eef || a.pose_frames_mask == 7);
  };
  if (link.WaitFor(o.startup_timeout, complete)) return std::nullopt;
  const std::string& err = link.bus_error();
  return Stop{StopReason::kBusError, absl::StrCat("no complete feedback (status 0x2A1, joints 0x2A5-0x2A7, ",
                                                  eef ? "end pose 0x2A2-0x2A4, " : "", "motors 0x261-0x266) within ",
                                                  o.startup_timeout.count(), " ms", err.empty() ? "" : ": " + err)};
}

// The SDK's sequence after an emergency stop (demo/V2/README.MD, piper_ctrl_stop.py: "after use,
// reset and re-enable twice"), made safe: the reset cuts motor power, so it is sent only once the
// slow descent of the e-stop is over and the operator confirmed, and only once.
std::optional<Stop> PiperController::Impl::RecoverFromEstop() {
  if (link.state().status.arm_status != kArmEmergencyStop || !o.clear_estop || o.dry_run) return std::nullopt;
  if (!link.WaitUntilAtRest(o.estop_settle_timeout, std::chrono::milliseconds(300), 0.002)) {
    return Stop{StopReason::kArmFault, absl::StrCat("the arm in emergency stop did not come to rest within ",
                                                    o.estop_settle_timeout.count(), " ms; no reset sent")};
  }
  if (!o.confirm_reset || !o.confirm_reset(link.state())) {
    return Stop{StopReason::kNotConfirmed, "the reset (the arm loses power and falls) was not confirmed; not sent"};
  }
  link.Send(EncodeEmergency(EmergencyAction::kReset));
  result.resets_sent++;
  const bool reset = link.WaitFor(o.startup_timeout, [](const ArmState& a) {
    return a.status.arm_status != kArmEmergencyStop && a.AllMotorsDisabled();
  });
  if (!reset) {
    return Stop{StopReason::kArmFault,
                absl::StrCat("the arm did not leave emergency stop within ", o.startup_timeout.count(),
                             " ms of the reset: ", DescribeArmStatus(link.state().status))};
  }
  return std::nullopt;
}

std::optional<Stop> PiperController::Impl::Enable() {
  if (o.dry_run) return std::nullopt;  // The arm stays as it is.
  enable_sent = true;
  if (link.Enable(o.startup_timeout)) return std::nullopt;
  const std::string err = link.bus_error();
  return Stop{StopReason::kBusError, absl::StrCat("the motors did not report enabled within ",
                                                  o.startup_timeout.count(), " ms", err.empty() ? "" : ": " + err)};
}

std::optional<Stop> PiperController::Impl::Startup() {
  if (auto stop = WaitForFeedback()) return stop;
  if (auto stop = RecoverFromEstop()) return stop;
  if (auto fault = ArmFault(link.state())) {
    return Stop{StopReason::kArmFault, "the arm reports a fault before start: " + *fault};
  }
  if (!o.dry_run && !link.QuerySettings(std::chrono::milliseconds(300))) {
    notes += "; the arm did not answer every settings query (firmware, collision protection, limits)";
  }
  int ignored = 0;
  limits = NarrowedLimits(o.limits, link.state().motor_limits, o.limit_margin, &ignored);
  if (ignored > 0) notes += absl::StrCat("; ", ignored, " motors reported limits without range (SDK limits used)");
  for (int j = 0; j < kNumJoints; ++j) {
    lo[j] = limits.lower[j] + o.limit_margin;
    hi[j] = limits.upper[j] - o.limit_margin;
  }
  if (o.confirm && !o.confirm(link.state())) {
    return Stop{StopReason::kNotConfirmed, result.resets_sent > 0 ? "the operator did not confirm after the reset"
                                                                  : "the operator did not confirm; nothing was sent"};
  }
  return Enable();
}

absl::Status PiperController::Impl::PolicyStep(client::ChunkExecutor* executor, int64_t t) {
  ArmState a;
  {
    std::lock_guard<std::mutex> lock(mu);
    a = shared_arm;
  }
  std::vector<RgbImage> images(ctl.cameras_.size());
  std::vector<client::RgbView> views;
  for (size_t i = 0; i < ctl.cameras_.size(); ++i) {
    auto img = ctl.cameras_[i]->Read();
    if (!img.ok()) return img.status();
    images[i] = std::move(*img);
    views.push_back({images[i].data.data(), images[i].width, images[i].height});
  }
  std::optional<uint64_t> seed;
  if (o.act_seed) seed = *o.act_seed + static_cast<uint64_t>(t);
  const int state_dim = ctl.info_.state_dim();
  auto obs = client::BuildObservation(
      ctl.info_, t, views, StateFromArm(a, o.gripper_units, o.limits.gripper_max_m, state_dim, o.action_space),
      o.encode, seed);
  if (!obs.ok()) return obs.status();
  auto action = executor->Step(*obs);
  if (!action.ok()) return action.status();
  Target tg;
  tg.step = t;
  bool limited = false;
  if (eef) {
    // The delta is relative to the pose the observation's state reported.
    EndPose p;
    limited = EefTargetFromAction(*action, a.pose, o.eef, o.gripper_units, o.limits.gripper_max_m, &p, &tg.gripper_m);
    tg.v = PoseToCommand(p);
  } else {
    Joints q;
    TargetsFromAction(*action, o.gripper_units, o.limits.gripper_max_m, &q, &tg.gripper_m);
    tg.v = q;
  }
  bool finite = std::isfinite(tg.gripper_m);
  for (double v : tg.v) finite &= std::isfinite(v);
  if (!finite) return absl::InternalError(absl::StrCat("non-finite action at step ", t));
  // A bounded wait, so a stalled servo loop cannot stall the policy.
  mailbox.Publish(tg, std::chrono::seconds(1));
  std::lock_guard<std::mutex> lock(mu);
  exec_stats = executor->stats();
  delta_clamps += limited;
  return absl::OkStatus();
}

void PiperController::Impl::PolicyLoop() {
  absl::Status status;
  std::unique_ptr<client::ChunkExecutor> executor;
  try {
    client::ExecutorOptions xo = o.executor;
    xo.control_hz = ctl.info_.control_hz();  // The loop runs at the policy's rate: delays in its steps.
    executor = std::make_unique<client::ChunkExecutor>(ctl.source_, ctl.info_.action_dim(), ctl.info_.action_horizon(),
                                                       ctl.info_.replan_steps(), xo);
  } catch (const std::exception& e) {
    status = absl::InvalidArgumentError(e.what());
  }
  const auto period = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(control_period));
  auto next = Clock::now();
  for (int64_t t = 0; status.ok() && !policy_stop && (o.max_steps == 0 || t < o.max_steps); ++t) {
    status = PolicyStep(executor.get(), t);
    if (!status.ok()) break;
    // Late (a query): keep the period from here, do not rush; publishing the next step at once
    // would overwrite this target before the servo loop took it.
    next += period;
    if (next < Clock::now()) next = Clock::now() + period;
    while (!policy_stop && Clock::now() < next) {
      std::this_thread::sleep_for(std::min<Clock::duration>(next - Clock::now(), std::chrono::milliseconds(5)));
    }
  }
  executor.reset();  // Waits for a prefetch still in flight.
  std::lock_guard<std::mutex> lock(mu);
  policy_done = true;
  policy_status = status;
}

void PiperController::Impl::BeginSegment(const Target& t, Clock::time_point now) {
  if (eef) {
    // Go the short way round to each target angle.
    for (int k = 3; k < 6; ++k) cmd[k] = WrapAngle(cmd[k]);
  }
  seg_start = cmd;
  seg_target = t.v;
  if (eef)
    for (int k = 3; k < 6; ++k) seg_target[k] = cmd[k] + WrapAngle(t.v[k] - cmd[k]);
  grip_start = grip;
  grip_target = t.gripper_m;
  seg_t0 = now;
}

void PiperController::Impl::Freeze() {
  seg_start = seg_target = cmd;
  grip_start = grip_target = grip;
}

void PiperController::Impl::SendCommand(const Command& sent) {
  if (o.dry_run) return;
  MotionControl mc;
  mc.move_mode = eef ? kMoveModeP : kMoveModeJ;
  mc.speed_percent = o.speed_percent;
  link.Send(EncodeMotionControl(mc));
  if (eef) {
    for (const auto& f : EncodeEndPose(kIdEndPoseXY, CommandToPose(sent))) link.Send(f);
  } else {
    Joints q;
    std::copy(sent.begin(), sent.end(), q.begin());
    for (const auto& f : EncodeJointTargets(q)) link.Send(f);
  }
  GripperCommand g;
  g.stroke_m = grip;
  g.effort = o.gripper_effort;
  g.code = 0x01;
  link.Send(EncodeGripperCommand(g));
  result.motion_frames += 5;
}

// Interpolates towards the newest target over one control period, clamps and sends.
void PiperController::Impl::ServoTick(Clock::time_point now) {
  const double alpha = std::clamp(Seconds(now - seg_t0) / control_period, 0.0, 1.0);
  Command desired;
  for (int k = 0; k < 6; ++k) desired[k] = seg_start[k] + (seg_target[k] - seg_start[k]) * alpha;
  const Clamped c = eef ? ClampEef(desired, o.eef, o.eef.max_linear_velocity / o.servo_hz,
                                   o.eef.max_angular_velocity / o.servo_hz, &cmd)
                        : ClampJoints(desired, lo, hi, limits, o.max_joint_velocity / o.servo_hz, &cmd);
  const Clamped g = ClampGripper(grip_start + (grip_target - grip_start) * alpha, o.limits.gripper_max_m,
                                 o.max_gripper_velocity / o.servo_hz, &grip);
  result.position_clamps += c.position || g.position;
  result.velocity_clamps += c.velocity || g.velocity;
  Command sent = cmd;
  if (eef)
    for (int k = 3; k < 6; ++k) sent[k] = WrapAngle(sent[k]);
  SendCommand(sent);
  result.last_command = sent;
}

Stop PiperController::Impl::ServoLoop() {
  const ArmState& arm = link.state();
  cmd = eef ? PoseToCommand(arm.pose) : arm.q;
  seg_start = seg_target = cmd;
  grip = grip_start = grip_target = std::clamp(arm.gripper_m, 0.0, o.limits.gripper_max_m);
  const auto run_start = Clock::now();
  seg_t0 = run_start;
  SafetyOptions so;
  so.feedback_timeout = o.feedback_timeout;
  so.check_pose_feedback = eef;
  so.watchdog_hold = o.watchdog_hold;
  so.watchdog_disable = o.watchdog_disable;
  so.first_chunk_timeout = o.first_chunk_timeout;
  SafetyMonitor monitor(so, run_start);
  const auto tick = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(1.0 / o.servo_hz));
  auto next_tick = Clock::now();
  for (;; ++result.servo_ticks) {
    link.Drain(std::chrono::microseconds(0));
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
    }
    if (auto t = mailbox.Take()) {
      result.steps++;
      BeginSegment(*t, now);
      if (monitor.OnTarget(now)) notes += absl::StrCat("; targets resumed after ", Seconds(now - run_start), " s");
      if (o.on_target) o.on_target(t->step, t->v, t->gripper_m);
    }
    if (!link.bus_error().empty()) return Stop{StopReason::kBusError, link.bus_error()};
    if (auto stop = monitor.CheckArm(arm, now)) return *stop;
    if (ctl.estop_requested_) return Stop{StopReason::kEmergencyStop, "emergency stop requested"};
    if (ctl.stop_requested_) return Stop{StopReason::kOperatorStop, "stop requested"};
    const auto verdict = monitor.CheckTargets(now, done, pst, mailbox.Pending(), result.steps);
    if (verdict.stop) return *verdict.stop;
    if (verdict.start_hold) {
      result.watchdog_held = true;
      Freeze();
    }
    ServoTick(now);
    if (o.on_tick) o.on_tick(result.last_command, grip, monitor.holding());
    next_tick += tick;
    if (next_tick < Clock::now()) next_tick = Clock::now();  // Overran: no burst of catch-up ticks.
    while (Clock::now() < next_tick) {
      link.Drain(std::chrono::duration_cast<std::chrono::microseconds>(next_tick - Clock::now()));
    }
  }
}

RunResult PiperController::Impl::Finish(const Stop& stop) {
  result.reason = stop.reason;
  result.message = stop.message + notes;
  const ArmState& arm = link.state();
  const int64_t dropped = arm.malformed_frames + arm.abnormal_frames;
  if (dropped > 0) {
    result.message += absl::StrCat(" (", arm.malformed_frames, " malformed and ", arm.abnormal_frames,
                                   " abnormal feedback frames ignored)");
  }
  result.motors_disabled = arm.AllMotorsDisabled();
  result.final_state = arm;
  return result;
}

PiperController::PiperController(CanBus* bus, std::vector<Camera*> cameras, const v1::PolicyInfo& info,
                                 client::ChunkSource* source, const ControllerOptions& options)
    : bus_(bus), cameras_(std::move(cameras)), info_(info), source_(source), options_(options) {
  if (absl::Status st = Validate(options_, info_, static_cast<int>(cameras_.size())); !st.ok()) {
    throw std::invalid_argument(std::string(st.message()));
  }
}

RunResult PiperController::Run() {
  Impl impl(this);
  if (auto stop = impl.Startup()) {
    // Nothing moved; what a failed enable handshake may have enabled is disabled again.
    if (impl.enable_sent) impl.link.Disable(options_.startup_timeout);
    return impl.Finish(*stop);
  }
  {
    std::lock_guard<std::mutex> lock(impl.mu);
    impl.shared_arm = impl.link.state();
  }
  std::thread policy([&] { impl.PolicyLoop(); });
  const Stop stop = impl.ServoLoop();
  // E-stop frame when asked; its slow descent ends before the disable (a disabled arm falls). Only
  // then wait for the policy thread (an Act in flight ends with its deadline or retries).
  if (stop.reason == StopReason::kEmergencyStop) {
    impl.link.Send(EncodeEmergency(EmergencyAction::kStop));
    if (!options_.dry_run)
      impl.link.WaitUntilAtRest(options_.estop_settle_timeout, std::chrono::milliseconds(300), 0.002);
  }
  impl.policy_stop = true;
  impl.mailbox.Cancel();
  if (!options_.dry_run) impl.link.Disable(options_.startup_timeout);
  policy.join();
  {
    std::lock_guard<std::mutex> lock(impl.mu);
    impl.result.executor = impl.exec_stats;
    impl.result.delta_clamps = impl.delta_clamps;
  }
  return impl.Finish(stop);
}

}  // namespace stwam::piper
