// stwam-piper: drives an Agilex Piper arm (SocketCAN) or a simulated one with a stwam-server
// policy. See client/piper/README.md.
//
//   stwam-piper --server=10.0.0.5:50051 --can=can0 --cameras=front=/dev/video0,wrist=/dev/video2
//       --instruction="put the red cube on the plate"
//   stwam-piper --server=127.0.0.1:50051 --can=sim --cameras=front=synthetic,wrist=synthetic --yes
#include <poll.h>
#include <unistd.h>

#include <atomic>
#include <csignal>
#include <cstdio>
#include <iostream>
#include <memory>
#include <string>
#include <thread>

#include "absl/flags/flag.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_split.h"
#include "client/chunk_executor.h"
#include "client/connection_flags.h"
#include "client/executor_flags.h"
#include "client/image_encoding.h"
#include "client/piper/cameras.h"
#include "client/piper/can_bus.h"
#include "client/piper/piper_controller.h"
#include "client/piper/sim_piper.h"
#include "client/policy_client.h"
#include "common/flags.h"

ABSL_FLAG(std::string, instruction, "", "task instruction (required)");
ABSL_FLAG(std::string, can, "can0", "SocketCAN interface (e.g. can0), or sim for the simulated arm");
ABSL_FLAG(
    std::string, cameras, "",
    "name=source per server camera, comma-separated; source: /dev/videoN, an index, a video file, synthetic[:WxH]");
ABSL_FLAG(std::string, action_space, "joint",
          "joint (6 joint targets + gripper) or eef_delta (end-pose deltas dx dy dz droll dpitch dyaw + gripper)");
ABSL_FLAG(std::string, gripper_units, "signed", "model gripper value: signed (-1 open .. +1 closed) or meters");
ABSL_FLAG(double, servo_hz, 200.0, "rate of commands (joint or pose targets) to the arm");
ABSL_FLAG(double, max_joint_vel, 1.0, "velocity clamp of every joint, rad/s");
ABSL_FLAG(double, max_gripper_vel, 0.1, "velocity clamp of the gripper, m/s");
ABSL_FLAG(double, limit_margin, 0.02, "rad kept inside each SDK joint limit");
ABSL_FLAG(double, max_eef_delta_m, 0.01, "eef_delta: longest translation delta per control step, m (vector norm)");
ABSL_FLAG(double, max_eef_delta_rad, 0.05, "eef_delta: largest rotation delta per control step, rad (each angle)");
ABSL_FLAG(double, max_linear_vel, 0.1, "eef_delta: velocity clamp of the commanded position, m/s (vector norm)");
ABSL_FLAG(double, max_angular_vel, 0.5, "eef_delta: velocity clamp of each commanded angle, rad/s");
ABSL_FLAG(std::string, workspace, "-0.6,0.6,-0.6,0.6,0.05,0.6",
          "eef_delta: box of the commanded position, xmin,xmax,ymin,ymax,zmin,zmax in m (arm base frame)");
ABSL_FLAG(int, speed_percent, 50, "0x151 speed percentage 0..100");
ABSL_FLAG(int, gripper_effort, 1000, "gripper effort 0..5000 (0.001 N*m)");
ABSL_FLAG(int, watchdog_hold_ms, 250, "no new target for this long: hold position");
ABSL_FLAG(int, watchdog_disable_ms, 1000, "no new target for this long: stop and disable the motors");
ABSL_FLAG(int, first_chunk_timeout_ms, 60000, "wait for the first action (server warm-up) before giving up");
ABSL_FLAG(int, feedback_timeout_ms, 500, "stop when joint feedback is older than this");
ABSL_FLAG(int64_t, max_steps, 0, "control steps to run (0: until stopped)");
ABSL_FLAG(bool, dry_run, false, "run everything but send no frame to the arm (no enable, no motion)");
ABSL_FLAG(bool, yes, false, "skip the operator confirmation (tests, --can=sim)");
ABSL_FLAG(bool, clear_estop, false,
          "when the arm starts in emergency stop: wait until it has come to rest, then, after you type 'reset', "
          "send 0x150 0x02 (the SDK's ResetPiper: the motors LOSE POWER and the arm FALLS) and continue");
ABSL_FLAG(std::string, transport, "unary", "unary (Act/PushFrames) or stream (StreamSession)");
ABSL_FLAG(std::string, encoding, "jpeg", "image encoding on the wire: raw, jpeg or png");
ABSL_FLAG(int, jpeg_quality, 90, "JPEG quality 1..100");
ABSL_FLAG(int64_t, act_seed, -1, "noise seed base for Act (>= 0: seed = act_seed + step)");
ABSL_FLAG(double, sim_tau_ms, 50.0, "with --can=sim: time constant of the simulated joints");

