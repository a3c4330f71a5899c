// End-to-end: the client library and stwam-sim against a real `stwam-server --preset tiny`.
#include <fcntl.h>
#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cmath>
#include <csignal>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <future>
#include <nlohmann/json.hpp>
#include <sstream>
#include <thread>

#include "client/chunk_executor.h"
#include "client/image_encoding.h"
#include "client/policy_client.h"
#include "server/server_process.h"

namespace stwam::client {
namespace {

using server::testing::ServerProcess;
using server::testing::TempDir;
using std::chrono::seconds;

std::string SimBinary() {
#ifdef STWAM_SIM_BINARY
  return STWAM_SIM_BINARY;
#else
  return "";
#endif
}

#define REQUIRE_SERVER_BINARY()                                                                                 \
  do {                                                                                                          \
    if (server::testing::ServerBinary().empty())                                                                \
      GTEST_SKIP() << "this build has no stwam-server (build it: ninja stwam-server); end-to-end test skipped"; \
  } while (0)

// Runs a command to completion with stdout+stderr in `log`; returns its exit status (-1 on signal).
int RunCommand(const std::vector<std::string>& args, const std::string& log) {
  const pid_t pid = server::testing::SpawnWithLog(args, log);
  int status = 0;
  waitpid(pid, &status, 0);
  return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
}

std::string Slurp(const std::string& path) {
  std::ifstream in(path);
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

double Metric(const ServerProcess& s, const std::string& name, const std::vector<std::string>& must_contain = {}) {
  double total = 0;
  for (const auto& [key, value] :
       server::testing::ParsePrometheus(server::testing::HttpGet(s.metrics_port(), "/metrics"))) {
    if (key.rfind(name, 0) != 0) continue;
    if (key.size() > name.size() && key[name.size()] != '{') continue;
    bool all = true;
    for (const auto& m : must_contain) all &= key.find(m) != std::string::npos;
    if (all) total += value;
  }
  return total;
}

std::vector<uint8_t> Pattern(int w, int h, int variant) {
  std::vector<uint8_t> d(static_cast<size_t>(w) * h * 3);
  for (size_t i = 0; i < d.size(); ++i) d[i] = static_cast<uint8_t>((i * 7 + variant * 31) & 255);
  return d;
}

v1::Observation MakeObs(const v1::PolicyInfo& info, int64_t step, std::optional<uint64_t> seed = std::nullopt,
                        int state_size = 8) {
  const auto a = Pattern(96, 96, static_cast<int>(step)), b = Pattern(80, 60, static_cast<int>(step) + 1);
  std::vector<float> state(8, 0.1f * static_cast<float>(step));
  auto obs = BuildObservation(info, step, {{a.data(), 96, 96}, {b.data(), 80, 60}}, state, {}, seed);
  EXPECT_TRUE(obs.ok()) << obs.status();
  if (state_size != 8) obs->mutable_state()->Resize(state_size, 0.f);
  return *obs;
}

class ClientIntegration : public ::testing::Test {
 protected:
  bool StartServer(const std::vector<std::string>& extra = {}) {
    std::string error;
    if (!server_.Start(extra, &error)) {
      ADD_FAILURE() << error;
      return false;
    }
    return true;
  }
  ClientOptions Options() const {
    ClientOptions o;
    o.target = server_.address();
    o.connect_timeout = std::chrono::seconds(120);
    return o;
  }
  ServerProcess server_;
};

TEST_F(ClientIntegration, SessionLifecycleActPushAndStream) {
  REQUIRE_SERVER_BINARY();
  ASSERT_TRUE(StartServer());
  auto client = PolicyClient::Connect(Options());
  ASSERT_TRUE(client.ok()) << client.status() << "\n" << server_.log();
  const v1::PolicyInfo& info = (*client)->info();
  EXPECT_EQ(info.api_version(), "stwam.v1");
  ASSERT_EQ(info.cameras_size(), 2);
  EXPECT_EQ(info.cameras(0).name(), "front");
  EXPECT_EQ(info.cameras(0).width(), 48);
  EXPECT_EQ(info.cameras(0).height(), 64);
  EXPECT_EQ(info.state_dim(), 8);
  EXPECT_EQ(info.action_dim(), 7);
  const int H = info.action_horizon();

  auto session = (*client)->CreateSession("put the red cube on the blue plate");
  ASSERT_TRUE(session.ok()) << session.status();
  Session& s = **session;
  EXPECT_EQ(s.id().size(), 32u);

  // Act at 0 (images resized client-side from 96x96 and 80x60), history at 1-2, Act at 3 twice
  // with one seed: a repeated step replaces itself, so the chunk repeats.
  auto c0 = s.Act(MakeObs(info, 0));
  ASSERT_TRUE(c0.ok()) << c0.status();
  EXPECT_EQ(c0->step(), 0);
  EXPECT_EQ(c0->actions_size(), H * 7);
  for (float v : c0->actions()) EXPECT_TRUE(std::isfinite(v));
  auto pushed = s.PushFrames({MakeObs(info, 1), MakeObs(info, 2)});
  ASSERT_TRUE(pushed.ok()) << pushed.status();
  EXPECT_EQ(pushed->accepted(), 2);
  EXPECT_EQ(pushed->latest_step(), 2);
  auto c3 = s.Act(MakeObs(info, 3, 77));
  auto c3b = s.Act(MakeObs(info, 3, 77));
  ASSERT_TRUE(c3.ok() && c3b.ok());
  EXPECT_EQ(std::vector<float>(c3->actions().begin(), c3->actions().end()),
            std::vector<float>(c3b->actions().begin(), c3b->actions().end()));
  // Going backwards is the server's FAILED_PRECONDITION, passed through unchanged.
  EXPECT_EQ(s.Act(MakeObs(info, 1)).status().code(), absl::StatusCode::kFailedPrecondition);

  ASSERT_TRUE(s.Reset("open the drawer").ok());
  EXPECT_EQ(s.episode(), 1u);
  EXPECT_EQ(s.instruction(), "open the drawer");

  {
    auto stream = s.OpenStream();
    ASSERT_TRUE(stream.ok()) << stream.status();
    // One Act in flight per session (the server's rule): wait for each chunk before the next query.
    auto r0 = (*stream)->SendAct(MakeObs(info, 0)).get();
    ASSERT_TRUE(r0.ok()) << r0.status();
    EXPECT_EQ(r0->episode(), 1u);
    auto f1 = (*stream)->SendFrames({MakeObs(info, 1)});
    auto bad = (*stream)->SendAct(MakeObs(info, 2, std::nullopt, /*state_size=*/5));
    auto f3 = (*stream)->SendAct(MakeObs(info, 3));
    EXPECT_TRUE(f1.get().ok());
    EXPECT_EQ(bad.get().status().code(), absl::StatusCode::kInvalidArgument);  // The stream goes on.
    auto r3 = f3.get();
    ASSERT_TRUE(r3.ok()) << r3.status();
    EXPECT_EQ(r3->step(), 3);
    EXPECT_TRUE((*stream)->Finish().ok());
  }

  // The server forgets the session (as after an idle eviction): the client re-creates it.
  {
    auto stub = v1::PolicyService::NewStub(server_.Channel());
    grpc::ClientContext ctx;
    v1::CloseSessionRequest req;
    req.set_session_id(s.id());
    v1::CloseSessionResponse resp;
    ASSERT_TRUE(stub->CloseSession(&ctx, req, &resp).ok());
  }
  const std::string old_id = s.id();
  auto c4 = s.Act(MakeObs(info, 4));
  ASSERT_TRUE(c4.ok()) << c4.status();
  EXPECT_EQ(s.reopened(), 1);
  EXPECT_NE(s.id(), old_id);

  EXPECT_TRUE(s.Close().ok());
  EXPECT_EQ(s.Close().code(), absl::StatusCode::kFailedPrecondition);
}

TEST_F(ClientIntegration, ConnectWaitsForTheModelAndSendsTheToken) {
  REQUIRE_SERVER_BINARY();
  TempDir dir;
  std::ofstream(dir.File("token")) << "s3cret\n";
  ASSERT_TRUE(StartServer({"--auth_token_file=" + dir.File("token"), "--debug_delay_model_load_s=2"}));
  ClientOptions o = Options();
  auto tok = ReadTokenFile(dir.File("token"));
  ASSERT_TRUE(tok.ok());
  EXPECT_EQ(*tok, "s3cret");
  o.auth_token = "wrong";
  auto bad = PolicyClient::Connect(o);
  ASSERT_FALSE(bad.ok());
  EXPECT_EQ(bad.status().code(), absl::StatusCode::kUnauthenticated);
  o.auth_token = *tok;
  auto good = PolicyClient::Connect(o);  // UNAVAILABLE while the model loads, then ready.
  ASSERT_TRUE(good.ok()) << good.status();
  EXPECT_GT((*good)->retries(), 0);
  EXPECT_TRUE((*good)->CreateSession("push the green puck onto the yellow target").ok());
}

class ClientIntegrationSim : public ClientIntegration {
 protected:
  // Runs stwam-sim against the server; returns its summary JSON.
  nlohmann::json RunSim(const std::vector<std::string>& extra, const TempDir& dir) {
    std::vector<std::string> args = {SimBinary(), "--server=" + server_.address(),
                                     "--summary_json=" + dir.File("summary.json"), "--connect_timeout_s=120"};
    args.insert(args.end(), extra.begin(), extra.end());
    const int rc = RunCommand(args, dir.File("sim.log"));
    EXPECT_EQ(rc, 0) << Slurp(dir.File("sim.log")) << "\nserver log:\n" << server_.log();
    std::ifstream in(dir.File("summary.json"));
    return nlohmann::json::parse(in, nullptr, /*allow_exceptions=*/false);
  }
};

TEST_F(ClientIntegrationSim, ShortEpisodesExecuteChunksAndPushAFrameEveryStep) {
  REQUIRE_SERVER_BINARY();
  if (SimBinary().empty()) GTEST_SKIP() << "this build has no stwam-sim";
  ASSERT_TRUE(StartServer());
  ASSERT_TRUE(server_.WaitServing(seconds(120)));
  const double frames_before = Metric(server_, "stwam_frames_total");
  TempDir dir;
  const auto j = RunSim({"--task=pick_place", "--episodes=2", "--max_steps=12", "--replan_steps=5", "--act_seed=1",
                         "--video=" + dir.File("videos")},
                        dir);
  ASSERT_TRUE(j.is_object());
  ASSERT_EQ(j["episodes"].size(), 2u);
  for (const auto& ep : j["episodes"]) {
    EXPECT_EQ(ep["steps"], 12);   // 12 steps (the random tiny model never succeeds).
    EXPECT_EQ(ep["queries"], 3);  // Steps 0, 5, 10.
    EXPECT_EQ(ep["chunks_executed"], 3);
    EXPECT_EQ(ep["frames_pushed"], 9);  // Every other step's observation went as history.
  }
  EXPECT_EQ(j["totals"]["steps"], 24);
  // The server saw one frame per control step: 6 Act observations + 18 pushed frames.
  EXPECT_EQ(Metric(server_, "stwam_frames_total") - frames_before, 24.0);
  EXPECT_EQ(Metric(server_, "stwam_requests_total", {"rpc=\"Act\"", "code=\"OK\""}), 6.0);
  EXPECT_EQ(Metric(server_, "stwam_requests_total", {"rpc=\"PushFrames\"", "code=\"OK\""}), 18.0);
  // One MP4 per episode.
  int videos = 0;
  for (const auto& f : std::filesystem::directory_iterator(dir.File("videos"))) {
    videos += f.path().extension() == ".mp4" && std::filesystem::file_size(f.path()) > 0;
  }
  EXPECT_EQ(videos, 2);
}

TEST_F(ClientIntegrationSim, StreamTransportWithPrefetchAndJpeg) {
  REQUIRE_SERVER_BINARY();
  if (SimBinary().empty()) GTEST_SKIP() << "this build has no stwam-sim";
  ASSERT_TRUE(StartServer());
  ASSERT_TRUE(server_.WaitServing(seconds(120)));
  const double frames_before = Metric(server_, "stwam_frames_total");
  TempDir dir;
  const auto j = RunSim({"--task=push", "--episodes=1", "--max_steps=12", "--replan_steps=5", "--prefetch",
                         "--prefetch_lead=2", "--transport=stream", "--encoding=jpeg", "--shift=compound"},
                        dir);
  ASSERT_TRUE(j.is_object());
  const auto& ep = j["episodes"][0];
  EXPECT_EQ(ep["steps"], 12);
  EXPECT_EQ(ep["queries"], 3);  // Steps 0, 3 (takes over at 5) and 8 (takes over at 10).
  EXPECT_EQ(ep["chunks_executed"], 3);
  EXPECT_EQ(ep["frames_pushed"], 9);
  EXPECT_EQ(Metric(server_, "stwam_frames_total") - frames_before, 12.0);
  EXPECT_EQ(Metric(server_, "stwam_requests_total", {"rpc=\"StreamSession/Act\"", "code=\"OK\""}), 3.0);
}

// Real-time chunking over the stream with an injected 150 ms: the lead follows the delay (at 20 Hz at
// least 3 steps, at most replan_steps - 1 = 9), every prefetched query carries the prefix, and the
// summary reports the stood-still time and the jerk split.
TEST_F(ClientIntegrationSim, RtcWithInjectedLatencyTracksTheDelay) {
  REQUIRE_SERVER_BINARY();
  if (SimBinary().empty()) GTEST_SKIP() << "this build has no stwam-sim";
  ASSERT_TRUE(StartServer());
  ASSERT_TRUE(server_.WaitServing(seconds(120)));
  TempDir dir;
  const auto j = RunSim({"--task=open_drawer", "--episodes=1", "--max_steps=40", "--replan_steps=10", "--prefetch",
                         "--prefetch_lead=1", "--rtc", "--track_delay", "--latency_ms=150", "--transport=stream"},
                        dir);
  ASSERT_TRUE(j.is_object());
  const auto& ep = j["episodes"][0];
  // The random model may open the drawer by chance: which frames its chunks see depends on the timing.
  const int steps = ep["steps"].get<int>();
  if (!ep["success"].get<bool>()) {
    EXPECT_EQ(steps, 40);
  }
  EXPECT_LE(steps, 40);
  // Step 0, then one query before each replan point (10, 20, 30, 40) the episode reached, 3-9 steps early;
  // 5 for the whole 40 steps.
  const int queries = ep["queries"].get<int>();
  EXPECT_GE(queries, 1 + steps / 10);
  EXPECT_LE(queries, 1 + (steps + 8) / 10);
  EXPECT_EQ(Metric(server_, "stwam_requests_total", {"rpc=\"StreamSession/Act\"", "code=\"OK\""}),
            static_cast<double>(queries));
  EXPECT_GE(ep["wait_s"].get<double>(), 0.15);  // At least the first, blocking query.
  EXPECT_GT(ep["within_jerk"].get<double>(), 0.0);
  EXPECT_GT(ep["boundary_jerk"].get<double>(), 0.0);
  EXPECT_DOUBLE_EQ(j["totals"]["wait_s"].get<double>(), ep["wait_s"].get<double>());
}

// One scripted-expert episode recorded by stwam-sim with `flag` (e.g. --expert_noise=0.006): its
// success, and the recorded states (8 floats per step) and actions (7 per step).
struct ExpertRecording {
  bool success = false;
  std::vector<float> states, actions;
};

std::vector<float> ReadFloats(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  std::vector<char> bytes((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  std::vector<float> out(bytes.size() / sizeof(float));
  std::memcpy(out.data(), bytes.data(), out.size() * sizeof(float));
  return out;
}

ExpertRecording RecordExpert(const TempDir& dir, const std::string& name, const std::string& task,
                             const std::vector<std::string>& flags) {
  std::vector<std::string> args = {SimBinary(),
                                   "--policy=expert",
                                   "--task=" + task,
                                   "--episodes=1",
                                   "--seed=3",
                                   "--camera_size=32",
                                   "--record=" + dir.File(name),
                                   "--summary_json=" + dir.File(name + ".json")};
  args.insert(args.end(), flags.begin(), flags.end());
  const int rc = RunCommand(args, dir.File(name + ".log"));
  EXPECT_EQ(rc, 0) << Slurp(dir.File(name + ".log"));
  ExpertRecording r;
  std::ifstream in(dir.File(name + ".json"));
  const auto summary = nlohmann::json::parse(in, nullptr, /*allow_exceptions=*/false);
  r.success = summary.is_object() && summary["episodes"][0]["success"].get<bool>();
  r.states = ReadFloats(dir.File(name + "/episode_000000/states.f32"));
  r.actions = ReadFloats(dir.File(name + "/episode_000000/actions.f32"));
  return r;
}

// Largest end-effector position gap (m) between two recordings over their common steps, and the
// number of leading steps whose states are identical.
std::pair<double, size_t> PathGap(const ExpertRecording& a, const ExpertRecording& b) {
  double gap = 0;
  size_t same = 0;
  const size_t steps = std::min(a.states.size(), b.states.size()) / 8;
  for (size_t t = 0; t < steps; ++t) {
    double g = 0;
    for (int i = 0; i < 3; ++i) g = std::max<double>(g, std::abs(a.states[8 * t + i] - b.states[8 * t + i]));
    if (g == 0 && same == t) ++same;
    gap = std::max(gap, g);
  }
  return {gap, same};
}

// Largest recorded position step (m): the experts never command more than 2 cm.
double MaxLabelStep(const ExpertRecording& r) {
  double m = 0;
  for (size_t t = 0; t < r.actions.size() / 7; ++t) {
    const float* a = &r.actions[7 * t];
    m = std::max<double>(m, std::sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]));
  }
  return m;
}

// --expert_noise perturbs the executed position deltas, not the recorded labels: the noisy recording
// still succeeds, its states leave the clean run's path, and every recorded action is the expert's
// own (position steps at most the expert's 2 cm; executed ones with 6 mm noise would exceed it).
TEST(ClientIntegrationSimExpert, NoisyExpertRecordsCleanLabelsAndStillSucceeds) {
  if (SimBinary().empty()) GTEST_SKIP() << "this build has no stwam-sim";
  TempDir dir;
  const ExpertRecording clean = RecordExpert(dir, "clean", "push", {"--expert_noise=0"});
  const ExpertRecording noisy = RecordExpert(dir, "noisy", "push", {"--expert_noise=0.006"});
  EXPECT_TRUE(clean.success);
  EXPECT_TRUE(noisy.success);
  ASSERT_GE(clean.states.size(), 8u * 10);
  ASSERT_GE(noisy.states.size(), 8u * 10);
  ASSERT_EQ(noisy.actions.size() / 7, noisy.states.size() / 8);
  for (int i = 0; i < 8; ++i) EXPECT_EQ(noisy.states[i], clean.states[i]) << "the first state is the same scene";
  const auto [gap, same] = PathGap(clean, noisy);
  EXPECT_GT(gap, 1e-3);
  EXPECT_LE(MaxLabelStep(noisy), 0.02 + 1e-5);
}

// --expert_detour moves the arm 6 cm off the expert's path (from step 5 or later) while the labels
// stay the expert's: the paths agree for at least 5 steps, then part by centimetres, the labels
// never exceed the expert's 2 cm step, and the expert still opens the drawer from where it was left.
TEST(ClientIntegrationSimExpert, DetourRecordsTheExpertsRecoveryAndStillSucceeds) {
  if (SimBinary().empty()) GTEST_SKIP() << "this build has no stwam-sim";
  TempDir dir;
  const ExpertRecording clean = RecordExpert(dir, "clean", "open_drawer", {"--expert_detour=0"});
  const ExpertRecording detour = RecordExpert(dir, "detour", "open_drawer", {"--expert_detour=0.06"});
  EXPECT_TRUE(clean.success);
  EXPECT_TRUE(detour.success);
  ASSERT_GE(detour.states.size(), 8u * 20);
  ASSERT_EQ(detour.actions.size() / 7, detour.states.size() / 8);
  const auto [gap, same] = PathGap(clean, detour);
  EXPECT_GE(same, 5u);
  EXPECT_LE(same, 41u) << "the detour starts at step 5..39";
  EXPECT_GT(gap, 0.01);
  EXPECT_LE(MaxLabelStep(detour), 0.02 + 1e-5);

  // --expert_detour_start picks the window: a detour at step 30 exactly leaves the first 30 or 31
  // states as they were (step 30's state is recorded before its action), and still succeeds.
  const ExpertRecording late =
      RecordExpert(dir, "late", "open_drawer", {"--expert_detour=0.06", "--expert_detour_start=30:31"});
  EXPECT_TRUE(late.success);
  const auto [late_gap, late_same] = PathGap(clean, late);
  EXPECT_GE(late_same, 30u);
  EXPECT_LE(late_same, 31u);
  EXPECT_GT(late_gap, 0.01);
  EXPECT_LE(MaxLabelStep(late), 0.02 + 1e-5);
  EXPECT_NE(RunCommand({SimBinary(), "--policy=expert", "--task=open_drawer", "--episodes=1", "--expert_detour=0.06",
                        "--expert_detour_start=9:9"},
                       dir.File("bad.log")),
            0);
  EXPECT_NE(Slurp(dir.File("bad.log")).find("--expert_detour_start must be FIRST:END"), std::string::npos)
      << Slurp(dir.File("bad.log"));
}

// --expert_start_offset moves the arm, unrecorded, to a seeded random start in the plane before the
// expert begins: the first recorded state lies centimetres from the usual start at the same height,
// the same seed gives the same start, the labels stay expert-sized steps, and the expert still succeeds.
TEST(ClientIntegrationSimExpert, StartOffsetMovesTheStartAndTheExpertStillSucceeds) {
  if (SimBinary().empty()) GTEST_SKIP() << "this build has no stwam-sim";
  TempDir dir;
  const ExpertRecording clean = RecordExpert(dir, "clean", "pick_place", {});
  const ExpertRecording moved = RecordExpert(dir, "moved", "pick_place", {"--expert_start_offset=0.08"});
  const ExpertRecording again = RecordExpert(dir, "again", "pick_place", {"--expert_start_offset=0.08"});
  EXPECT_TRUE(clean.success);
  EXPECT_TRUE(moved.success);
  ASSERT_GE(clean.states.size(), 8u);
  ASSERT_GE(moved.states.size(), 8u);
  const double planar = std::hypot(moved.states[0] - clean.states[0], moved.states[1] - clean.states[1]);
  EXPECT_GT(planar, 0.005);
  EXPECT_LT(planar, 0.08 + 0.003) << "the start lies inside the disc (2 mm tolerance of the move)";
  EXPECT_NEAR(moved.states[2], clean.states[2], 0.01);
  EXPECT_EQ(moved.states, again.states);
  EXPECT_LE(MaxLabelStep(moved), 0.02 + 1e-5);
  EXPECT_NE(RunCommand({SimBinary(), "--policy=expert", "--task=push", "--episodes=1", "--expert_start_offset=0.3"},
                       dir.File("bad.log")),
            0);
  EXPECT_NE(Slurp(dir.File("bad.log")).find("--expert_start_offset must be in [0, 0.2] m"), std::string::npos)
      << Slurp(dir.File("bad.log"));
}

// --record_labels=expert (DAgger): the server's policy drives while the recorded actions are the
// expert's for the states the policy reached. The random tiny policy leaves the expert's path, the
// first label is exactly the expert's first action (same scene, fresh expert), every label is an
// expert-sized step, and the episode says whose labels it holds.
TEST_F(ClientIntegrationSim, ExpertLabelsRecordTheExpertsActionsWhereThePolicyDrove) {
  REQUIRE_SERVER_BINARY();
  if (SimBinary().empty()) GTEST_SKIP() << "this build has no stwam-sim";
  ASSERT_TRUE(StartServer());
  ASSERT_TRUE(server_.WaitServing(seconds(120)));
  TempDir dir;
  const auto j = RunSim({"--task=open_drawer", "--episodes=1", "--seed=3", "--max_steps=24", "--act_seed=1",
                         "--record=" + dir.File("dagger"), "--record_labels=expert"},
                        dir);
  ASSERT_TRUE(j.is_object());
  ExpertRecording driven;
  driven.states = ReadFloats(dir.File("dagger/episode_000000/states.f32"));
  driven.actions = ReadFloats(dir.File("dagger/episode_000000/actions.f32"));
  ASSERT_EQ(driven.states.size(), 8u * 24);
  ASSERT_EQ(driven.actions.size(), 7u * 24);
  std::ifstream meta_file(dir.File("dagger/episode_000000/meta.json"));
  const auto meta = nlohmann::json::parse(meta_file, nullptr, /*allow_exceptions=*/false);
  ASSERT_TRUE(meta.is_object());
  EXPECT_EQ(meta["labels"], "expert");
  EXPECT_FALSE(meta["success"].get<bool>());

  const ExpertRecording expert = RecordExpert(dir, "expert", "open_drawer", {});
  ASSERT_GE(expert.actions.size(), 7u * 24);
  for (int i = 0; i < 7; ++i) EXPECT_EQ(driven.actions[i], expert.actions[i]) << "label 0, component " << i;
  const auto [gap, same] = PathGap(expert, driven);
  EXPECT_GT(gap, 1e-3) << "the random policy should have left the expert's path";
  EXPECT_LT(same, 24u);
  EXPECT_LE(MaxLabelStep(driven), 0.02 + 1e-5);
  double label_gap = 0;  // Where the states parted, the expert's labels follow the policy's states.
  for (size_t k = 7 * same; k < 7u * 24; ++k)
    label_gap = std::max<double>(label_gap, std::abs(driven.actions[k] - expert.actions[k]));
  EXPECT_GT(label_gap, 0.0);

  EXPECT_NE(RunCommand({SimBinary(), "--policy=expert", "--task=open_drawer", "--episodes=1",
                        "--record=" + dir.File("bad"), "--record_labels=expert"},
                       dir.File("bad.log")),
            0);
  EXPECT_NE(Slurp(dir.File("bad.log")).find("--record_labels=expert needs --policy=server"), std::string::npos)
      << Slurp(dir.File("bad.log"));
}

// --expert_takeover: the policy drives up to the drawn step, then a fresh expert; only the expert's part
// is recorded, with its own (executed) actions. With the window 10:11 the takeover is at step 10, so the
// first recorded state is the DAgger run's state 10 (the same policy drove there) and the first action
// that run's label 10 (a fresh drawer expert and the labeller that followed the random policy are both
// still approaching); after it the expert drives, so the states part from the policy's.
TEST_F(ClientIntegrationSim, ExpertTakeoverRecordsTheExpertFromWhereThePolicyLeftOff) {
  REQUIRE_SERVER_BINARY();
  if (SimBinary().empty()) GTEST_SKIP() << "this build has no stwam-sim";
  ASSERT_TRUE(StartServer());
  ASSERT_TRUE(server_.WaitServing(seconds(120)));
  TempDir dir;
  const std::vector<std::string> common = {"--task=open_drawer", "--episodes=1", "--seed=3", "--max_steps=30",
                                           "--act_seed=1"};
  auto args = common;
  args.insert(args.end(), {"--record=" + dir.File("dagger"), "--record_labels=expert"});
  ASSERT_TRUE(RunSim(args, dir).is_object());
  args = common;
  args.insert(args.end(), {"--record=" + dir.File("takeover"), "--expert_takeover=10:11"});
  const auto j = RunSim(args, dir);
  ASSERT_TRUE(j.is_object());
  EXPECT_EQ(j["episodes"][0]["takeover_step"], 10);
  const auto dagger_states = ReadFloats(dir.File("dagger/episode_000000/states.f32"));
  const auto dagger_labels = ReadFloats(dir.File("dagger/episode_000000/actions.f32"));
  ExpertRecording took;
  took.states = ReadFloats(dir.File("takeover/episode_000000/states.f32"));
  took.actions = ReadFloats(dir.File("takeover/episode_000000/actions.f32"));
  ASSERT_EQ(dagger_states.size(), 8u * 30);
  ASSERT_EQ(took.states.size(), 8u * 20);
  ASSERT_EQ(took.actions.size(), 7u * 20);
  std::ifstream meta_file(dir.File("takeover/episode_000000/meta.json"));
  const auto meta = nlohmann::json::parse(meta_file, nullptr, /*allow_exceptions=*/false);
  ASSERT_TRUE(meta.is_object());
  EXPECT_EQ(meta["first_step"], 10);
  EXPECT_EQ(meta["labels"], "executed");
  for (int i = 0; i < 8; ++i) EXPECT_EQ(took.states[i], dagger_states[8 * 10 + i]) << "state 10, component " << i;
  for (int i = 0; i < 7; ++i) EXPECT_EQ(took.actions[i], dagger_labels[7 * 10 + i]) << "action 10, component " << i;
  double parted = 0;
  for (int i = 0; i < 3; ++i)
    parted = std::max<double>(parted, std::abs(took.states[8 * 5 + i] - dagger_states[8 * 15 + i]));
  EXPECT_GT(parted, 1e-3) << "from the takeover on the expert drives, not the random policy";
  EXPECT_LE(MaxLabelStep(took), 0.02 + 1e-5);

  EXPECT_NE(RunCommand({SimBinary(), "--policy=expert", "--task=open_drawer", "--episodes=1",
                        "--record=" + dir.File("bad"), "--expert_takeover=10:20"},
                       dir.File("bad.log")),
            0);
  EXPECT_NE(Slurp(dir.File("bad.log")).find("--expert_takeover needs --policy=server"), std::string::npos)
      << Slurp(dir.File("bad.log"));
}

// Fault injection: the server crashes (SIGKILL) and a new one starts on the same port while the
// robot runs. The library retries UNAVAILABLE with backoff, then re-creates the lost session.
TEST_F(ClientIntegration, ServerRestartIsTransparentToTheClient) {
  REQUIRE_SERVER_BINARY();
  ASSERT_TRUE(StartServer());
  ClientOptions o = Options();
  o.max_attempts = 60;  // Enough backoff (capped at 1 s) to span a restart and the model load.
  o.max_backoff = std::chrono::milliseconds(1000);
  auto client = PolicyClient::Connect(o);
  ASSERT_TRUE(client.ok()) << client.status();
  const v1::PolicyInfo& info = (*client)->info();
  auto session = (*client)->CreateSession("open the drawer");
  ASSERT_TRUE(session.ok()) << session.status();
  Session& s = **session;
  ASSERT_TRUE(s.Act(MakeObs(info, 0)).ok());
  const std::string old_id = s.id();
  const int port = server_.grpc_port();
  server_.Signal(SIGKILL, seconds(10));

  ServerProcess restarted;
  std::string error;
  auto start = std::async(std::launch::async, [&] {
    std::this_thread::sleep_for(std::chrono::milliseconds(500));  // The client sees the outage first.
    return restarted.Start({"--listen=127.0.0.1:" + std::to_string(port)}, &error);
  });
  auto pushed = s.PushFrames({MakeObs(info, 1)});
  ASSERT_TRUE(start.get()) << error;
  ASSERT_TRUE(pushed.ok()) << pushed.status() << "\n" << restarted.log();
  auto chunk = s.Act(MakeObs(info, 2));
  ASSERT_TRUE(chunk.ok()) << chunk.status();
  EXPECT_EQ(chunk->step(), 2);
  EXPECT_EQ(chunk->actions_size(), info.action_horizon() * 7);
  EXPECT_EQ(s.reopened(), 1);
  EXPECT_NE(s.id(), old_id);
  EXPECT_GT((*client)->retries(), 0);
  EXPECT_EQ(restarted.grpc_port(), port);
  EXPECT_EQ(restarted.Signal(SIGTERM, seconds(60)), 0);
}

}  // namespace
}  // namespace stwam::client
