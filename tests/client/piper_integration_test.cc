// End-to-end: the stwam-piper control loop against a real `stwam-server --preset=tiny` (action_dim
// 7, state_dim 8, cameras front/wrist: what the Piper client needs) and the simulated Piper on the
// in-process bus: in-process PiperController runs with assertions on every command and on the
// arm's trajectory, and runs of the stwam-piper binary (--can=sim) checking exit codes and output.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <fstream>
#include <future>
#include <map>
#include <mutex>
#include <sstream>
#include <thread>

#include "client/chunk_executor.h"
#include "client/piper/cameras.h"
#include "client/piper/can_bus.h"
#include "client/piper/piper_controller.h"
#include "client/piper/sim_piper.h"
#include "client/piper_test_rig.h"
#include "client/policy_client.h"
#include "server/server_process.h"

namespace stwam::piper {
namespace {

using server::testing::ServerProcess;
using server::testing::SpawnWithLog;
using server::testing::TempDir;
using std::chrono::milliseconds;
using std::chrono::seconds;
using Clock = std::chrono::steady_clock;

std::string PiperBinary() {
#ifdef STWAM_PIPER_BINARY
  return STWAM_PIPER_BINARY;
#else
  return "";
#endif
}

#define REQUIRE_SERVER_BINARY()                                                                                 \
  do {                                                                                                          \
    if (server::testing::ServerBinary().empty())                                                                \
      GTEST_SKIP() << "this build has no stwam-server (build it: ninja stwam-server); end-to-end test skipped"; \
  } while (0)

constexpr double kCount = 1e-5;   // One 0.001 deg count is 1.7e-5 rad; rounding is half of it.
constexpr double kMicron = 1e-6;  // One 0.001 mm count is 1e-6 m; rounding is half of it.

// Forwards to the unary source of a real session and keeps every observation and chunk, so the
// test can compare what the arm was told with what the server answered.
class RecordingSource : public client::ChunkSource {
 public:
  explicit RecordingSource(client::Session* session) : inner_(client::MakeUnarySource(session)) {}
  absl::Status PushFrames(const std::vector<v1::Observation>& frames) override {
    {
      std::lock_guard<std::mutex> lock(mu_);
      for (const auto& f : frames) observations_[f.step()] = f;
    }
    return inner_->PushFrames(frames);
  }
  std::future<absl::StatusOr<v1::ActionChunk>> ActAsync(const v1::Observation& obs,
                                                        const v1::RealTimeChunking* rtc) override {
    {
      std::lock_guard<std::mutex> lock(mu_);
      observations_[obs.step()] = obs;
    }
    auto inner = inner_->ActAsync(obs, rtc);
    return std::async(std::launch::async, [this, f = std::move(inner)]() mutable {
      auto chunk = f.get();
      if (chunk.ok()) {
        std::lock_guard<std::mutex> lock(mu_);
        chunks_[chunk->step()] = std::vector<float>(chunk->actions().begin(), chunk->actions().end());
      }
      return chunk;
    });
  }
  std::map<int64_t, v1::Observation> observations() const {
    std::lock_guard<std::mutex> lock(mu_);
    return observations_;
  }
  std::map<int64_t, std::vector<float>> chunks() const {
    std::lock_guard<std::mutex> lock(mu_);
    return chunks_;
  }