namespace {

using namespace stwam;
std::atomic<stwam::piper::PiperController*> g_controller{nullptr};

void OnSignal(int sig) {
  auto* c = g_controller.load();
  if (!c) _exit(130);  // Nothing enabled yet.
  if (sig == SIGQUIT) {
    c->RequestEmergencyStop();
  } else {
    c->RequestStop();
  }
}

[[noreturn]] void Die(const std::string& msg) {
  std::fprintf(stderr, "stwam-piper: %s\n", msg.c_str());
  std::exit(2);
}

template <typename T>
T OrDie(absl::StatusOr<T> v) {
  if (!v.ok()) Die(v.status().ToString());
  return std::move(*v);
}

// The flags of the control loop; `transport` gets --transport.
piper::ControllerOptions ControllerOptionsFromFlags(std::string* transport_out) {
  piper::ControllerOptions o;
  o.action_space = OrDie(piper::ParseActionSpace(absl::GetFlag(FLAGS_action_space)));
  o.gripper_units = OrDie(piper::ParseGripperUnits(absl::GetFlag(FLAGS_gripper_units)));
  o.servo_hz = absl::GetFlag(FLAGS_servo_hz);
  o.max_joint_velocity = absl::GetFlag(FLAGS_max_joint_vel);
  o.max_gripper_velocity = absl::GetFlag(FLAGS_max_gripper_vel);
  o.limit_margin = absl::GetFlag(FLAGS_limit_margin);
  const int speed = absl::GetFlag(FLAGS_speed_percent), effort = absl::GetFlag(FLAGS_gripper_effort);
  if (speed < 0 || speed > 100) Die("--speed_percent must be 0..100");
  if (effort < 0 || effort > 5000) Die("--gripper_effort must be 0..5000");
  o.speed_percent = static_cast<uint8_t>(speed);
  o.gripper_effort = static_cast<uint16_t>(effort);
  o.watchdog_hold = std::chrono::milliseconds(absl::GetFlag(FLAGS_watchdog_hold_ms));
  o.watchdog_disable = std::chrono::milliseconds(absl::GetFlag(FLAGS_watchdog_disable_ms));
  o.first_chunk_timeout = std::chrono::milliseconds(absl::GetFlag(FLAGS_first_chunk_timeout_ms));
  o.feedback_timeout = std::chrono::milliseconds(absl::GetFlag(FLAGS_feedback_timeout_ms));
  o.max_steps = absl::GetFlag(FLAGS_max_steps);
  o.dry_run = absl::GetFlag(FLAGS_dry_run);
  o.clear_estop = absl::GetFlag(FLAGS_clear_estop);
  o.encode.encoding = OrDie(client::ParseEncoding(absl::GetFlag(FLAGS_encoding)));
  o.encode.jpeg_quality = absl::GetFlag(FLAGS_jpeg_quality);
  // The controller sets control_hz from PolicyInfo: its loop runs at the policy's rate.
  o.executor = OrDie(client::ExecutorOptionsFromFlags(/*control_hz=*/0));
  if (absl::GetFlag(FLAGS_act_seed) >= 0) o.act_seed = static_cast<uint64_t>(absl::GetFlag(FLAGS_act_seed));
  *transport_out = absl::GetFlag(FLAGS_transport);
  if (*transport_out != "unary" && *transport_out != "stream") Die("--transport must be unary or stream");
  o.eef.max_delta_m = absl::GetFlag(FLAGS_max_eef_delta_m);
  o.eef.max_delta_rad = absl::GetFlag(FLAGS_max_eef_delta_rad);
  o.eef.max_linear_velocity = absl::GetFlag(FLAGS_max_linear_vel);
  o.eef.max_angular_velocity = absl::GetFlag(FLAGS_max_angular_vel);
  {
    const std::vector<std::string> parts = absl::StrSplit(absl::GetFlag(FLAGS_workspace), ',');
    double v[6];
    bool ok = parts.size() == 6;
    for (size_t i = 0; ok && i < 6; ++i) ok = absl::SimpleAtod(parts[i], &v[i]);
    if (!ok) Die("--workspace must be six numbers xmin,xmax,ymin,ymax,zmin,zmax (m)");
    for (int k = 0; k < 3; ++k) {
      o.eef.workspace_lower[k] = v[2 * k];
      o.eef.workspace_upper[k] = v[2 * k + 1];
    }
  }

  return o;
}

// One camera per server camera, in the server's order, from --cameras.
std::vector<std::unique_ptr<piper::Camera>> OpenCameras(const v1::PolicyInfo& info) {
  const auto specs = OrDie(piper::ParseCameraSpecs(absl::GetFlag(FLAGS_cameras)));
  std::vector<std::unique_ptr<piper::Camera>> cams;
  for (const auto& c : info.cameras()) {
    auto it = std::find_if(specs.begin(), specs.end(), [&](const auto& s) { return s.first == c.name(); });
    if (it == specs.end()) Die("no --cameras entry for the server's camera '" + c.name() + "'");
    cams.push_back(OrDie(piper::OpenCamera(it->second)));
  }
  for (const auto& s : specs) {
    bool known = false;
    for (const auto& c : info.cameras()) known |= c.name() == s.first;
    if (!known) Die("--cameras names '" + s.first + "', which the server does not have");
  }

  return cams;
}

void PrintSettings(const piper::ArmState& arm) {
  std::printf("arm firmware: %s; collision protection:", arm.Firmware().value_or("(no answer)").c_str());
  if (arm.crash_protection) {
    for (int level : *arm.crash_protection) std::printf(" %d", level);
  } else {
    std::printf(" (no answer)");
  }
  std::printf("\n");
}

bool ReadAnswer(const char* expected) {
  std::fflush(stdout);
  std::string line;
  if (!std::getline(std::cin, line)) return false;
  return line == expected;
}

// The question before the reset of --clear_estop; `ask` false answers yes (the simulated arm).
bool ConfirmReset(const piper::ArmState& arm, bool ask) {
  std::printf("arm: %s; at rest, joints (rad):", piper::DescribeArmStatus(arm.status).c_str());
  for (double q : arm.q) std::printf(" %.3f", q);
  std::printf("\n");
  if (!ask) return true;
  std::printf(
      "The arm is in emergency stop. Clearing it resets the arm: the motors LOSE POWER and the arm FALLS.\n"
      "Support the arm (or make sure it rests on its stops), then type 'reset' and Enter (anything else "
      "aborts).\n> ");
  return ReadAnswer("reset");
}

// The question before the motors are enabled; `ask` false answers yes.
bool ConfirmStart(const piper::ArmState& arm, bool ask) {
  PrintSettings(arm);
  std::printf("arm: %s; joints (rad):", piper::DescribeArmStatus(arm.status).c_str());
  for (double q : arm.q) std::printf(" %.3f", q);
  std::printf("; end pose (m, rad): %.4f %.4f %.4f %.3f %.3f %.3f; gripper %.4f m\n", arm.pose.x, arm.pose.y,
              arm.pose.z, arm.pose.rx, arm.pose.ry, arm.pose.rz, arm.gripper_m);
  if (!ask) return true;
  std::printf(
      "Type 'go' and Enter to ENABLE the motors and start (anything else aborts).\n"
      "While running: 'e' + Enter or Ctrl-\\ = emergency stop; 'q' + Enter or Ctrl-C = stop.\n> ");
  return ReadAnswer("go");
}

void PrintResult(const piper::RunResult& r, bool dry_run) {
  std::printf(
      "stopped: %s (%s)\nsteps=%lld queries=%lld frames_pushed=%lld servo_ticks=%lld motion_frames=%lld "
      "position_clamps=%lld velocity_clamps=%lld delta_clamps=%lld watchdog_held=%d motors_disabled=%d dry_run=%d\n",
      piper::StopReasonName(r.reason), r.message.c_str(), static_cast<long long>(r.steps),
      static_cast<long long>(r.executor.queries), static_cast<long long>(r.executor.frames_pushed),
      static_cast<long long>(r.servo_ticks), static_cast<long long>(r.motion_frames),
      static_cast<long long>(r.position_clamps), static_cast<long long>(r.velocity_clamps),
      static_cast<long long>(r.delta_clamps), r.watchdog_held ? 1 : 0, r.motors_disabled ? 1 : 0, dry_run ? 1 : 0);
  if (!r.motors_disabled && !dry_run) std::fprintf(stderr, "stwam-piper: WARNING: the arm did not confirm disable\n");
}

// Runs the episode with the signal handlers and, when `interactive`, the stop keys on stdin
// (polled, so the thread ends with the run).
piper::RunResult RunWithKeys(piper::PiperController* controller, bool interactive) {
  g_controller = controller;
  std::signal(SIGINT, OnSignal);
  std::signal(SIGTERM, OnSignal);
  std::signal(SIGQUIT, OnSignal);
  std::atomic<bool> running{true};
  std::thread keys;
  if (interactive) {
    keys = std::thread([&] {
      while (running) {
        pollfd p{0, POLLIN, 0};
        if (poll(&p, 1, 100) <= 0) continue;
        char c;
        if (read(0, &c, 1) != 1) break;
        if (c == 'e' || c == 'E') controller->RequestEmergencyStop();
        if (c == 'q' || c == 'Q') controller->RequestStop();
      }
    });
  }
  const piper::RunResult r = controller->Run();
  running = false;
  if (keys.joinable()) keys.join();
  g_controller = nullptr;
  return r;
}

}  // namespace

