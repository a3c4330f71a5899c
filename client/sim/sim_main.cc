// stwam-sim: MuJoCo rollouts of the Piper-like arm against a policy server (or a scripted expert),
// with visual shifts, episode recording, per-episode videos and a success-rate table.
//
//   stwam-sim --server=127.0.0.1:50051 --task=all --episodes=20
//   stwam-sim --policy=expert --task=pick_place --episodes=50 --record=/data/piper_pick
//   stwam-sim --server=... --shift=lighting --shift_strength=0.8 --video=/tmp/videos
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <optional>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

#include "absl/flags/flag.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "client/chunk_executor.h"
#include "client/connection_flags.h"
#include "client/executor_flags.h"
#include "client/image_encoding.h"
#include "client/policy_client.h"
#include "client/sim/env.h"
#include "client/sim/episode_writer.h"
#include "client/sim/render.h"
#include "client/sim/shift.h"
#include "client/sim/tasks.h"
#include "common/flags.h"

ABSL_FLAG(std::string, policy, "server", "server (query a stwam-server) or expert (scripted, privileged state)");
ABSL_FLAG(std::string, transport, "unary", "unary (Act/PushFrames) or stream (StreamSession)");
ABSL_FLAG(std::string, encoding, "raw", "image encoding on the wire: raw, jpeg or png");
ABSL_FLAG(int, jpeg_quality, 90, "JPEG quality 1..100");
ABSL_FLAG(std::string, task, "all", "task name, comma-separated list, or all (pick_place, push, open_drawer)");
ABSL_FLAG(int, episodes, 10, "episodes per task");
ABSL_FLAG(uint64_t, seed, 0, "seed of the first episode; episode i uses seed + i");
ABSL_FLAG(int, latency_ms, 0, "extra delay per Act, in ms, before its chunk is used (emulates a remote GPU)");
ABSL_FLAG(int, max_steps, 300, "control steps per episode before it counts as a failure");
ABSL_FLAG(std::string, action_mode, "eef_delta", "eef_delta or joint_position");
ABSL_FLAG(int, camera_size, 96, "with --policy=expert: width and height of each camera");
ABSL_FLAG(double, expert_noise, 0.0,
          "with --policy=expert: std (m) of Gaussian noise added to the executed position deltas; the recorded "
          "action stays the expert's, so a dataset shows how to recover from small errors (DART)");
ABSL_FLAG(double, expert_detour, 0.0,
          "with --policy=expert: once per episode, at a random step in --expert_detour_start, the arm leaves the "
          "expert's path and moves this many metres in a random direction (1 cm per step) while the recorded "
          "actions stay the expert's, so a dataset shows how to recover from large errors");
ABSL_FLAG(std::string, expert_detour_start, "5:40",
          "with --expert_detour: FIRST:END, the detour starts at a uniformly random control step in [FIRST, END)");
ABSL_FLAG(double, expert_start_offset, 0.0,
          "with --policy=expert: before each episode the arm moves, unrecorded, to a random point of the horizontal "
          "disc of this radius (m) around its start, and the expert starts from there, so that where the arm is "
          "no longer tells which way the expert will go");
ABSL_FLAG(std::string, record_labels, "executed",
          "with --record: the action recorded per step, executed (what ran) or expert (with --policy=server: the "
          "scripted expert's action for the state the policy reached, while the policy's action runs; DAgger)");
ABSL_FLAG(std::string, expert_takeover, "",
          "with --policy=server and --record: FIRST:END, the policy drives each episode up to a uniformly random "
          "control step in [FIRST, END), then a fresh scripted expert takes over; only the expert's part is recorded "
          "(its own actions, a coherent chunk from a state the policy reached)");
ABSL_FLAG(std::string, gl, "osmesa", "headless GL: osmesa or egl (surfaceless)");
ABSL_FLAG(std::string, shift, "none",
          "visual shift: none, background, lighting, object_color, camera, noise, compound");
ABSL_FLAG(double, shift_strength, 0.5, "shift strength in [0, 1]");
ABSL_FLAG(uint64_t, shift_seed, 0, "seed of the shift parameters (mixed with each episode's seed)");
ABSL_FLAG(std::string, record, "", "directory to record episodes into (stwam-episodes-v1)");
ABSL_FLAG(std::string, video, "", "directory for one MP4 per episode (cameras side by side)");
ABSL_FLAG(int, video_scale, 0, "video upscaling factor (0: at least 240 pixels tall)");
ABSL_FLAG(std::string, summary_json, "", "write per-episode results and totals as JSON to this file");
ABSL_FLAG(int64_t, act_seed, -1, "noise seed base for Act (>= 0: seed = act_seed + step, reproducible chunks)");
ABSL_FLAG(std::string, dump_xml, "", "write the first task's MJCF to this file and exit");