 private:
  std::unique_ptr<client::ChunkSource> inner_;
  mutable std::mutex mu_;
  std::map<int64_t, v1::Observation> observations_;
  std::map<int64_t, std::vector<float>> chunks_;
};

// The simulated arm on an in-process bus, every frame the client sends recorded, two synthetic
// cameras (sizes unlike the server's: the client resizes).
struct Rig {
  explicit Rig(const SimPiperOptions& so = DefaultSim()) {
    auto pair = MakeInProcessBus();
    client_end = std::move(pair.first);
    arm_end = std::move(pair.second);
    rec = std::make_unique<RecordingBus>(client_end.get());
    sim = std::make_unique<SimPiper>(arm_end.get(), so);
    cams.push_back(*OpenCamera("synthetic:80x60"));
    cams.push_back(*OpenCamera("synthetic:64x48"));
  }
  static SimPiperOptions DefaultSim() {
    SimPiperOptions so;
    so.initial = {0.0, 0.5, -0.5, 0.0, 0.2, 0.0};  // Inside every limit and margin.
    so.tau_s = 0.03;
    return so;
  }
  std::vector<Camera*> cameras() { return {cams[0].get(), cams[1].get()}; }
  std::unique_ptr<CanBus> client_end, arm_end;
  std::unique_ptr<RecordingBus> rec;
  std::unique_ptr<SimPiper> sim;
  std::vector<std::unique_ptr<Camera>> cams;
};

// What the servo loop reported, in order: targets taken and ticks (with the arm's state then).
struct Event {
  bool is_target = false;
  int64_t step = 0;  // Targets.
  Command v{};       // Target, or the tick's command.
  double gripper_m = 0;
  bool holding = false;
  Joints arm_q{};  // Ticks: the simulated arm at that moment.
  EndPose arm_pose;
  Clock::time_point time;
};

struct Trace {
  std::mutex mu;
  std::vector<Event> events;
  std::atomic<int64_t> targets{0};
  void Attach(ControllerOptions* o, const SimPiper* sim) {
    o->on_target = [this](int64_t step, const Command& v, double g) {
      Event e;
      e.is_target = true;
      e.step = step;
      e.v = v;
      e.gripper_m = g;
      e.time = Clock::now();
      std::lock_guard<std::mutex> lock(mu);
      events.push_back(e);
      targets++;
    };
    o->on_tick = [this, sim](const Command& v, double g, bool holding) {
      const auto snap = sim->snapshot();
      Event e;
      e.v = v;
      e.gripper_m = g;
      e.holding = holding;
      e.arm_q = snap.q;
      e.arm_pose = snap.pose;
      e.time = Clock::now();
      std::lock_guard<std::mutex> lock(mu);
      events.push_back(e);
    };
  }
};

using testing::IsMotionFrame;
using testing::SentJointTargets;
using testing::SentPoseTargets;

// Disable frames were sent, no motion frame after the first, and the arm's motors are all off.
void ExpectDisabledAtEnd(const Rig& rig, const RunResult& r) {
  EXPECT_TRUE(r.motors_disabled);
  EXPECT_TRUE(r.final_state.AllMotorsDisabled());
  const auto sent = rig.rec->sent();
  size_t first_disable = sent.size();
  for (size_t i = 0; i < sent.size() && first_disable == sent.size(); ++i) {
    if (sent[i].frame.id == kIdMotorEnable && sent[i].frame.data[1] == 0x01) first_disable = i;
  }
  ASSERT_LT(first_disable, sent.size()) << "no disable frame sent";
  for (size_t i = first_disable; i < sent.size(); ++i) {
    EXPECT_FALSE(IsMotionFrame(sent[i].frame)) << "motion after disable: " << FrameToString(sent[i].frame);
  }
  const auto snap = rig.sim->snapshot();
  for (int m = 0; m < 7; ++m) EXPECT_FALSE(snap.enabled[m]) << "motor " << m + 1;
}

// The chunk action the executor (no prefetch, latest aggregation) used for `step`.
std::vector<float> ServedAction(const std::map<int64_t, std::vector<float>>& chunks, int replan, int64_t step) {
  const int64_t q = step / replan * replan;
  const auto it = chunks.find(q);
  if (it == chunks.end()) return {};
  return std::vector<float>(it->second.begin() + (step - q) * 7, it->second.begin() + (step - q + 1) * 7);
}

// Waits for `pid` at most `timeout` (then SIGKILLs it); its exit code, -1 after a signal or kill.
int Wait(pid_t pid, seconds timeout) {
  const auto deadline = Clock::now() + timeout;
  int status = 0;
  while (waitpid(pid, &status, WNOHANG) == 0) {
    if (Clock::now() > deadline) {
      kill(pid, SIGKILL);
      waitpid(pid, &status, 0);
      return -1;
    }
    std::this_thread::sleep_for(milliseconds(20));
  }
  return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
}

std::string Slurp(const std::string& path) {
  std::ifstream in(path);
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

double ActsOk(const ServerProcess& s) {
  double total = 0;
  for (const auto& [key, value] :
       server::testing::ParsePrometheus(server::testing::HttpGet(s.metrics_port(), "/metrics"))) {
    if (key.rfind("stwam_requests_total{", 0) == 0 && key.find("rpc=\"Act\"") != std::string::npos &&
        key.find("code=\"OK\"") != std::string::npos) {
      total += value;
    }
  }
  return total;
}

class ClientIntegrationPiper : public ::testing::Test {
 protected:
  bool StartServer(ServerProcess* server) {
    std::string error;
    if (!server->Start({}, &error)) {
      ADD_FAILURE() << error;
      return false;
    }
    if (!server->WaitServing(seconds(120))) {
      ADD_FAILURE() << "server not serving:\n" << server->log();
      return false;
    }
    return true;
  }
  // A client whose retries on UNAVAILABLE last about 3.5 s (0.5 + 1 + 2 s of backoff, +-20%), so
  // that when the server dies the controller's watchdog (1.5 s) acts before the client gives up.
  std::unique_ptr<client::PolicyClient> Connect(const ServerProcess& server) {
    client::ClientOptions co;
    co.target = server.address();
    co.connect_timeout = seconds(120);
    co.max_attempts = 4;
    co.initial_backoff = milliseconds(500);
    co.client_name = "piper-integration-test";
    auto c = client::PolicyClient::Connect(co);
    EXPECT_TRUE(c.ok()) << c.status() << "\n" << server.log();
    return c.ok() ? std::move(*c) : nullptr;
  }
  static ControllerOptions Options() {
    ControllerOptions o;
    o.max_joint_velocity = 3.0;
    o.limit_margin = 0.05;
    o.watchdog_hold = milliseconds(5000);  // Queries on a loaded machine must not trip it here.
    o.watchdog_disable = milliseconds(10000);
    return o;
  }
  ServerProcess server_;
};

TEST_F(ClientIntegrationPiper, JointTargetsFollowTheServedChunksWithinClamps) {
  REQUIRE_SERVER_BINARY();
  ASSERT_TRUE(StartServer(&server_));
  auto client = Connect(server_);
  ASSERT_TRUE(client);
  const v1::PolicyInfo& info = client->info();
  ASSERT_EQ(info.action_dim(), 7);
  ASSERT_EQ(info.state_dim(), 8);
  ASSERT_EQ(info.cameras_size(), 2);
  const int replan = info.replan_steps(), horizon = info.action_horizon();
  ASSERT_GT(replan, 0);
  auto session = client->CreateSession("pick up the red cube");
  ASSERT_TRUE(session.ok()) << session.status();
  RecordingSource src(session->get());

  Rig rig;
  Trace trace;
  ControllerOptions o = Options();
  o.max_steps = 25;
  o.act_seed = 11;
  trace.Attach(&o, rig.sim.get());
  PiperController c(rig.rec.get(), rig.cameras(), info, &src, o);
  const RunResult r = c.Run();
  ASSERT_EQ(r.reason, StopReason::kCompleted) << r.message << "\n" << server_.log();
  EXPECT_EQ(r.executor.steps, 25);
  EXPECT_EQ(r.executor.queries, (25 + replan - 1) / replan);
  EXPECT_EQ(r.executor.frames_pushed, 25 - r.executor.queries);

  // The server's chunks: one per replan point, horizon x 7, finite.
  const auto chunks = src.chunks();
  ASSERT_EQ(static_cast<int64_t>(chunks.size()), r.executor.queries);
  for (const auto& [step, actions] : chunks) {
    EXPECT_EQ(step % replan, 0);
    ASSERT_EQ(static_cast<int>(actions.size()), horizon * 7);
    for (float v : actions) ASSERT_TRUE(std::isfinite(v));
  }
  // The same observation and seed on a fresh session give the same first chunk.
  {
    auto again = client->CreateSession("pick up the red cube");
    ASSERT_TRUE(again.ok());
    auto chunk = (*again)->Act(src.observations().at(0));
    ASSERT_TRUE(chunk.ok()) << chunk.status();
    EXPECT_EQ(std::vector<float>(chunk->actions().begin(), chunk->actions().end()), chunks.at(0));
  }
  // The observations carried the arm's joints (the sim starts at Rig::DefaultSim().initial).
  const auto observations = src.observations();
  ASSERT_EQ(observations.size(), 25u);
  for (int j = 0; j < 6; ++j) EXPECT_NEAR(observations.at(0).state(j), Rig::DefaultSim().initial[j], kCount);
  EXPECT_FLOAT_EQ(observations.at(0).state(6), 1.0f);  // Gripper stroke 0 = closed.

  std::vector<Event> events;
  {
    std::lock_guard<std::mutex> lock(trace.mu);
    events = trace.events;
  }
  const JointLimits lim;
  Joints lo, hi;
  for (int j = 0; j < 6; ++j) {
    lo[j] = lim.lower[j] + o.limit_margin;
    hi[j] = lim.upper[j] - o.limit_margin;
  }
  // Every target the servo loop took is the served chunk's action for its step (the policy thread
  // paces steps a control period apart, so none is overwritten before the servo loop takes it).
  // Within its segment the command moves monotonically from where it was towards the clamped target
  // and never beyond it.
  int64_t last_step = -1, targets = 0, beyond_limits = 0;
  // The command starts at the arm's joints as fed back (rounded to 0.001 deg).
  Command clamped{}, prev;
  for (int j = 0; j < 6; ++j) prev[j] = MilliDegToRad(RadToMilliDeg(Rig::DefaultSim().initial[j]));
  Command start = prev;
  bool in_segment = false;
  double tracking_error = 0, standstill_error = 0;
  int64_t ticks = 0;
  for (const Event& e : events) {
    if (e.is_target) {
      EXPECT_GT(e.step, last_step);
      last_step = e.step;
      ++targets;
      const auto a = ServedAction(chunks, replan, e.step);
      ASSERT_EQ(a.size(), 7u) << "step " << e.step;
      for (int j = 0; j < 6; ++j) {
        EXPECT_EQ(e.v[j], static_cast<double>(a[j])) << "step " << e.step << " joint " << j + 1;
        beyond_limits += a[j] < lo[j] || a[j] > hi[j];
        clamped[j] = std::clamp<double>(a[j], lo[j], hi[j]);
      }
      EXPECT_NEAR(e.gripper_m, 0.07 * (1.0 - a[6]) / 2.0, 1e-9);
      start = prev;
      in_segment = true;
      continue;
    }
    ++ticks;
    for (int j = 0; j < 6; ++j) {
      EXPECT_LE(std::abs(e.v[j] - prev[j]), o.max_joint_velocity / o.servo_hz + 1e-12);
      if (in_segment) {
        EXPECT_GE(e.v[j], std::min(start[j], clamped[j]) - 1e-12) << "joint " << j + 1;
        EXPECT_LE(e.v[j], std::max(start[j], clamped[j]) + 1e-12) << "joint " << j + 1;
        EXPECT_LE(std::abs(e.v[j] - clamped[j]), std::abs(prev[j] - clamped[j]) + 1e-12) << "joint " << j + 1;
      }
      tracking_error += std::abs(e.arm_q[j] - e.v[j]);
      standstill_error += std::abs(Rig::DefaultSim().initial[j] - e.v[j]);
    }
    prev = e.v;
  }
  EXPECT_EQ(last_step, 24);
  EXPECT_EQ(targets, r.steps);
  EXPECT_GT(ticks, 100);
  if (beyond_limits > 0) {
    EXPECT_GT(r.position_clamps, 0);
  }
  // The arm followed the commands: on average less than half as far from them as if it had stood
  // still (about a fifth here; the rest is the first-order lag of a command moving at 3 rad/s).
  ASSERT_GT(standstill_error / ticks, 0.05) << "the served targets hardly differ from the start pose";
  EXPECT_LT(tracking_error, 0.5 * standstill_error);

  // On the wire: every joint target within the margins, every step within the velocity clamp,
  // gripper strokes within [0, 0.07] m and its velocity clamp; the arm refused nothing.
  const auto sent = rig.rec->sent();
  const auto wire = SentJointTargets(sent);
  ASSERT_EQ(static_cast<int64_t>(wire.size()), ticks);
  Joints wprev = Rig::DefaultSim().initial;
  for (const auto& q : wire) {
    for (int j = 0; j < 6; ++j) {
      EXPECT_GE(q[j], lo[j] - kCount);
      EXPECT_LE(q[j], hi[j] + kCount);
      EXPECT_LE(std::abs(q[j] - wprev[j]), o.max_joint_velocity / o.servo_hz + 2 * kCount);
    }
    wprev = q;
  }
  double gprev = 0;
  for (const auto& s : sent) {
    if (s.frame.id != kIdGripperCommand) continue;
    auto g = DecodeGripperCommand(s.frame);
    ASSERT_TRUE(g.ok());
    EXPECT_GE(g->stroke_m, 0.0);
    EXPECT_LE(g->stroke_m, 0.07);
    EXPECT_LE(std::abs(g->stroke_m - gprev), o.max_gripper_velocity / o.servo_hz + kMicron);
    gprev = g->stroke_m;
  }
  const auto snap = rig.sim->snapshot();
  EXPECT_EQ(snap.rejected_commands, 0);
  EXPECT_EQ(snap.status.err_code, 0);
  EXPECT_EQ(snap.joint_commands, ticks);
  ExpectDisabledAtEnd(rig, r);
}

// The server process dies mid-run (SIGKILL: gone at once; SIGTERM: drains and exits 0): no more
// targets, the command freezes (hold) and the arm settles there, then the motors are disabled.
// The client retries UNAVAILABLE (and CANCELLED, which a draining server gives calls it cuts off)
// longer than the watchdog waits: the watchdog stops the run. A call failing another way during the
// SIGTERM drain would stop it as a policy error, after the same hold; both are accepted.
void WatchdogAfterServerStops(ServerProcess* server, int sig, std::unique_ptr<client::PolicyClient> client) {
  ASSERT_TRUE(client);
  auto session = client->CreateSession("open the drawer");
  ASSERT_TRUE(session.ok()) << session.status();
  RecordingSource src(session->get());
  Rig rig;
  Trace trace;
  ControllerOptions o;
  o.max_joint_velocity = 3.0;
  o.limit_margin = 0.05;
  o.watchdog_hold = milliseconds(500);
  o.watchdog_disable = milliseconds(1500);
  o.act_seed = 5;
  trace.Attach(&o, rig.sim.get());
  PiperController c(rig.rec.get(), rig.cameras(), client->info(), &src, o);
  std::atomic<bool> killed{false};
  Clock::time_point kill_time;
  int exit_code = -2;
  std::thread killer([&] {
    const auto deadline = Clock::now() + seconds(120);
    while (trace.targets < 12 && Clock::now() < deadline) std::this_thread::sleep_for(milliseconds(5));
    kill_time = Clock::now();
    killed = true;
    exit_code = server->Signal(sig, seconds(60));
  });
  const RunResult r = c.Run();
  killer.join();
  ASSERT_TRUE(killed);
  EXPECT_FALSE(server->running());
  if (sig == SIGTERM) {
    EXPECT_EQ(exit_code, 0) << server->log();
  }
  if (sig == SIGKILL || r.reason == StopReason::kWatchdog) {
    ASSERT_EQ(r.reason, StopReason::kWatchdog) << r.message;
    EXPECT_NE(r.message.find("no new target"), std::string::npos) << r.message;
  } else {
    ASSERT_EQ(r.reason, StopReason::kPolicyError) << r.message;
    EXPECT_NE(r.message.find("held"), std::string::npos) << r.message;
  }
  EXPECT_TRUE(r.watchdog_held);
  EXPECT_GE(r.steps, 12);

  std::vector<Event> ticks;
  {
    std::lock_guard<std::mutex> lock(trace.mu);
    for (const auto& e : trace.events)
      if (!e.is_target) ticks.push_back(e);
  }
  // The trailing run of holding ticks: after the server stopped, all at one command.
  ASSERT_FALSE(ticks.empty());
  ASSERT_TRUE(ticks.back().holding);
  size_t first = ticks.size() - 1;
  while (first > 0 && ticks[first - 1].holding) --first;
  EXPECT_TRUE(ticks[first].time > kill_time) << "the hold began before the server stopped";
  EXPECT_GT(ticks.size() - first, 20u);  // ~1 s of holding at 200 Hz.
  for (size_t i = first; i < ticks.size(); ++i) {
    for (int j = 0; j < 6; ++j) ASSERT_EQ(ticks[i].v[j], ticks[first].v[j]) << "tick " << i << " joint " << j + 1;
  }
  // The arm settled at the held command (1 s is more than 30 time constants).
  for (int j = 0; j < 6; ++j) EXPECT_NEAR(ticks.back().arm_q[j], ticks.back().v[j], 2e-3) << "joint " << j + 1;
  EXPECT_EQ(r.last_command, ticks.back().v);
  ExpectDisabledAtEnd(rig, r);
}

TEST_F(ClientIntegrationPiper, WatchdogHoldsThenDisablesWhenTheServerIsKilled) {
  REQUIRE_SERVER_BINARY();
  ASSERT_TRUE(StartServer(&server_));
  WatchdogAfterServerStops(&server_, SIGKILL, Connect(server_));
}

TEST_F(ClientIntegrationPiper, WatchdogHoldsThenDisablesWhenTheServerIsTerminated) {
  REQUIRE_SERVER_BINARY();
  ASSERT_TRUE(StartServer(&server_));
  WatchdogAfterServerStops(&server_, SIGTERM, Connect(server_));
}

TEST_F(ClientIntegrationPiper, ArmFaultsStopTheRunWithMotorsDisabled) {
  REQUIRE_SERVER_BINARY();
  ASSERT_TRUE(StartServer(&server_));
  auto client = Connect(server_);
  ASSERT_TRUE(client);
  for (int variant = 0; variant < 2; ++variant) {
    SCOPED_TRACE(variant == 0 ? "collision (0x2A1)" : "over-current of motor 3 (0x263)");
    auto session = client->CreateSession("stack the blocks");
    ASSERT_TRUE(session.ok()) << session.status();
    RecordingSource src(session->get());
    Rig rig;
    Trace trace;
    ControllerOptions o = Options();
    trace.Attach(&o, rig.sim.get());
    PiperController c(rig.rec.get(), rig.cameras(), client->info(), &src, o);
    std::thread inject([&] {
      const auto deadline = Clock::now() + seconds(120);
      while (trace.targets < 5 && Clock::now() < deadline) std::this_thread::sleep_for(milliseconds(5));
      if (variant == 0) {
        rig.sim->InjectArmFault(kArmCollision);
      } else {
        rig.sim->InjectMotorError(3, 0x04);
      }
    });
    const RunResult r = c.Run();
    inject.join();
    EXPECT_EQ(r.reason, StopReason::kArmFault) << r.message;
    EXPECT_NE(r.message.find(variant == 0 ? "collision" : "motor error bits 0x4"), std::string::npos) << r.message;
    EXPECT_GE(r.steps, 5);
    EXPECT_GE(src.chunks().size(), 1u);
    if (variant == 0) {
      EXPECT_EQ(r.final_state.status.arm_status, kArmCollision);
    } else {
      EXPECT_EQ(r.final_state.motor_status[2] & 0x04, 0x04);
    }
    ExpectDisabledAtEnd(rig, r);
  }
  // The server is unaffected.
  EXPECT_TRUE(server_.WaitServing(seconds(10)));
}

TEST_F(ClientIntegrationPiper, EefDeltaAddsServedDeltasToTheMeasuredPoseWithinClamps) {
  REQUIRE_SERVER_BINARY();
  ASSERT_TRUE(StartServer(&server_));
  auto client = Connect(server_);
  ASSERT_TRUE(client);
  const v1::PolicyInfo& info = client->info();
  const int replan = info.replan_steps();
  auto session = client->CreateSession("wipe the table");
  ASSERT_TRUE(session.ok()) << session.status();
  RecordingSource src(session->get());

  SimPiperOptions so = Rig::DefaultSim();
  so.initial_pose = {0.25, 0.05, 0.30, 0.1, 1.2, -0.3};
  Rig rig(so);
  Trace trace;
  ControllerOptions o = Options();
  o.action_space = ActionSpace::kEefDelta;
  o.max_steps = 25;
  o.act_seed = 3;
  o.eef.max_delta_m = 0.01;
  o.eef.max_delta_rad = 0.05;
  o.eef.max_linear_velocity = 0.1;
  o.eef.max_angular_velocity = 0.5;
  o.eef.workspace_lower = {0.2, -0.05, 0.25};
  o.eef.workspace_upper = {0.32, 0.1, 0.36};
  trace.Attach(&o, rig.sim.get());
  PiperController c(rig.rec.get(), rig.cameras(), info, &src, o);
  const RunResult r = c.Run();
  ASSERT_EQ(r.reason, StopReason::kCompleted) << r.message << "\n" << server_.log();
  EXPECT_EQ(r.executor.steps, 25);

  const auto chunks = src.chunks();
  const auto observations = src.observations();
  ASSERT_EQ(observations.size(), 25u);
  // The state is the end pose (+ gripper + 0).
  const auto& s0 = observations.at(0).state();
  ASSERT_EQ(s0.size(), 8);
  EXPECT_NEAR(s0[0], 0.25, kMicron);
  EXPECT_NEAR(s0[4], 1.2, kCount);
  EXPECT_NEAR(s0[5], -0.3, kCount);
  EXPECT_EQ(s0[7], 0.f);

  std::vector<Event> events;
  {
    std::lock_guard<std::mutex> lock(trace.mu);
    events = trace.events;
  }
  // Each target: the pose its observation reported + the served delta, limited per step.
  int64_t targets = 0, limited = 0, last_step = -1;
  for (const Event& e : events) {
    if (!e.is_target) continue;
    ++targets;
    EXPECT_GT(e.step, last_step);
    last_step = e.step;
    const auto a = ServedAction(chunks, replan, e.step);
    ASSERT_EQ(a.size(), 7u);
    const auto& st = observations.at(e.step).state();
    const EndPose measured{st[0], st[1], st[2], st[3], st[4], st[5]};
    EndPose expected;
    double g = 0;
    limited += EefTargetFromAction(a, measured, o.eef, GripperUnits::kSigned, 0.07, &expected, &g);
    const Command want = PoseToCommand(expected);
    for (int k = 0; k < 6; ++k) {
      EXPECT_NEAR(WrapAngle(e.v[k] - want[k]), 0.0, 1e-6) << "step " << e.step << " component " << k;
    }
    EXPECT_LE(std::hypot(e.v[0] - st[0], e.v[1] - st[1], e.v[2] - st[2]), o.eef.max_delta_m + 1e-6);
    for (int k = 3; k < 6; ++k) EXPECT_LE(std::abs(WrapAngle(e.v[k] - st[k])), o.eef.max_delta_rad + 1e-6);
    EXPECT_NEAR(e.gripper_m, g, 1e-9);
  }
  EXPECT_EQ(last_step, 24);
  EXPECT_EQ(targets, r.steps);
  // The delta limits counted every step they acted on (the policy thread counts all 25 steps).
  EXPECT_GE(r.delta_clamps, limited);
  EXPECT_LE(r.delta_clamps, limited + (25 - targets));

  // On the wire: MOVE P and pose targets only, inside the box, within the velocity clamps.
  const auto sent = rig.rec->sent();
  EXPECT_TRUE(SentJointTargets(sent).empty());
  for (const auto& s : sent) {
    if (s.frame.id != kIdMotionControl) continue;
    auto m = DecodeMotionControl(s.frame);
    ASSERT_TRUE(m.ok());
    EXPECT_EQ(m->move_mode, kMoveModeP);
    EXPECT_EQ(m->ctrl_mode, kCtrlModeCan);
  }
  const auto poses = SentPoseTargets(sent);
  ASSERT_GT(poses.size(), 100u);
  EndPose prev = so.initial_pose;
  for (const auto& p : poses) {
    const Command v = PoseToCommand(p), pv = PoseToCommand(prev);
    for (int k = 0; k < 3; ++k) {
      EXPECT_GE(v[k], o.eef.workspace_lower[k] - kMicron);
      EXPECT_LE(v[k], o.eef.workspace_upper[k] + kMicron);
    }
    EXPECT_LE(std::hypot(v[0] - pv[0], v[1] - pv[1], v[2] - pv[2]),
              o.eef.max_linear_velocity / o.servo_hz + 2 * kMicron);
    for (int k = 3; k < 6; ++k) {
      EXPECT_LE(std::abs(WrapAngle(v[k] - pv[k])), o.eef.max_angular_velocity / o.servo_hz + 2 * kCount);
    }
    prev = p;
  }
  // The simulated arm followed the pose commands (it has no IK: its joints stay put).
  const auto snap = rig.sim->snapshot();
  EXPECT_EQ(snap.pose_commands, static_cast<int64_t>(poses.size()));
  EXPECT_EQ(snap.rejected_commands, 0);
  EXPECT_EQ(snap.joint_commands, 0);
  double moved = 0, tracking = 0;
  int ticks = 0;
  for (const Event& e : events) {
    if (e.is_target) continue;
    ++ticks;
    tracking += std::hypot(e.arm_pose.x - e.v[0], e.arm_pose.y - e.v[1], e.arm_pose.z - e.v[2]);
    moved += std::hypot(so.initial_pose.x - e.v[0], so.initial_pose.y - e.v[1], so.initial_pose.z - e.v[2]);
  }
  const double travelled =
      std::hypot(snap.pose.x - so.initial_pose.x, snap.pose.y - so.initial_pose.y, snap.pose.z - so.initial_pose.z);
  EXPECT_LE(travelled, 25 * o.eef.max_delta_m + 1e-4);  // Each target is at most one delta away.
  ASSERT_GT(moved / ticks, 0.002) << "the served deltas hardly moved the command";
  EXPECT_LT(tracking, 0.5 * moved);  // About a tenth here.
  ExpectDisabledAtEnd(rig, r);
}

// The stwam-piper binary with --can=sim: runs to --max_steps and exits 0 (joint and eef_delta);
// SIGTERM stops it with exit 0; the server killed under it trips the watchdog (exit 1). Every run
// reports the motors disabled.
TEST_F(ClientIntegrationPiper, BinaryRunsStopsOnSigtermAndTripsTheWatchdog) {
  REQUIRE_SERVER_BINARY();
  if (PiperBinary().empty()) GTEST_SKIP() << "this build has no stwam-piper";
  ASSERT_TRUE(StartServer(&server_));
  TempDir dir;
  auto args = [&](std::vector<std::string> extra) {
    std::vector<std::string> a = {PiperBinary(),
                                  "--server=" + server_.address(),
                                  "--can=sim",
                                  "--yes",
                                  "--cameras=front=synthetic:80x60,wrist=synthetic",
                                  "--instruction=put the cup on the saucer",
                                  "--connect_timeout_s=120",
                                  "--sim_tau_ms=30"};
    a.insert(a.end(), extra.begin(), extra.end());
    return a;
  };
  {
    const pid_t pid =
        SpawnWithLog(args({"--max_steps=15", "--act_seed=3", "--replan_steps=10"}), dir.File("joint.log"));
    EXPECT_EQ(Wait(pid, seconds(120)), 0) << Slurp(dir.File("joint.log"));
    const std::string out = Slurp(dir.File("joint.log"));
    EXPECT_NE(out.find("model stwam-tiny, action_dim 7, state_dim 8"), std::string::npos) << out;
    EXPECT_NE(out.find("stopped: completed (15 control steps)"), std::string::npos) << out;
    EXPECT_NE(out.find("steps=15 queries=2 frames_pushed=13"), std::string::npos) << out;
    EXPECT_NE(out.find("motors_disabled=1"), std::string::npos) << out;
  }
  {
    const pid_t pid = SpawnWithLog(args({"--max_steps=12", "--action_space=eef_delta", "--max_eef_delta_m=0.005"}),
                                   dir.File("eef.log"));
    EXPECT_EQ(Wait(pid, seconds(120)), 0) << Slurp(dir.File("eef.log"));
    const std::string out = Slurp(dir.File("eef.log"));
    EXPECT_NE(out.find("stopped: completed (12 control steps)"), std::string::npos) << out;
    EXPECT_NE(out.find("motors_disabled=1"), std::string::npos) << out;
  }
  {  // SIGTERM while it runs: an operator stop.
    const double acts = ActsOk(server_);
    const pid_t pid = SpawnWithLog(args({}), dir.File("term.log"));
    const auto deadline = Clock::now() + seconds(120);
    while (ActsOk(server_) < acts + 2 && Clock::now() < deadline) std::this_thread::sleep_for(milliseconds(20));
    kill(pid, SIGTERM);
    EXPECT_EQ(Wait(pid, seconds(60)), 0) << Slurp(dir.File("term.log"));
    const std::string out = Slurp(dir.File("term.log"));
    EXPECT_NE(out.find("stopped: operator stop"), std::string::npos) << out;
    EXPECT_NE(out.find("motors_disabled=1"), std::string::npos) << out;
  }
  {  // The server killed under it: hold, then disable (exit 1).
    const double acts = ActsOk(server_);
    const pid_t pid = SpawnWithLog(args({"--watchdog_hold_ms=200", "--watchdog_disable_ms=600"}), dir.File("kill.log"));
    const auto deadline = Clock::now() + seconds(120);
    while (ActsOk(server_) < acts + 2 && Clock::now() < deadline) std::this_thread::sleep_for(milliseconds(20));
    server_.Signal(SIGKILL, seconds(30));
    EXPECT_EQ(Wait(pid, seconds(60)), 1) << Slurp(dir.File("kill.log"));
    const std::string out = Slurp(dir.File("kill.log"));
    // The watchdog (0.6 s) acts long before the client's retries (1.2 s or more) give up.
    EXPECT_NE(out.find("stopped: watchdog"), std::string::npos) << out;
    EXPECT_NE(out.find("watchdog_held=1 motors_disabled=1"), std::string::npos) << out;
  }
}

}  // namespace
}  // namespace stwam::piper
