// The simulation daemon's state: scene control conventions, options, environments and the
// Daemon class. Scheduling and physics are in resteer_sim.cc, the LCM protocol in protocol.cc.
#pragma once
#include <csignal>
#include <ctime>
#include <fcntl.h>
#include <sys/select.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <cstring>
#include <deque>
#include <lcm/lcm-cpp.hpp>
#include <mutex>
#include <stdexcept>
#include <thread>

#include "channels.h"
#include "droid_kitchen.h"
#include "joint_velocity.h"
#include "libero_goal.h"
#include "osc.h"
#include "pool.h"
#include "render.h"
#include "resteer/action_chunk_t.hpp"
#include "resteer/event_t.hpp"
#include "resteer/image_t.hpp"
#include "resteer/instruction2_t.hpp"
#include "resteer/instruction_t.hpp"
#include "resteer/observation_t.hpp"
#include "resteer/sim_command_t.hpp"
#include "resteer/sim_info_t.hpp"

inline constexpr const char* kVersion = "resteer-sim 0.1.0";
constexpr double kMaxControlHz = 20.0;  // of all scenes (--camera-hz bound)
constexpr int kMaxWarmupSteps = 1000;

// A scene's control conventions.
struct Control {
  double hz;          // control steps per simulated second
  int substeps;       // physics steps per control step
  double timestep_s;  // physics step = 1 / (hz * substeps)
  int8_t space;       // action_chunk_t.EEF_DELTA or JOINT_VELOCITY
  int dim;            // values per action
};
// LIBERO: 20 Hz over 500 Hz physics, OSC_POSE 7-D (osc.h)
constexpr Control kLiberoControl{20.0, 25, 0.002, resteer::action_chunk_t::EEF_DELTA, 7};
// DROID: 15 Hz over 450 Hz physics, 7 joint velocities + gripper position (joint_velocity.h)
constexpr Control kDroidControl{15.0, 30, 1.0 / 450.0, resteer::action_chunk_t::JOINT_VELOCITY, 8};

using resteer::event_t;
using resteer::sim_command_t;
using resteer::sim_info_t;

struct Options {
  std::string lcm_url, scene = "libero_goal", scene_dir, sim_id, cameras;
  int envs = 1, threads = 1, camera_size = 128, jpeg_quality = 90;
  double realtime_hz = 0, camera_hz = 0, info_hz = 1, republish_s = 1.0;
  bool verbose = false;
  long bench_raw_steps = 0;
  std::string bench_replay;  // LCM log of observations (with physics states) to replay
  int bench_repeats = 5;
};