int main(int argc, char** argv) {
  stwam::ParseFlags(argc, argv, "Agilex Piper client of stwam-server (see client/piper/README.md)");
  if (absl::GetFlag(FLAGS_instruction).empty()) Die("--instruction is required");
  const client::ClientOptions co =
      OrDie(client::ClientOptionsFromFlags({"stwam-piper", std::chrono::milliseconds(10000)}));
  std::string transport;
  piper::ControllerOptions o = ControllerOptionsFromFlags(&transport);

  // Server first: its cameras decide which sources are needed.
  auto pc = OrDie(client::PolicyClient::Connect(co));
  const v1::PolicyInfo& info = pc->info();
  std::printf("server %s: model %s, action_dim %d, state_dim %d, horizon %d, replan %d, %.1f Hz, cameras:",
              co.target.c_str(), info.model_name().c_str(), info.action_dim(), info.state_dim(), info.action_horizon(),
              info.replan_steps(), info.control_hz());
  for (const auto& c : info.cameras()) std::printf(" %s(%dx%d)", c.name().c_str(), c.width(), c.height());
  std::printf("\n");

  const auto cams = OpenCameras(info);
  std::vector<piper::Camera*> cam_ptrs;
  for (const auto& c : cams) cam_ptrs.push_back(c.get());

  // The bus: SocketCAN, or the simulated arm on an in-process bus.
  std::unique_ptr<piper::CanBus> bus, arm_end;
  std::unique_ptr<piper::SimPiper> sim;
  const std::string can = absl::GetFlag(FLAGS_can);
  if (can == "sim") {
    auto pair = piper::MakeInProcessBus();
    bus = std::move(pair.first);
    arm_end = std::move(pair.second);
    piper::SimPiperOptions so;
    so.tau_s = absl::GetFlag(FLAGS_sim_tau_ms) / 1000.0;
    so.initial = {0.0, 0.3, -0.3, 0.0, 0.2, 0.0};
    sim = std::make_unique<piper::SimPiper>(arm_end.get(), so);
  } else {
    bus = OrDie(piper::OpenSocketCan(can));
  }

  auto session = OrDie(pc->CreateSession(absl::GetFlag(FLAGS_instruction)));
  std::unique_ptr<client::SessionStream> stream;
  std::unique_ptr<client::ChunkSource> source;
  if (transport == "stream") {
    stream = OrDie(session->OpenStream());
    source = client::MakeStreamSource(stream.get());
  } else {
    source = client::MakeUnarySource(session.get());
  }

  // --yes skips the reset question only for the simulated arm: a real arm falls when it is reset.
  const bool ask_reset = !(absl::GetFlag(FLAGS_yes) && can == "sim");
  const bool interactive = !absl::GetFlag(FLAGS_yes) && !o.dry_run;
  o.confirm_reset = [ask_reset](const piper::ArmState& arm) { return ConfirmReset(arm, ask_reset); };
  o.confirm = [interactive](const piper::ArmState& arm) { return ConfirmStart(arm, interactive); };

  std::unique_ptr<piper::PiperController> controller;
  try {
    controller = std::make_unique<piper::PiperController>(bus.get(), cam_ptrs, info, source.get(), o);
  } catch (const std::exception& e) {
    Die(e.what());
  }
  const piper::RunResult r = RunWithKeys(controller.get(), interactive);
  if (stream) (void)stream->Finish();
  (void)session->Close();

  PrintResult(r, o.dry_run);
  const bool ok = r.reason == piper::StopReason::kCompleted || r.reason == piper::StopReason::kOperatorStop;
  return ok ? 0 : 1;
}