namespace {

using namespace stwam;
namespace v1 = stwam::v1;
using Clock = std::chrono::steady_clock;

double Since(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

[[noreturn]] void Die(const std::string& msg) {
  std::fprintf(stderr, "stwam-sim: %s\n", msg.c_str());
  std::exit(2);
}

struct EpisodeResult {
  std::string task;
  uint64_t seed = 0;
  bool success = false;
  std::vector<std::string> milestone_names;  // The task's (Task::MilestoneNames).
  std::vector<bool> milestones;              // Whether each held at some step of the episode.
  int64_t takeover_step = -1;  // --expert_takeover: where the expert took over; -1: none (or not reached).
  int64_t steps = 0;
  int64_t queries = 0, chunks_executed = 0, frames_pushed = 0, late_prefetches = 0;
  int64_t prefetches = 0, lead_sum = 0;  // Prefetched queries and the sum of their leads (control steps).
  double wall_s = 0, physics_s = 0, render_s = 0, policy_s = 0;
  double wait_s = 0;  // Control-loop time blocked on a chunk: the robot stood still.
  double boundary_jerk_sum = 0, within_jerk_sum = 0;
  int64_t boundary_jerk_steps = 0, within_jerk_steps = 0;
};

// Over all episodes: the time the robot stood still and the mean jerk at chunk switches and within chunks.
struct ExecutionTotals {
  double wait_s = 0, boundary_jerk = 0, within_jerk = 0;
  int64_t jerk_steps = 0;
};

ExecutionTotals SumExecution(const std::vector<EpisodeResult>& results) {
  ExecutionTotals t;
  double boundary = 0, within = 0;
  int64_t boundary_n = 0, within_n = 0;
  for (const auto& r : results) {
    t.wait_s += r.wait_s;
    boundary += r.boundary_jerk_sum;
    within += r.within_jerk_sum;
    boundary_n += r.boundary_jerk_steps;
    within_n += r.within_jerk_steps;
  }
  t.boundary_jerk = boundary_n ? boundary / static_cast<double>(boundary_n) : 0.0;
  t.within_jerk = within_n ? within / static_cast<double>(within_n) : 0.0;
  t.jerk_steps = boundary_n + within_n;
  return t;
}

// Camera mapping: the server's cameras in its order -> the simulator's cameras.
struct CameraPlan {
  std::vector<sim::CameraLayout> layouts;  // Names as the server / dataset knows them.
  std::vector<std::string> sim_names;      // "front" / "wrist".
};

CameraPlan PlanCameras(const std::optional<v1::PolicyInfo>& info, int camera_size) {
  CameraPlan p;
  if (!info) {
    for (const char* n : {"front", "wrist"}) {
      p.layouts.push_back({n, camera_size, camera_size});
      p.sim_names.push_back(n);
    }
    return p;
  }
  if (info->cameras_size() < 1 || info->cameras_size() > 2) {
    Die("the server has " + std::to_string(info->cameras_size()) + " cameras; the simulator renders front and wrist");
  }
  for (int i = 0; i < info->cameras_size(); ++i) {
    const auto& c = info->cameras(i);
    std::string sim_name = c.name();
    if (sim_name != "front" && sim_name != "wrist") {
      sim_name = i == 0 ? "front" : "wrist";
      std::fprintf(stderr, "stwam-sim: server camera '%s' rendered from the simulator's '%s' camera\n",
                   c.name().c_str(), sim_name.c_str());
    }
    p.layouts.push_back({c.name(), c.width(), c.height()});
    p.sim_names.push_back(sim_name);
  }
  return p;
}

// Side-by-side frame of all cameras (heights padded), upscaled, BGR for OpenCV.
cv::Mat VideoFrame(const CameraPlan& plan, const std::vector<std::vector<uint8_t>>& images, int scale) {
  int w = 0, h = 0;
  for (const auto& l : plan.layouts) {
    w += l.width;
    h = std::max(h, l.height);
  }
  cv::Mat frame(h, w, CV_8UC3, cv::Scalar(0, 0, 0));
  int x = 0;
  for (size_t i = 0; i < images.size(); ++i) {
    const auto& l = plan.layouts[i];
    cv::Mat rgb(l.height, l.width, CV_8UC3, const_cast<uint8_t*>(images[i].data()));
    cv::Mat bgr;
    cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
    bgr.copyTo(frame(cv::Rect(x, 0, l.width, l.height)));
    x += l.width;
  }
  cv::Mat big;
  cv::resize(frame, big, cv::Size(w * scale, h * scale), 0, 0, cv::INTER_NEAREST);
  return big;
}

// The expert's eef delta as joint targets (for --action_mode=joint_position recordings).
std::vector<float> ToJointAction(const sim::SimEnv& env, const std::array<float, 7>& delta) {
  const sim::Pose cur = env.EefPose();
  sim::Pose goal;
  for (int i = 0; i < 3; ++i) goal.pos[i] = cur.pos[i] + delta[i];
  goal.rot = sim::MulRot(sim::AxisAngleToRot({delta[3], delta[4], delta[5]}), cur.rot);
  sim::IkOptions o;
  o.max_iterations = 20;
  const auto q = env.ik().Solve(goal, env.ArmQpos(), o).q;
  std::vector<float> a(q.begin(), q.end());
  a.push_back(delta[6]);
  return a;
}

// --expert_detour of one episode: from step `start` to `end` (exclusive) the arm moves by `step` (m)
// per control step instead of the expert's position delta. Drawn from its own stream seeded by the
// episode seed, so a recording is reproducible and adding a detour leaves --expert_noise's draws as
// they were.
struct ExpertDetour {
  static constexpr double kSpeed = 0.01;  // m per control step, half the experts' approach speed.
  int64_t start = 0, end = 0;
  std::array<double, 3> step{};

  static ExpertDetour Draw(uint64_t episode_seed, double length, int64_t first_start, int64_t end_start) {
    std::mt19937_64 rng(episode_seed ^ 0xd1b54a32d192ed03ULL);
    ExpertDetour d;
    d.start = std::uniform_int_distribution<int64_t>(first_start, end_start - 1)(rng);
    d.end = d.start + static_cast<int64_t>(std::ceil(length / kSpeed - 1e-9));  // length 0: no step.
    std::normal_distribution<double> g(0.0, 1.0);
    double n = 0;
    while (n < 1e-6) {  // A uniformly random direction.
      for (auto& v : d.step) v = g(rng);
      n = std::hypot(d.step[0], d.step[1], d.step[2]);
    }
    for (auto& v : d.step) v *= kSpeed / n;
    return d;
  }
  bool Active(int64_t t) const { return t >= start && t < end; }
};

// The run settings of the command line, checked: a bad value exits with status 2 (Die). The
// connection, camera, output and executor flags are checked later, in the order main sets them up.
struct RunOptions {
  std::string policy;  // server or expert.
  std::vector<std::string> tasks;
  sim::ActionMode action_mode = sim::ActionMode::kEefDelta;
  sim::ShiftOptions shift;
  sim::GlBackend gl = sim::GlBackend::kOsmesa;
  int episodes = 0, max_steps = 0;
  double expert_noise = 0, expert_detour = 0, expert_start_offset = 0;
  int64_t detour_first = 0, detour_end = 0;        // --expert_detour_start FIRST:END.
  std::string record_labels;                       // executed or expert.
  bool expert_labels = false;                      // --record_labels=expert.
  int64_t takeover_first = -1, takeover_end = -1;  // --expert_takeover FIRST:END; -1: none.
};

// --policy, --task (each a known task), --action_mode, --shift, --shift_strength, --shift_seed and --gl.
void ParseTaskOptions(RunOptions* o) {
  o->policy = absl::GetFlag(FLAGS_policy);
  if (o->policy != "server" && o->policy != "expert") Die("--policy must be server or expert");
  if (absl::GetFlag(FLAGS_task) == "all") {
    o->tasks = sim::TaskNames();
  } else {
    o->tasks = absl::StrSplit(absl::GetFlag(FLAGS_task), ',', absl::SkipEmpty());
  }
  if (o->tasks.empty()) Die("--task is empty");
  try {
    for (const auto& t : o->tasks) sim::MakeTask(t);
    o->action_mode = sim::ParseActionMode(absl::GetFlag(FLAGS_action_mode));
    o->shift.type = sim::ParseShift(absl::GetFlag(FLAGS_shift));
    o->gl = sim::ParseGlBackend(absl::GetFlag(FLAGS_gl));
  } catch (const std::exception& e) {
    Die(e.what());
  }
  o->shift.strength = absl::GetFlag(FLAGS_shift_strength);
  o->shift.seed = absl::GetFlag(FLAGS_shift_seed);
}

// A FIRST:END window of control steps, 0 <= FIRST < END <= 100000; anything else exits with status 2.
void ParseStepWindow(const std::string& flag, const std::string& value, int64_t* first, int64_t* end) {
  const std::vector<std::string> w = absl::StrSplit(value, ':');
  if (w.size() != 2 || !absl::SimpleAtoi(w[0], first) || !absl::SimpleAtoi(w[1], end) || *first < 0 || *end <= *first ||
      *end > 100000) {
    Die(flag + " must be FIRST:END with 0 <= FIRST < END <= 100000, got \"" + value + "\"");
  }
}

// --expert_noise, --expert_detour, --expert_detour_start, --expert_start_offset, --record_labels and --expert_takeover,
// against the policy and action mode they need.
void ParseExpertOptions(RunOptions* o) {
  const bool expert_eef = o->policy == "expert" && o->action_mode == sim::ActionMode::kEefDelta;
  o->expert_noise = absl::GetFlag(FLAGS_expert_noise);
  if (!(o->expert_noise >= 0 && o->expert_noise <= sim::kMaxDeltaPos)) {
    Die("--expert_noise must be in [0, " + std::to_string(sim::kMaxDeltaPos) + "] m");
  }
  if (o->expert_noise > 0 && !expert_eef) Die("--expert_noise needs --policy=expert and --action_mode=eef_delta");
  o->expert_detour = absl::GetFlag(FLAGS_expert_detour);
  if (!(o->expert_detour >= 0 && o->expert_detour <= 0.2)) Die("--expert_detour must be in [0, 0.2] m");
  if (o->expert_detour > 0 && !expert_eef) Die("--expert_detour needs --policy=expert and --action_mode=eef_delta");
  o->expert_start_offset = absl::GetFlag(FLAGS_expert_start_offset);
  if (!(o->expert_start_offset >= 0 && o->expert_start_offset <= 0.2))
    Die("--expert_start_offset must be in [0, 0.2] m");
  if (o->expert_start_offset > 0 && !expert_eef) {
    Die("--expert_start_offset needs --policy=expert and --action_mode=eef_delta");
  }
  o->record_labels = absl::GetFlag(FLAGS_record_labels);
  if (o->record_labels != "executed" && o->record_labels != "expert") {
    Die("--record_labels must be executed or expert, got \"" + o->record_labels + "\"");
  }
  o->expert_labels = o->record_labels == "expert";
  if (o->expert_labels &&
      (o->policy != "server" || absl::GetFlag(FLAGS_record).empty() || o->action_mode != sim::ActionMode::kEefDelta)) {
    Die("--record_labels=expert needs --policy=server, --record and --action_mode=eef_delta");
  }
  ParseStepWindow("--expert_detour_start", absl::GetFlag(FLAGS_expert_detour_start), &o->detour_first, &o->detour_end);
  if (const std::string w = absl::GetFlag(FLAGS_expert_takeover); !w.empty()) {
    if (o->policy != "server" || absl::GetFlag(FLAGS_record).empty() || o->action_mode != sim::ActionMode::kEefDelta ||
        o->expert_labels) {
      Die("--expert_takeover needs --policy=server, --record and --action_mode=eef_delta, and not "
          "--record_labels=expert");
    }
    ParseStepWindow("--expert_takeover", w, &o->takeover_first, &o->takeover_end);
  }
}

RunOptions ParseRunOptions() {
  RunOptions o;
  ParseTaskOptions(&o);
  o.episodes = absl::GetFlag(FLAGS_episodes);
  o.max_steps = absl::GetFlag(FLAGS_max_steps);
  if (o.episodes < 1 || o.max_steps < 1) Die("--episodes and --max_steps must be >= 1");
  ParseExpertOptions(&o);
  return o;
}

// With --policy=server: the connected client, the server's PolicyInfo and the image encoding. Empty
// with --policy=expert.
struct ServerConnection {
  std::unique_ptr<client::PolicyClient> pc;
  std::optional<v1::PolicyInfo> info;
  client::EncodeOptions enc;
};

ServerConnection ConnectToServer(const RunOptions& run) {
  ServerConnection c;
  if (run.policy != "server") return c;
  auto options = client::ClientOptionsFromFlags({"stwam-sim", std::chrono::milliseconds(60000)});
  if (!options.ok()) Die(std::string(options.status().message()));
  const client::ClientOptions& o = *options;
  auto connected = client::PolicyClient::Connect(o);
  if (!connected.ok()) Die(connected.status().ToString());
  c.pc = std::move(*connected);
  c.info = c.pc->info();
  const v1::PolicyInfo& info = *c.info;
  if (info.state_dim() != sim::kStateDim || info.action_dim() != sim::kActionDim) {
    Die("the server's model has state_dim " + std::to_string(info.state_dim()) + " and action_dim " +
        std::to_string(info.action_dim()) + "; the simulator provides 8 and consumes 7");
  }
  auto e = client::ParseEncoding(absl::GetFlag(FLAGS_encoding));
  if (!e.ok()) Die(std::string(e.status().message()));
  c.enc.encoding = *e;
  c.enc.jpeg_quality = absl::GetFlag(FLAGS_jpeg_quality);
  std::printf("server %s: model %s %s, cameras %d, horizon %d, replan %d, %.0f Hz\n", o.target.c_str(),
              info.model_name().c_str(), info.model_version().c_str(), info.cameras_size(), info.action_horizon(),
              info.replan_steps(), info.control_hz());
  return c;
}

// The cameras and what is made of them: the offscreen buffer size, rendering, the episode recorder
// (--record) and the video directory (--video, created here).
struct Outputs {
  CameraPlan cams;
  int offw = 64, offh = 64, max_h = 0;
  bool video = false, render = false;
  int video_scale = 0;
  std::unique_ptr<sim::EpisodeWriter> writer;
};

Outputs OpenOutputs(const RunOptions& run, const std::optional<v1::PolicyInfo>& info) {
  Outputs out;
  out.cams = PlanCameras(info, absl::GetFlag(FLAGS_camera_size));
  for (const auto& l : out.cams.layouts) {
    out.offw = std::max(out.offw, l.width);
    out.offh = std::max(out.offh, l.height);
    out.max_h = std::max(out.max_h, l.height);
  }
  const bool record = !absl::GetFlag(FLAGS_record).empty();
  out.video = !absl::GetFlag(FLAGS_video).empty();
  out.render = run.policy == "server" || record || out.video;
  out.video_scale = absl::GetFlag(FLAGS_video_scale);
  if (out.video_scale <= 0) out.video_scale = std::max(1, (240 + out.max_h - 1) / out.max_h);
  if (record) {
    try {
      out.writer = std::make_unique<sim::EpisodeWriter>(absl::GetFlag(FLAGS_record), out.cams.layouts,
                                                        sim::ActionModeName(run.action_mode), sim::kStateDim,
                                                        sim::kActionDim, sim::kControlHz);
    } catch (const std::exception& e) {
      Die(e.what());
    }
  }
  if (out.video) std::filesystem::create_directories(absl::GetFlag(FLAGS_video));
  return out;
}

// How the policy's chunks are fetched and executed, and the seeds of the episodes and of Act.
struct ExecutionOptions {
  client::ExecutorOptions xo;
  int latency_ms = 0;
  std::string transport;  // unary or stream.
  uint64_t seed0 = 0;
  int64_t act_seed = -1;
};

ExecutionOptions ParseExecutionOptions() {
  ExecutionOptions x;
  const absl::StatusOr<client::ExecutorOptions> executor_options = client::ExecutorOptionsFromFlags(sim::kControlHz);
  if (!executor_options.ok()) Die(std::string(executor_options.status().message()));
  x.xo = *executor_options;
  x.latency_ms = absl::GetFlag(FLAGS_latency_ms);
  if (x.latency_ms < 0) Die("--latency_ms must be >= 0");
  x.transport = absl::GetFlag(FLAGS_transport);
  if (x.transport != "unary" && x.transport != "stream") Die("--transport must be unary or stream");
  x.seed0 = absl::GetFlag(FLAGS_seed);
  x.act_seed = absl::GetFlag(FLAGS_act_seed);
  return x;
}

// Everything set up before the first episode. The members are destroyed in reverse order: the
// recorder before the client.
struct Setup {
  RunOptions run;
  ServerConnection server;
  Outputs out;
  ExecutionOptions exec;
};

// One task's simulator, renderer and visual shift, shared by its episodes.
struct TaskScene {
  std::string name;
  std::unique_ptr<sim::SimEnv> env;
  std::unique_ptr<sim::Renderer> renderer;
  std::vector<int> cam_ids;  // The simulator's camera of each entry of CameraPlan::layouts.
  std::unique_ptr<sim::VisualShifter> shifter;
};

TaskScene MakeTaskScene(const Setup& s, const std::string& task_name) {
  TaskScene scene;
  scene.name = task_name;
  try {
    scene.env = std::make_unique<sim::SimEnv>(sim::EnvOptions{task_name, s.run.action_mode, s.out.offw, s.out.offh});
    if (s.out.render) scene.renderer = std::make_unique<sim::Renderer>(scene.env->model(), s.run.gl);
    for (const auto& n : s.out.cams.sim_names) {
      scene.cam_ids.push_back(mj_name2id(scene.env->model(), mjOBJ_CAMERA, n.c_str()));
    }
  } catch (const std::exception& e) {
    Die(e.what());
  }
  scene.shifter = std::make_unique<sim::VisualShifter>(scene.env->model(),
                                                       scene.env->task().ObjectGeoms(scene.env->model()), s.run.shift);
  return scene;
}

// What moves the arm in one episode: the scripted expert (with its noise and detour), or the server's
// chunks through a ChunkExecutor; and, with --record_labels=expert, the expert that labels the states
// the policy reaches (not executed). The members are destroyed in reverse order: the executor first.
struct EpisodeDriver {
  std::unique_ptr<sim::Expert> expert;
  std::unique_ptr<sim::Expert> labeler;
  std::mt19937_64 noise_rng;  // Per episode: recordings are reproducible.
  std::normal_distribution<double> noise;
  ExpertDetour detour;
  int64_t takeover_step = -1;  // --expert_takeover: the step at which the expert replaces the policy; -1: none.
  bool recording = false;      // Whether the steps go to --record (with a takeover: from the takeover on).
  std::unique_ptr<client::SessionStream> stream;
  std::unique_ptr<client::ChunkSource> source, delayed;
  std::unique_ptr<client::ChunkExecutor> executor;
};

// The server side of an episode: the session (created by the first episode, reset by the next ones
// to the scene's instruction), the transport's chunk source, the --latency_ms delay and the executor.
void ConnectPolicy(const Setup& s, const TaskScene& scene, std::unique_ptr<client::Session>* session,
                   EpisodeDriver* d) {
  if (!*session) {
    auto created = s.server.pc->CreateSession(scene.env->instruction());
    if (!created.ok()) Die(created.status().ToString());
    *session = std::move(*created);
  } else if (absl::Status st = (*session)->Reset(scene.env->instruction()); !st.ok()) {
    Die(st.ToString());
  }
  if (s.exec.transport == "stream") {
    auto opened = (*session)->OpenStream();
    if (!opened.ok()) Die(opened.status().ToString());
    d->stream = std::move(*opened);
    d->source = client::MakeStreamSource(d->stream.get());
  } else {
    d->source = client::MakeUnarySource(session->get());
  }
  if (s.exec.latency_ms > 0) d->delayed = client::MakeDelayedSource(d->source.get(), s.exec.latency_ms);
  const v1::PolicyInfo& info = *s.server.info;
  try {
    d->executor =
        std::make_unique<client::ChunkExecutor>(d->delayed ? d->delayed.get() : d->source.get(), info.action_dim(),
                                                info.action_horizon(), info.replan_steps(), s.exec.xo);
  } catch (const std::exception& e) {
    Die(e.what());
  }
}

// Opens the episode's MP4 into `*vw`; a failure to open is reported and the episode runs without video.
void OpenVideo(const Setup& s, const std::string& task_name, int global_episode, uint64_t seed, cv::VideoWriter* vw) {
  char name[96];
  std::snprintf(name, sizeof(name), "/%s_ep%04d_seed%llu.mp4", task_name.c_str(), global_episode,
                static_cast<unsigned long long>(seed));
  int w = 0;
  for (const auto& l : s.out.cams.layouts) w += l.width;
  const std::string path = absl::GetFlag(FLAGS_video) + name;
  vw->open(path, cv::VideoWriter::fourcc('m', 'p', '4', 'v'), sim::kControlHz,
           cv::Size(w * s.out.video_scale, s.out.max_h * s.out.video_scale));
  if (!vw->isOpened()) std::fprintf(stderr, "stwam-sim: cannot open video %s (OpenCV without FFmpeg?)\n", path.c_str());
}

// The action for step `t`: the expert's, or the server's from the executor (dies on a failed step).
std::vector<float> ChooseAction(const Setup& s, const TaskScene& scene, EpisodeDriver* d, int global_episode, int64_t t,
                                const std::vector<std::vector<uint8_t>>& images, const std::vector<float>& state) {
  if (d->expert) {
    const auto a = d->expert->Act(*scene.env);
    return s.run.action_mode == sim::ActionMode::kEefDelta ? std::vector<float>(a.begin(), a.end())
                                                           : ToJointAction(*scene.env, a);
  }
  const auto& layouts = s.out.cams.layouts;
  std::vector<client::RgbView> views;
  for (size_t i = 0; i < images.size(); ++i) views.push_back({images[i].data(), layouts[i].width, layouts[i].height});
  std::optional<uint64_t> ns;
  if (s.exec.act_seed >= 0) ns = static_cast<uint64_t>(s.exec.act_seed) + static_cast<uint64_t>(t);
  auto obs = client::BuildObservation(*s.server.info, t, views, state, s.server.enc, ns);
  if (!obs.ok()) Die(obs.status().ToString());
  auto a = d->executor->Step(*obs);
  if (!a.ok()) {
    Die("episode " + std::to_string(global_episode) + " step " + std::to_string(t) + ": " + a.status().ToString());
  }
  return std::move(*a);
}

// Runs `action` in the simulator; an expert's position delta is replaced by the detour's step while
// the detour is active and gets the expert noise added (the recorded label stays the expert's action).
void ExecuteAction(const Setup& s, TaskScene& scene, EpisodeDriver* d, int64_t t, const std::vector<float>& action) {
  const bool detouring = d->expert && d->detour.Active(t);
  if (d->expert && (s.run.expert_noise > 0 || detouring)) {
    std::vector<float> executed = action;
    if (detouring) {
      for (int i = 0; i < 3; ++i) executed[i] = static_cast<float>(d->detour.step[i]);
    }
    if (s.run.expert_noise > 0) {
      for (int i = 0; i < 3; ++i) executed[i] += static_cast<float>(d->noise(d->noise_rng));
    }
    scene.env->Step(executed);
  } else {
    scene.env->Step(action);
  }
}

// One control step: render the cameras into `images`, choose the action, record the step and the
// video frame, execute the action. Returns whether the task now succeeds.
bool RunStep(const Setup& s, TaskScene& scene, EpisodeDriver* d, int global_episode, int64_t t,
             std::vector<std::vector<uint8_t>>* images, cv::VideoWriter* vw, EpisodeResult* r) {
  const auto& layouts = s.out.cams.layouts;
  const auto st = scene.env->State();
  std::vector<float> state(st.begin(), st.end());
  if (scene.renderer) {
    for (size_t i = 0; i < images->size(); ++i) {
      scene.renderer->Render(scene.env->model(), scene.env->mutable_data(), scene.cam_ids[i], layouts[i].width,
                             layouts[i].height, &(*images)[i]);
      scene.shifter->ApplyImageNoise(t, static_cast<int>(i), &(*images)[i]);
    }
  }
  const auto t_policy = Clock::now();
  const std::vector<float> action = ChooseAction(s, scene, d, global_episode, t, *images, state);
  r->policy_s += Since(t_policy);
  if (d->recording) {
    std::vector<const std::vector<uint8_t>*> ptrs;
    for (const auto& im : *images) ptrs.push_back(&im);
    if (d->labeler) {
      const auto label = d->labeler->Act(*scene.env);
      s.out.writer->AddStep(state, std::vector<float>(label.begin(), label.end()), ptrs);
    } else {
      s.out.writer->AddStep(state, action, ptrs);
    }
  }
  if (vw->isOpened()) vw->write(VideoFrame(s.out.cams, *images, s.out.video_scale));
  ExecuteAction(s, scene, d, t, action);
  return scene.env->Success();
}

// Copies the executor's counters into `r`, after waiting for a prefetch still in flight.
void CollectExecutorStats(client::ChunkExecutor* executor, EpisodeResult* r) {
  executor->Reset();
  const auto& st = executor->stats();
  r->queries = st.queries;
  r->chunks_executed = st.chunks_executed;
  r->frames_pushed = st.frames_pushed;
  r->late_prefetches = st.late_prefetches;
  r->prefetches = st.prefetches;
  r->lead_sum = st.lead_sum;
  r->wait_s = st.wait_s;
  r->boundary_jerk_sum = st.boundary_jerk_sum;
  r->within_jerk_sum = st.within_jerk_sum;
  r->boundary_jerk_steps = st.boundary_jerk_steps;
  r->within_jerk_steps = st.within_jerk_steps;
}

// Starts recording the episode (with --record) at control step `first_step`.
void BeginRecording(const Setup& s, const TaskScene& scene, uint64_t seed, int64_t first_step, EpisodeDriver* d) {
  if (!s.out.writer) return;
  s.out.writer->BeginEpisode(
      {scene.name, scene.env->instruction(), seed, sim::ShiftName(s.run.shift.type), s.run.record_labels, first_step});
  d->recording = true;
}

// --expert_start_offset of one episode: before step 0 the arm moves, at most 1 cm per control step and
// unrecorded, to a uniformly random point of the horizontal disc of `radius` around its start (its own random
// stream, seeded by the episode seed), holding the gripper command the expert starts with; it stops within
// 2 mm of the point, or after 50 steps. The episode starts from there.
void MoveToRandomStart(TaskScene& scene, uint64_t episode_seed, double radius) {
  if (radius <= 0) return;
  std::mt19937_64 rng(episode_seed ^ 0x5851f42d4c957f2dULL);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  const double r = radius * std::sqrt(u(rng)), angle = 2.0 * M_PI * u(rng);
  const auto start = scene.env->State();
  const double goal[2] = {start[0] + r * std::cos(angle), start[1] + r * std::sin(angle)};
  const auto first = scene.env->task().MakeExpert()->Act(*scene.env);
  std::vector<float> action(first.size(), 0.0f);
  action.back() = first.back();
  for (int i = 0; i < 50; ++i) {
    const auto now = scene.env->State();
    const double dx = goal[0] - now[0], dy = goal[1] - now[1], left = std::hypot(dx, dy);
    if (left < 0.002) break;
    const double scale = std::min(1.0, ExpertDetour::kSpeed / left);
    action[0] = static_cast<float>(dx * scale);
    action[1] = static_cast<float>(dy * scale);
    scene.env->Step(action);
  }
}

// Episode `ep` of the scene's task (seed --seed + ep; `global_episode` counts over all tasks), recorded
// and filmed as the flags say; prints its result line.
EpisodeResult RunEpisode(const Setup& s, TaskScene& scene, int ep, int global_episode,
                         std::unique_ptr<client::Session>* session) {
  EpisodeResult r;
  r.task = scene.name;
  r.seed = s.exec.seed0 + static_cast<uint64_t>(ep);
  const auto t_ep = Clock::now();
  const double physics0 = scene.env->physics_seconds(), render0 = scene.renderer ? scene.renderer->seconds() : 0;
  scene.env->Reset(r.seed);
  scene.shifter->Apply(r.seed, scene.env->mutable_model(), scene.env->mutable_data());
  r.milestone_names = scene.env->task().MilestoneNames();
  r.milestones.assign(r.milestone_names.size(), false);
  EpisodeDriver d;
  d.labeler = s.run.expert_labels ? scene.env->task().MakeExpert() : nullptr;
  d.noise_rng.seed(r.seed ^ 0x9e3779b97f4a7c15ULL);
  d.noise = std::normal_distribution<double>(0.0, s.run.expert_noise > 0 ? s.run.expert_noise : 1.0);
  d.detour = ExpertDetour::Draw(r.seed, s.run.expert_detour, s.run.detour_first, s.run.detour_end);
  MoveToRandomStart(scene, r.seed, s.run.expert_start_offset);
  if (s.run.policy == "expert") {
    d.expert = scene.env->task().MakeExpert();
  } else {
    ConnectPolicy(s, scene, session, &d);
  }
  if (s.run.takeover_first >= 0) {
    std::mt19937_64 rng(r.seed ^ 0x2545f4914f6cdd1dULL);  // Its own stream: the other draws stay as they were.
    d.takeover_step = std::uniform_int_distribution<int64_t>(s.run.takeover_first, s.run.takeover_end - 1)(rng);
  } else {
    BeginRecording(s, scene, r.seed, 0, &d);
  }
  cv::VideoWriter vw;
  if (s.out.video) OpenVideo(s, scene.name, global_episode, r.seed, &vw);

  std::vector<std::vector<uint8_t>> images(s.out.cams.layouts.size());
  for (int64_t t = 0; t < s.run.max_steps; ++t) {
    if (t == d.takeover_step) {
      d.expert = scene.env->task().MakeExpert();
      r.takeover_step = t;
      BeginRecording(s, scene, r.seed, t, &d);
    }
    const bool success = RunStep(s, scene, &d, global_episode, t, &images, &vw, &r);
    r.steps = t + 1;
    const std::vector<bool> now = scene.env->Milestones();
    for (size_t i = 0; i < now.size(); ++i) r.milestones[i] = r.milestones[i] || now[i];
    if (success) {
      r.success = true;
      break;
    }
  }
  if (d.executor) CollectExecutorStats(d.executor.get(), &r);
  if (d.stream) {
    if (absl::Status st = d.stream->Finish(); !st.ok()) Die(st.ToString());
  }
  if (d.recording) s.out.writer->EndEpisode(r.success);
  r.wall_s = Since(t_ep);
  r.physics_s = scene.env->physics_seconds() - physics0;
  r.render_s = scene.renderer ? scene.renderer->seconds() - render0 : 0;
  char takeover[48] = "";
  if (s.run.takeover_first >= 0) {
    std::snprintf(takeover, sizeof(takeover), " takeover=%lld", static_cast<long long>(r.takeover_step));
  }
  std::string reached;
  for (size_t i = 0; i < r.milestones.size(); ++i) {
    if (r.milestones[i]) reached += (reached.empty() ? "" : ",") + r.milestone_names[i];
  }
  std::printf(
      "[%s %d/%d] seed=%llu success=%d reached=%s%s steps=%lld queries=%lld chunks=%lld frames_pushed=%lld "
      "wall=%.2fs (physics %.2fs, render %.2fs, policy %.2fs)\n",
      scene.name.c_str(), ep + 1, s.run.episodes, static_cast<unsigned long long>(r.seed), r.success ? 1 : 0,
      reached.empty() ? "-" : reached.c_str(), takeover, static_cast<long long>(r.steps),
      static_cast<long long>(r.queries), static_cast<long long>(r.chunks_executed),
      static_cast<long long>(r.frames_pushed), r.wall_s, r.physics_s, r.render_s, r.policy_s);
  std::fflush(stdout);
  return r;
}

// Episodes and successes per task and over all, and per task the episodes that reached each milestone.
struct SuccessTally {
  std::map<std::string, std::pair<int, int>> per_task;                         // Task -> (episodes, successes).
  std::map<std::string, std::vector<std::pair<std::string, int>>> milestones;  // Task -> (name, episodes).
  int total = 0, ok = 0;
};

SuccessTally CountSuccesses(const std::vector<EpisodeResult>& results) {
  SuccessTally t;
  for (const auto& r : results) {
    t.per_task[r.task].first++;
    t.per_task[r.task].second += r.success;
    auto& counts = t.milestones[r.task];
    if (counts.empty()) {
      for (const auto& name : r.milestone_names) counts.emplace_back(name, 0);
    }
    for (size_t i = 0; i < r.milestones.size(); ++i) counts[i].second += r.milestones[i];
    t.total++;
    t.ok += r.success;
  }
  return t;
}

// The success-rate table, the run's shift and policy, and (with a server) the execution totals.
void PrintSummary(const RunOptions& run, const SuccessTally& tally, const ExecutionTotals& exec) {
  std::printf("\n%-14s %9s %9s %8s\n", "task", "episodes", "success", "rate");
  for (const auto& t : run.tasks) {
    const auto& [n, s] = tally.per_task.at(t);  // Every task ran at least one episode.
    std::printf("%-14s %9d %9d %7.1f%%\n", t.c_str(), n, s, n ? 100.0 * s / n : 0.0);
  }
  std::printf("%-14s %9d %9d %7.1f%%\n", "all", tally.total, tally.ok,
              tally.total ? 100.0 * tally.ok / tally.total : 0.0);
  for (const auto& t : run.tasks) {
    std::printf("%-14s reached:", t.c_str());
    for (const auto& [name, n] : tally.milestones.at(t))
      std::printf(" %s %d/%d", name.c_str(), n, tally.per_task.at(t).first);
    std::printf("\n");
  }
  std::printf("shift=%s strength=%.2f policy=%s\n", sim::ShiftName(run.shift.type).c_str(), run.shift.strength,
              run.policy.c_str());
  if (exec.jerk_steps > 0) {
    std::printf("stood still %.2f s; jerk |a[t]-2a[t-1]+a[t-2]| at chunk switches %.5f, within chunks %.5f (%.2fx)\n",
                exec.wait_s, exec.boundary_jerk, exec.within_jerk,
                exec.within_jerk > 0 ? exec.boundary_jerk / exec.within_jerk : 0.0);
  }
}

// sum / n, 0 for n = 0 (a mean over no steps or no prefetches).
double MeanOrZero(double sum, int64_t n) { return n > 0 ? sum / static_cast<double>(n) : 0.0; }

// {"lifted": true, ...}: whether the episode reached each of its task's milestones.
nlohmann::ordered_json MilestoneJson(const std::vector<std::string>& names, const std::vector<bool>& reached) {
  nlohmann::ordered_json j = nlohmann::ordered_json::object();
  for (size_t i = 0; i < names.size(); ++i) j[names[i]] = static_cast<bool>(reached[i]);
  return j;
}

nlohmann::ordered_json EpisodeJson(const EpisodeResult& r) {
  return {{"task", r.task},
          {"seed", r.seed},
          {"success", r.success},
          {"milestones", MilestoneJson(r.milestone_names, r.milestones)},
          {"takeover_step", r.takeover_step},
          {"steps", r.steps},
          {"queries", r.queries},
          {"chunks_executed", r.chunks_executed},
          {"frames_pushed", r.frames_pushed},
          {"late_prefetches", r.late_prefetches},
          {"mean_lead_steps", MeanOrZero(static_cast<double>(r.lead_sum), r.prefetches)},
          {"wait_s", r.wait_s},
          {"boundary_jerk", MeanOrZero(r.boundary_jerk_sum, r.boundary_jerk_steps)},
          {"within_jerk", MeanOrZero(r.within_jerk_sum, r.within_jerk_steps)},
          {"wall_s", r.wall_s},
          {"physics_s", r.physics_s},
          {"render_s", r.render_s},
          {"policy_s", r.policy_s}};
}

// --summary_json: the run's settings, every episode, the per-task counts and the totals.
void WriteSummaryJson(const Setup& s, const std::vector<EpisodeResult>& results, const SuccessTally& tally,
                      const ExecutionTotals& exec, int sessions_reopened) {
  nlohmann::ordered_json j;
  j["policy"] = s.run.policy;
  j["shift"] = sim::ShiftName(s.run.shift.type);
  j["shift_strength"] = s.run.shift.strength;
  j["shift_seed"] = s.run.shift.seed;
  j["action_mode"] = sim::ActionModeName(s.run.action_mode);
  if (const auto& info = s.server.info) {
    j["server"] = {{"model_name", info->model_name()},
                   {"action_horizon", info->action_horizon()},
                   {"replan_steps", s.exec.xo.replan_steps > 0 ? s.exec.xo.replan_steps : info->replan_steps()}};
  }
  nlohmann::ordered_json eps = nlohmann::ordered_json::array();
  int64_t steps = 0, queries = 0, frames = 0, chunks = 0, late = 0, prefetches = 0, lead_sum = 0;
  for (const auto& r : results) {
    eps.push_back(EpisodeJson(r));
    late += r.late_prefetches;
    prefetches += r.prefetches;
    lead_sum += r.lead_sum;
    steps += r.steps;
    queries += r.queries;
    frames += r.frames_pushed;
    chunks += r.chunks_executed;
  }
  j["episodes"] = eps;
  nlohmann::ordered_json tj = nlohmann::ordered_json::object();
  for (const auto& [t, ns] : tally.per_task) {
    nlohmann::ordered_json reached = nlohmann::ordered_json::object();
    for (const auto& [name, n] : tally.milestones.at(t)) reached[name] = n;
    tj[t] = {{"episodes", ns.first}, {"successes", ns.second}, {"milestones", reached}};
  }
  j["tasks"] = tj;
  j["totals"] = {{"episodes", tally.total},
                 {"successes", tally.ok},
                 {"steps", steps},
                 {"queries", queries},
                 {"frames_pushed", frames},
                 {"chunks_executed", chunks},
                 {"sessions_reopened", sessions_reopened},
                 {"late_prefetches", late},
                 {"mean_lead_steps", MeanOrZero(static_cast<double>(lead_sum), prefetches)},
                 {"wait_s", exec.wait_s},
                 {"boundary_jerk", exec.boundary_jerk},
                 {"within_jerk", exec.within_jerk}};
  std::ofstream out(absl::GetFlag(FLAGS_summary_json));
  out << j.dump(2) << "\n";
  if (!out) Die("cannot write " + absl::GetFlag(FLAGS_summary_json));
}

}  // namespace

int main(int argc, char** argv) {
  stwam::ParseFlags(argc, argv, "MuJoCo simulator client of stwam-server (see client/sim/README.md)");
  Setup s;
  s.run = ParseRunOptions();
  if (!absl::GetFlag(FLAGS_dump_xml).empty()) {
    auto task = sim::MakeTask(s.run.tasks[0]);
    std::ofstream(absl::GetFlag(FLAGS_dump_xml)) << sim::BuildSceneXml(task->ObjectsXml(), task->AssetsXml(), 320, 320);
    return 0;
  }
  s.server = ConnectToServer(s.run);
  s.out = OpenOutputs(s.run, s.server.info);
  s.exec = ParseExecutionOptions();

  std::unique_ptr<client::Session> session;  // Created by the first episode against the server.
  std::vector<EpisodeResult> results;
  int global_episode = 0;
  for (const std::string& task_name : s.run.tasks) {
    TaskScene scene = MakeTaskScene(s, task_name);
    for (int ep = 0; ep < s.run.episodes; ++ep, ++global_episode) {
      results.push_back(RunEpisode(s, scene, ep, global_episode, &session));
    }
  }
  // Sessions the server lost (NOT_FOUND) and the client re-created: behind a proxy, calls that
  // reached a replica other than the session's.
  const int sessions_reopened = session ? session->reopened() : 0;
  if (session) (void)session->Close();

  const SuccessTally tally = CountSuccesses(results);
  const ExecutionTotals exec = SumExecution(results);
  PrintSummary(s.run, tally, exec);
  if (!absl::GetFlag(FLAGS_summary_json).empty()) WriteSummaryJson(s, results, tally, exec, sessions_reopened);
  return 0;
}