inline int64_t now_us() {
  return std::chrono::duration_cast<std::chrono::microseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

// CPU time of the calling thread (the physics cost of a step, whatever else shares the cores)
inline int64_t thread_cpu_ns() {
  timespec ts;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return int64_t(ts.tv_sec) * 1000000000 + ts.tv_nsec;
}

using Action = std::array<double, 8>;  // EEF_DELTA uses the first 7 values

struct Pending {
  std::string text;
  int task;
  int at_step;
  bool keep_queue;  // instruction2_t FINISH_CHUNK: the queued actions are executed after the switch
};

struct Env {
  int id = 0;
  mjData* d = nullptr;
  osc::Scratch scratch;
  int8_t status = sim_info_t::ENV_IDLE;
  int64_t episode = -1, seed = -1, request_id = -1;
  int step = 0, step_limit = 0, warmup_left = 0, instruction_step = 0, task = -1, stop_task = -1;
  std::string instruction;
  std::deque<Action> queue;
  std::vector<Pending> pending;
  std::vector<int> first_success;
  std::vector<uint8_t> success_now;
  double gripper_cmd = -1;
  Action last_action{};
  bool stalled = false, was_stalled = false;
  std::string step_error;  // set by a failed physics step
  int bad_qacc = 0;
  int64_t control_steps = 0, physics_cpu_ns = 0;  // stepping cost of this env (stats line at exit)
  int64_t waiting_since_us = 0;
  bool render_due = false;  // an observation was published from the pool; render its frames
  bool scheduled = false;   // in the lock-step line (guarded by its env mutex)
};
class Daemon {
 public:
  Daemon(const Options& o, lcm::LCM& lcm) : o_(o), lcm_(lcm) {}

  bool init();

  int run();

  // Lock-step: every worker thread takes any env that has work (warm-up or queued actions),
  // steps it, publishes its observation and puts it back at the end of the line while it has
  // work, so no thread waits for a slow env or for the bus. The main thread only handles LCM
  // (and renders). Each env is stepped by one thread at a time under its mutex, so its
  // trajectory does not depend on scheduling.
  int run_lockstep();

  static bool has_work(const Env& e) {
    return e.status == sim_info_t::ENV_WARMUP || (e.status == sim_info_t::ENV_RUNNING && !e.queue.empty());
  }
  // Puts an env in line if it has work and is not in line already. Caller holds env_mu_[e.id].
  void kick(Env& e);
  void work();
  void render_pending();

  int run_realtime();

  // Threads started inside f block SIGTERM/SIGINT (the mask is inherited)
  template <class F>
  static void without_signals(F f) {
    sigset_t ss, old;
    sigemptyset(&ss);
    sigaddset(&ss, SIGTERM);
    sigaddset(&ss, SIGINT);
    pthread_sigmask(SIG_BLOCK, &ss, &old);
    f();
    pthread_sigmask(SIG_SETMASK, &old, nullptr);
  }
  // One stderr line at exit: how much CPU the physics (substeps incl. the controller) took
  void print_stats();

  // Baseline for bench/sim_throughput: bare mj_step on the same model and layout,
  // the arm kept at home by a joint PD on top of the previous step's bias forces
  // (a few flops; no operational-space controller, no LCM, no observations).
  int bench_raw(long steps);

  // bench/physics_replay: the physics of logged rollouts on their own states (sim/bench_replay.cc)
  int bench_replay(const std::string& log_path, int repeats);

  ~Daemon() {
    for (auto& e : envs_)
      if (e.d) mj_deleteData(e.d);
    if (m_) mj_deleteModel(m_);
  }

 private:
  static std::vector<std::string> split(const std::string& s) {
    std::vector<std::string> out;
    size_t a = 0;
    while (a < s.size()) {
      size_t b = s.find(',', a);
      if (b == std::string::npos) b = s.size();
      if (b > a) out.push_back(s.substr(a, b - a));
      a = b + 1;
    }
    return out;
  }
  bool joint_space() const { return ctl_.space == resteer::action_chunk_t::JOINT_VELOCITY; }
  std::string space_name() const { return joint_space() ? "JOINT_VELOCITY (1)" : "EEF_DELTA (0)"; }
  bool fail(const std::string& msg) {
    std::fprintf(stderr, "error: %s\n", msg.c_str());
    return false;
  }
  void wait_bus(int64_t timeout_us);

  // ---------------------------------------------------------------- physics (worker threads)
  void step_env(Env& e);
  // The physics of one control step: the scene's controller sets ctrl between the position/velocity
  // stage and the rest of each substep; ctrl_out (substeps x nu), when given, records those controls.
  void control_step(Env& e, const Action& a, double* ctrl_out = nullptr);
  // Restores a full physics state exactly (set-state, replay): MuJoCo 2.2 has no mj_setState
  void restore(mjData* d, const resteer::physics_state_t& s);

  // ---------------------------------------------------------------- protocol (main thread)
  void after_step(Env& e);

  // Lock-step: an env that has waited --republish-s for a chunk gets its observation again,
  // so a policy that was restarted (or a lost datagram) does not stall it forever.
  void republish_waiting();

  void start_running(Env& e, int8_t type, const std::string& msg);

  void apply_pending(Env& e);

  // keep_queue (instruction2_t FINISH_CHUNK): the env goes on executing its queued actions
  void switch_instruction(Env& e, const std::string& text, int task, bool keep_queue = false);

  void update_success(Env& e);

  void end_episode(Env& e, int8_t reason);

  void fill_state(const mjData* d, resteer::physics_state_t& s);

  void publish_obs(Env& e, bool over, bool fresh = true);

  void publish_images(Env& e);

  event_t make_event(const Env& e, int8_t type, const std::string& msg, int64_t request_id = -1);
  void event(const Env& e, int8_t type, const std::string& msg, int64_t request_id = -1);
  void error_event(const Env& e, const std::string& msg);
  // Rejected input: one stderr line, one event, nothing changes.
  void reject(const std::string& channel, int env_id, int64_t request_id, const std::string& why);

  template <class T>
  bool decode(const lcm::ReceiveBuffer* rb, const std::string& ch, T& msg, const char* type);

  bool env_ok(const std::string& ch, int env_id, int64_t req);

  bool valid_task(const std::string& ch, const std::string& text, int env_id, int64_t req, int& task);

  void on_command(const lcm::ReceiveBuffer* rb, const std::string& ch);

  void begin(Env& e, const sim_command_t& c, int task, int stop);

  void on_action(const lcm::ReceiveBuffer* rb, const std::string& ch);

  void on_instruction(const lcm::ReceiveBuffer* rb, const std::string& ch);   // instruction_t: DROP_QUEUE
  void on_instruction2(const lcm::ReceiveBuffer* rb, const std::string& ch);  // instruction2_t
  // the one path of both: checks, then switches now or schedules (in.queue_at_switch checked here)
  void instruct(const std::string& ch, const resteer::instruction2_t& in);

  void publish_info();

  struct Kick {  // on leaving a handler (env mutex still held): line the env up if it has work
    Daemon* d;
    Env& e;
    ~Kick() { d->kick(e); }
  };
  Options o_;
  lcm::LCM& lcm_;
  mjModel* m_ = nullptr;
  scene::Scene scene_;
  Control ctl_ = kLiberoControl;
  osc::Arm arm_;
  std::vector<Env> envs_;
  std::unique_ptr<Pool> pool_;
  Renderer renderer_;
  std::vector<std::pair<std::string, int>> cams_;
  bool shutdown_ = false;
  std::atomic<int64_t> steps_total_{0};
  int64_t rejected_ = 0, stale_ = 0, next_republish_ = 0;
  // a flood of bad messages must not flood stderr or the bus: unattributable rejections (no env, no
  // request id) publish at most kRejectEventsPerS events per second; stderr gets the first
  // kRejectLinesFirst lines, then one per kRejectLinesEvery (all are counted in sim_info)
  static constexpr int64_t kDrainUs = 50000;  // longest uninterrupted message handling of the main loop, us
  static constexpr size_t kMaxPending = 32;  // scheduled instructions per env: more are refused
  static constexpr int kRejectEventsPerS = 10, kRejectLinesFirst = 100, kRejectLinesEvery = 1000;
  int64_t reject_window_us_ = 0;
  int reject_events_in_window_ = 0;
  std::thread::id main_tid_;
  std::vector<std::mutex> env_mu_;  // one per env: a worker stepping it, or a handler changing it
  std::mutex ready_m_;              // guards ready_, render_, stop_workers_
  std::condition_variable ready_cv_;
  std::deque<int> ready_, render_;  // envs in line for a step / for their frames
  bool stop_workers_ = false;
  int wake_fd_[2] = {-1, -1};       // workers wake the main thread to render
};
