// resteer-sim: MuJoCo 2.2 simulation daemon on the LCM bus.
//
//   build/resteer-sim --envs 8 --threads 2 &          # lock-step physics, 8 envs
//   build/resteer-sim --realtime-hz 20 --cameras agentview,wrist --camera-hz 10 &
//   build/resteer-sim --scene droid_kitchen --cameras exterior_1_left,exterior_2_left,wrist --camera-hz 15 &
//
// Many environments of one scene per process, stepped by a thread pool.
// Protocol (docs/messages.md): RESTEER_SIM_CMD resets/restores/closes envs,
// RESTEER_ACTION queues action chunks, RESTEER_INSTRUCTION switches the
// instruction at an exact step (and drops the queue), RESTEER_OBS carries one
// observation per env and step, RESTEER_EVENT episode starts/ends and
// rejected input, RESTEER_SIM_INFO a 1 Hz heartbeat. Bad input never changes
// an env: it gets one stderr line and a REJECTED_INPUT event.
// Scenes: libero_goal (LIBERO: 20 Hz, EEF_DELTA 7-D actions, OSC in osc.h) and droid_kitchen
// (DROID: 15 Hz, JOINT_VELOCITY 8-D actions, joint-space PD in joint_velocity.h).
#include <getopt.h>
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

#include "droid_kitchen.h"
#include "joint_velocity.h"
#include "libero_goal.h"
#include "osc.h"
#include "pool.h"
#include "render.h"
#include "resteer/action_chunk_t.hpp"
#include "resteer/event_t.hpp"
#include "resteer/image_t.hpp"
#include "resteer/instruction_t.hpp"
#include "resteer/observation_t.hpp"
#include "resteer/sim_command_t.hpp"
#include "resteer/sim_info_t.hpp"

static const char* kVersion = "resteer-sim 0.1.0";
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
};

static void usage(const char* prog) {
  std::fprintf(stderr,
               "usage: %s [options]\n"
               "  option              default            meaning\n"
               "  --lcm-url URL       (LCM default)      LCM provider: udpm://..., memq://, file://...\n"
               "  --scene NAME        libero_goal        scene to load from --scene-dir: libero_goal (20 Hz, EEF_DELTA x 7)\n"
               "                                         or droid_kitchen (15 Hz, JOINT_VELOCITY x 8)\n"
               "  --scene-dir DIR     <exe>/../sim/scenes  where scene XML files live\n"
               "  --envs N            1                  environments in this process\n"
               "  --threads N         1                  physics threads (lock-step: plus the main thread for LCM)\n"
               "  --sim-id ID         sim-<host>-<pid>   id on the bus (observations, events, commands)\n"
               "  --realtime-hz HZ    0 (lock-step)      step on the wall clock; hold still when starved\n"
               "  --cameras LIST      (none)             comma list of cameras to publish (libero_goal: agentview,wrist;\n"
               "                                         droid_kitchen: exterior_1_left,exterior_2_left,wrist)\n"
               "  --camera-hz HZ      0 (off)            camera rate in simulated time (<= the control rate)\n"
               "  --camera-size PX    128                square image size\n"
               "  --jpeg-quality Q    90                 JPEG quality; 0 publishes raw RGB\n"
               "  --info-hz HZ        1                  heartbeat rate (wall clock)\n"
               "  --republish-s S     1                  lock-step: re-publish the observation of an env waiting this long\n"
               "  --verbose                              also report stale (late) chunks on stderr\n"
               "  --bench-raw-steps N 0                  print the raw mj_step rate of the scene and exit\n",
               prog);
}

static int64_t now_us() {
  return std::chrono::duration_cast<std::chrono::microseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

// MuJoCo's default error handler exits the process; ours throws, and the step catches it.
static void mj_error_throw(const char* msg) { throw std::runtime_error(std::string("mujoco: ") + msg); }
static void mj_warning_print(const char* msg) { std::fprintf(stderr, "resteer-sim: mujoco warning: %s\n", msg); }

using Action = std::array<double, 8>;  // EEF_DELTA uses the first 7 values

struct Pending {
  std::string text;
  int task;
  int at_step;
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
  int64_t waiting_since_us = 0;
  bool render_due = false;  // an observation was published from the pool; render its frames
  bool scheduled = false;   // in the lock-step line (guarded by its env mutex)
};

class Daemon {
 public:
  Daemon(const Options& o, lcm::LCM& lcm) : o_(o), lcm_(lcm) {}

  bool init() {
    std::string path = o_.scene_dir + "/" + o_.scene + ".xml";
    char err[1000] = "";
    m_ = mj_loadXML(path.c_str(), nullptr, err, sizeof err);
    if (!m_) return fail("cannot load scene '" + o_.scene + "' from " + path + ": " + err);
    if (o_.scene == "libero_goal") {
      scene_ = scene::libero_goal(m_);
      ctl_ = kLiberoControl;
    } else if (o_.scene == "droid_kitchen") {
      scene_ = scene::droid_kitchen(m_);
      ctl_ = kDroidControl;
    } else {
      return fail("unknown scene '" + o_.scene + "' (known: libero_goal, droid_kitchen)");
    }
    if (!scene_.error.empty()) return fail("scene " + path + " lacks " + scene_.error);
    std::string missing = arm_.resolve(m_);
    if (!missing.empty()) return fail("scene " + path + " lacks " + missing);
    if (std::fabs(m_->opt.timestep - ctl_.timestep_s) > 1e-12)
      return fail("scene timestep must be " + std::to_string(ctl_.timestep_s) + " s");
    m_->opt.timestep = ctl_.timestep_s;  // exactly: control period = substeps x timestep
    if (o_.camera_hz > ctl_.hz)
      return fail("--camera-hz must be <= the control rate of scene " + o_.scene + " (" + std::to_string(ctl_.hz) + ")");
    for (const auto& c : split(o_.cameras)) {
      int id = mj_name2id(m_, mjOBJ_CAMERA, c.c_str());
      if (id < 0) return fail("unknown camera '" + c + "'");
      cams_.push_back({c, id});
    }
    if (!cams_.empty() && o_.camera_hz > 0) {
      std::string e = renderer_.init(m_, o_.camera_size);
      if (!e.empty()) return fail("cameras: " + e);
    }
    envs_.resize(o_.envs);
    for (int i = 0; i < o_.envs; i++) {
      Env& e = envs_[i];
      e.id = i;
      e.d = mj_makeData(m_);
      if (!e.d) return fail("cannot allocate mjData");
      e.scratch.init(m_);
      scene_.layout(m_, e.d, 0);
      e.first_success.assign(scene_.tasks.size(), -1);
      e.success_now.assign(scene_.tasks.size(), 0);
    }
    env_mu_ = std::vector<std::mutex>(envs_.size());
    auto sub = [&](const char* ch, void (Daemon::*h)(const lcm::ReceiveBuffer*, const std::string&)) {
      lcm_.subscribe(ch, h, this)->setQueueCapacity(10000);
    };
    sub("RESTEER_SIM_CMD", &Daemon::on_command);
    sub("RESTEER_ACTION", &Daemon::on_action);
    sub("RESTEER_INSTRUCTION", &Daemon::on_instruction);
    std::fprintf(stderr, "resteer-sim: %s ready: scene %s, %d envs, %d threads, %s, nq %d nv %d\n",
                 o_.sim_id.c_str(), o_.scene.c_str(), o_.envs, o_.threads,
                 o_.realtime_hz > 0 ? "real-time" : "lock-step", m_->nq, m_->nv);
    return true;
  }

  int run() {
    main_tid_ = std::this_thread::get_id();
    return o_.realtime_hz > 0 ? run_realtime() : run_lockstep();
  }

  // Lock-step: every worker thread takes any env that has work (warm-up or queued actions),
  // steps it, publishes its observation and puts it back at the end of the line while it has
  // work, so no thread waits for a slow env or for the bus. The main thread only handles LCM
  // (and renders). Each env is stepped by one thread at a time under its mutex, so its
  // trajectory does not depend on scheduling.
  int run_lockstep() {
    const int64_t info_period_us = int64_t(1e6 / std::max(o_.info_hz, 1e-3));
    if (pipe(wake_fd_) != 0) return fail("cannot create the wake-up pipe");
    fcntl(wake_fd_[1], F_SETFL, O_NONBLOCK);
    std::vector<std::thread> workers;
    for (int i = 0; i < o_.threads; i++) workers.emplace_back([this] { work(); });
    int64_t next_info = 0;
    while (!shutdown_) {
      int64_t t = now_us();
      if (t >= next_info) {
        publish_info();
        next_info = t + info_period_us;
      }
      republish_waiting();
      wait_bus(std::min(next_info, next_republish_) - now_us() + 1);
      while (!shutdown_ && lcm_.handleTimeout(0) > 0) {
      }
      render_pending();
    }
    {
      std::lock_guard<std::mutex> l(ready_m_);
      stop_workers_ = true;
    }
    ready_cv_.notify_all();
    for (auto& w : workers) w.join();
    publish_info();
    return 0;
  }

  static bool has_work(const Env& e) {
    return e.status == sim_info_t::ENV_WARMUP || (e.status == sim_info_t::ENV_RUNNING && !e.queue.empty());
  }
  // Puts an env in line if it has work and is not in line already. Caller holds env_mu_[e.id].
  void kick(Env& e) {
    if (o_.realtime_hz > 0 || e.scheduled || e.render_due || !has_work(e)) return;
    e.scheduled = true;
    {
      std::lock_guard<std::mutex> l(ready_m_);
      ready_.push_back(e.id);
    }
    ready_cv_.notify_one();
  }
  void work() {
    for (;;) {
      int id;
      {
        std::unique_lock<std::mutex> l(ready_m_);
        ready_cv_.wait(l, [this] { return stop_workers_ || !ready_.empty(); });
        if (stop_workers_) return;
        id = ready_.front();
        ready_.pop_front();
      }
      Env& e = envs_[id];
      std::lock_guard<std::mutex> g(env_mu_[id]);
      e.scheduled = false;
      if (!has_work(e)) continue;
      step_env(e);
      after_step(e);
      if (e.render_due) {  // frames of this step first (main thread's GL context), then on
        {
          std::lock_guard<std::mutex> l(ready_m_);
          render_.push_back(id);
        }
        char b = 1;
        if (write(wake_fd_[1], &b, 1) < 0) {  // pipe full: the main thread is awake anyway
        }
        continue;
      }
      kick(e);
    }
  }
  void render_pending() {
    std::vector<int> ids;
    {
      std::lock_guard<std::mutex> l(ready_m_);
      ids.assign(render_.begin(), render_.end());
      render_.clear();
    }
    for (int id : ids) {
      std::lock_guard<std::mutex> g(env_mu_[id]);
      envs_[id].render_due = false;
      publish_images(envs_[id]);
      kick(envs_[id]);
    }
  }

  int run_realtime() {
    pool_.reset(new Pool(o_.threads));
    const int64_t info_period_us = int64_t(1e6 / std::max(o_.info_hz, 1e-3));
    const int64_t tick_us = int64_t(1e6 / o_.realtime_hz);
    int64_t next_info = 0, next_tick = now_us();
    std::vector<int> ready;
    while (!shutdown_) {
      int64_t t = now_us();
      if (t >= next_info) {
        publish_info();
        next_info = t + info_period_us;
      }
      while (lcm_.handleTimeout(0) > 0 && !shutdown_) {
      }
      if (shutdown_) break;
      ready.clear();
      // real-time: every active env steps on each tick
      if (now_us() < next_tick) {
        wait_bus(std::min(next_tick, next_info) - now_us());
        continue;
      }
      next_tick = std::max(next_tick + tick_us, now_us() - tick_us);
      for (auto& e : envs_)
        if (e.status == sim_info_t::ENV_WARMUP || e.status == sim_info_t::ENV_RUNNING) ready.push_back(e.id);
      // physics and the per-env protocol (observation building, encoding, publishing: LCM's
      // publish is thread-safe) run on the pool; only rendering (one GL context) stays here
      pool_->run(int(ready.size()), [&](int k) {
        std::lock_guard<std::mutex> g(env_mu_[ready[k]]);
        step_env(envs_[ready[k]]);
        after_step(envs_[ready[k]]);
      });
      for (int id : ready)
        if (envs_[id].render_due) {
          std::lock_guard<std::mutex> g(env_mu_[id]);
          envs_[id].render_due = false;
          publish_images(envs_[id]);
        }
    }
    publish_info();
    return 0;
  }

  // Baseline for bench/sim_throughput: bare mj_step on the same model and layout,
  // the arm kept at home by a joint PD on top of the previous step's bias forces
  // (a few flops; no operational-space controller, no LCM, no observations).
  int bench_raw(long steps) {
    mjData* d = envs_[0].d;
    scene_.layout(m_, d, 0);
    for (int f = 0; f < 2; f++) d->ctrl[arm_.finger_act[f]] = -osc::kFingerForceN;
    auto hold = [&] {
      for (int i = 0; i < 7; i++)
        d->ctrl[arm_.act[i]] = d->qfrc_bias[arm_.dof[i]] + 100.0 * (arm_.q_home[i] - d->qpos[arm_.qadr[i]]) -
                               20.0 * d->qvel[arm_.dof[i]];
    };
    for (long i = 0; i < steps / 10; i++) { hold(); mj_step(m_, d); }  // settle
    auto t0 = std::chrono::steady_clock::now();
    for (long i = 0; i < steps; i++) { hold(); mj_step(m_, d); }
    double dt = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::printf("raw_mj_step_per_s %.1f\nncon %d\nnstack_bytes %ld\nnbuffer_bytes %ld\n", steps / dt, d->ncon,
                long(m_->nstack) * long(sizeof(mjtNum)), long(m_->nbuffer));
    return 0;
  }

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
  void wait_bus(int64_t timeout_us) {
    if (timeout_us <= 0) return;
    int fd = lcm_.getFileno();
    fd_set fds;
    FD_ZERO(&fds);
    FD_SET(fd, &fds);
    if (wake_fd_[0] >= 0) FD_SET(wake_fd_[0], &fds);
    timeval tv{long(timeout_us / 1000000), long(timeout_us % 1000000)};
    if (select(std::max(fd, wake_fd_[0]) + 1, &fds, nullptr, nullptr, &tv) <= 0) return;
    if (wake_fd_[0] >= 0 && FD_ISSET(wake_fd_[0], &fds)) {
      char buf[256];
      if (read(wake_fd_[0], buf, sizeof buf) < 0) {
      }
    }
    if (FD_ISSET(fd, &fds)) lcm_.handle();
  }

  // ---------------------------------------------------------------- physics (worker threads)
  void step_env(Env& e) {
    Action a{};
    if (e.status == sim_info_t::ENV_RUNNING) {
      if (!e.queue.empty()) {
        a = e.queue.front();
        e.queue.pop_front();
        e.stalled = false;
      } else {  // real-time starvation: hold the pose, keep the grip
        if (joint_space())
          a[7] = (e.gripper_cmd + 1) / 2;
        else
          a[6] = e.gripper_cmd;
        e.stalled = true;
      }
    }
    if (joint_space())  // absolute position 0 open .. 1 closed, reported as -1 .. +1 (as the robot bridge)
      e.gripper_cmd = 2 * std::min(std::max(a[7], 0.0), 1.0) - 1;
    else
      e.gripper_cmd = a[6] > 0 ? 1.0 : -1.0;
    e.last_action = a;
    mjData* d = e.d;
    try {
      // the scene's controller sets ctrl between the position/velocity stage and the rest of each substep
      const bool jv_ctl = joint_space();
      jv::Goal jg;
      osc::Goal og;
      for (int s = 0; s < ctl_.substeps; s++) {
        mj_step1(m_, d);
        if (jv_ctl) {
          if (s == 0) jg = jv::make_goal(d, arm_, a.data());
          jv::apply(m_, d, arm_, jg, s, ctl_.substeps, e.scratch);
        } else {
          if (s == 0) og = osc::make_goal(d, arm_, a.data());
          osc::apply(m_, d, arm_, og, e.scratch);
        }
        mj_step2(m_, d);
      }
      // positions and contacts of the new state for the observation and the predicates (the next
      // mj_step1 recomputes everything, so no full mj_forward is needed here)
      mj_kinematics(m_, d);
      mj_collision(m_, d);
      int bad = d->warning[mjWARN_BADQACC].number;
      if (bad != e.bad_qacc) {
        e.bad_qacc = bad;
        throw std::runtime_error("physics became unstable (bad qacc); MuJoCo reset the data");
      }
      for (int i = 0; i < m_->nq; i++)
        if (!std::isfinite(d->qpos[i])) throw std::runtime_error("physics state is not finite");
      for (size_t t = 0; t < scene_.tasks.size(); t++) e.success_now[t] = scene_.tasks[t].done(m_, d);
    } catch (const std::exception& ex) {
      e.step_error = ex.what();
    }
  }

  // ---------------------------------------------------------------- protocol (main thread)
  void after_step(Env& e) {
    if (!e.step_error.empty()) {
      std::string msg = e.step_error;
      e.step_error.clear();
      error_event(e, "env " + std::to_string(e.id) + " episode " + std::to_string(e.episode) + ": " + msg);
      end_episode(e, event_t::END_ERROR);
      return;
    }
    if (e.status == sim_info_t::ENV_WARMUP) {
      if (--e.warmup_left > 0) return;
      start_running(e, event_t::EPISODE_START, "reset, layout seed " + std::to_string(e.seed));
      return;
    }
    e.step++;
    if (e.stalled && !e.was_stalled)  // report the onset of a stall, not every starved step
      event(e, event_t::STALL, "env " + std::to_string(e.id) + ": no action queued, holding still");
    e.was_stalled = e.stalled;
    apply_pending(e);
    update_success(e);
    bool over = e.step >= e.step_limit ||
                (e.stop_task >= 0 && e.task == e.stop_task && e.first_success[e.stop_task] >= 0);
    publish_obs(e, over);
    if (over) end_episode(e, e.step >= e.step_limit && !(e.stop_task >= 0 && e.first_success[e.stop_task] >= 0)
                                 ? event_t::END_STEP_LIMIT
                                 : event_t::END_SUCCESS);
  }

  // Lock-step: an env that has waited --republish-s for a chunk gets its observation again,
  // so a policy that was restarted (or a lost datagram) does not stall it forever.
  void republish_waiting() {
    int64_t t = now_us();
    if (t < next_republish_) return;
    const int64_t period_us = int64_t(o_.republish_s * 1e6);
    next_republish_ = t + period_us / 4;
    for (auto& e : envs_) {
      std::lock_guard<std::mutex> g(env_mu_[e.id]);
      if (e.status == sim_info_t::ENV_RUNNING && e.queue.empty() && t - e.waiting_since_us >= period_us) {
        publish_obs(e, false, false);
        e.waiting_since_us = t;
      }
    }
  }

  void start_running(Env& e, int8_t type, const std::string& msg) {
    e.status = sim_info_t::ENV_RUNNING;
    e.last_action = Action{};
    e.queue.clear();
    e.stalled = false;
    event(e, type, msg, e.request_id);
    apply_pending(e);
    update_success(e);
    publish_obs(e, false);
  }

  void apply_pending(Env& e) {
    for (size_t i = 0; i < e.pending.size();) {
      if (e.pending[i].at_step <= e.step) {
        switch_instruction(e, e.pending[i].text, e.pending[i].task);
        e.pending.erase(e.pending.begin() + i);
      } else {
        i++;
      }
    }
  }

  void switch_instruction(Env& e, const std::string& text, int task) {
    e.instruction = text;
    e.task = task;
    e.instruction_step = e.step;
    e.queue.clear();
    std::fill(e.first_success.begin(), e.first_success.end(), -1);
    event(e, event_t::INSTRUCTION_APPLIED, "instruction now '" + text + "'");
  }

  void update_success(Env& e) {
    for (size_t t = 0; t < e.success_now.size(); t++)
      if (e.success_now[t] && e.first_success[t] < 0 && e.step > e.instruction_step) e.first_success[t] = e.step;
  }

  void end_episode(Env& e, int8_t reason) {
    if (e.status != sim_info_t::ENV_RUNNING && e.status != sim_info_t::ENV_WARMUP) return;
    event_t ev = make_event(e, event_t::EPISODE_END, "");
    ev.end_reason = reason;
    ev.instruction = e.instruction;
    ev.success = e.task >= 0 && e.first_success[e.task] >= 0;
    ev.success_step = e.task >= 0 ? e.first_success[e.task] : -1;
    ev.n_tasks = int(e.first_success.size());
    ev.first_success_step = e.first_success;
    static const char* reasons[] = {"none", "step limit", "success", "closed", "error"};
    ev.message = std::string("episode ended: ") + reasons[reason] + (ev.success ? ", success at step " + std::to_string(ev.success_step) : ", no success");
    lcm_.publish("RESTEER_EVENT", &ev);
    e.status = reason == event_t::END_CLOSED ? sim_info_t::ENV_IDLE : sim_info_t::ENV_DONE;
    e.queue.clear();
    e.pending.clear();
  }

  void fill_state(const mjData* d, resteer::physics_state_t& s) {
    s.utime = now_us();
    s.time_s = d->time;
    s.nq = m_->nq;
    s.qpos.assign(d->qpos, d->qpos + m_->nq);
    s.nv = m_->nv;
    s.qvel.assign(d->qvel, d->qvel + m_->nv);
    s.qacc_warmstart.assign(d->qacc_warmstart, d->qacc_warmstart + m_->nv);
    s.nu = m_->nu;
    s.ctrl.assign(d->ctrl, d->ctrl + m_->nu);
    s.na = m_->na;
    s.act.assign(d->act, d->act + m_->na);
    s.nmocap = m_->nmocap;
    s.mocap_pos.resize(m_->nmocap);
    s.mocap_quat.resize(m_->nmocap);
    for (int i = 0; i < m_->nmocap; i++) {
      s.mocap_pos[i].assign(d->mocap_pos + 3 * i, d->mocap_pos + 3 * i + 3);
      s.mocap_quat[i].assign(d->mocap_quat + 4 * i, d->mocap_quat + 4 * i + 4);
    }
  }

  void publish_obs(Env& e, bool over, bool fresh = true) {
    const mjData* d = e.d;
    e.waiting_since_us = now_us();
    resteer::observation_t o;
    o.utime = now_us();
    o.sim_id = o_.sim_id;
    o.env_id = e.id;
    o.episode_id = e.episode;
    o.scene = scene_.name;
    o.layout_seed = e.seed;
    o.step = e.step;
    o.step_limit = e.step_limit;
    o.episode_over = over;
    o.instruction = e.instruction;
    o.task_index = e.task;
    o.instruction_step = e.instruction_step;
    o.queued_actions = int(e.queue.size());
    std::copy(e.last_action.begin(), e.last_action.begin() + 7, o.last_action);  // DROID: the 7 joint velocities
    o.n_joints = 7;
    o.joint_pos.resize(7);
    o.joint_vel.resize(7);
    for (int i = 0; i < 7; i++) {
      o.joint_pos[i] = d->qpos[arm_.qadr[i]];
      o.joint_vel[i] = d->qvel[arm_.dof[i]];
    }
    o.gripper_opening_m = d->qpos[arm_.finger_qadr[0]] + d->qpos[arm_.finger_qadr[1]];
    o.gripper_command = e.gripper_cmd;
    for (int k = 0; k < 3; k++) o.eef_pos[k] = d->site_xpos[3 * arm_.site + k];
    mju_mat2Quat(o.eef_quat, d->site_xmat + 9 * arm_.site);
    auto pose = [&](int b) {
      std::vector<double> p(7);
      for (int k = 0; k < 3; k++) p[k] = d->xpos[3 * b + k];
      for (int k = 0; k < 4; k++) p[3 + k] = d->xquat[4 * b + k];
      return p;
    };
    o.n_objects = int(scene_.objects.size());
    o.object_names = scene_.objects;
    for (int b : scene_.object_body) o.object_pose.push_back(pose(b));
    o.n_fixtures = int(scene_.fixtures.size());
    o.fixture_names = scene_.fixtures;
    for (int b : scene_.fixture_body) o.fixture_pose.push_back(pose(b));
    o.n_fixture_joints = int(scene_.fixture_joints.size());
    o.fixture_joint_names = scene_.fixture_joints;
    for (int q : scene_.fixture_joint_qadr) o.fixture_joint_pos.push_back(d->qpos[q]);
    o.n_tasks = int(scene_.tasks.size());
    o.task_success.assign(e.success_now.begin(), e.success_now.end());
    o.first_success_step = e.first_success;
    fill_state(d, o.state);
    lcm_.publish("RESTEER_OBS", &o);
    if (!fresh) return;
    steps_total_++;
    if (std::this_thread::get_id() != main_tid_)  // GL context lives on the main thread
      e.render_due = renderer_.ready;
    else
      publish_images(e);
  }

  void publish_images(Env& e) {
    if (!renderer_.ready) return;
    int every = std::max(1, int(std::lround(ctl_.hz / std::min(o_.camera_hz, ctl_.hz))));
    if (e.step % every) return;
    for (auto& c : cams_) {
      resteer::image_t img;
      renderer_.render(m_, e.d, c.second, o_.jpeg_quality, img.data);
      img.utime = now_us();
      img.sim_id = o_.sim_id;
      img.env_id = e.id;
      img.episode_id = e.episode;
      img.step = e.step;
      img.camera = c.first;
      img.width = img.height = o_.camera_size;
      img.encoding = o_.jpeg_quality > 0 ? resteer::image_t::JPEG : resteer::image_t::RAW_RGB;
      img.size = int(img.data.size());
      std::string ch = "RESTEER_IMAGE_" + c.first;
      for (auto& ch_c : ch) ch_c = char(toupper(ch_c));
      lcm_.publish(ch, &img);
    }
  }

  event_t make_event(const Env& e, int8_t type, const std::string& msg, int64_t request_id = -1) {
    event_t ev;
    ev.utime = now_us();
    ev.sim_id = o_.sim_id;
    ev.env_id = e.id;
    ev.episode_id = e.episode;
    ev.request_id = request_id;
    ev.type = type;
    ev.step = e.step;
    ev.message = msg;
    ev.end_reason = event_t::END_NONE;
    ev.success = false;
    ev.success_step = -1;
    ev.n_tasks = 0;
    return ev;
  }
  void event(const Env& e, int8_t type, const std::string& msg, int64_t request_id = -1) {
    event_t ev = make_event(e, type, msg, request_id);
    lcm_.publish("RESTEER_EVENT", &ev);
  }
  void error_event(const Env& e, const std::string& msg) {
    std::fprintf(stderr, "resteer-sim: error: %s\n", msg.c_str());
    event(e, event_t::ERROR, msg);
  }
  // Rejected input: one stderr line, one event, nothing changes.
  void reject(const std::string& channel, int env_id, int64_t request_id, const std::string& why) {
    rejected_++;
    std::fprintf(stderr, "resteer-sim: rejected %s: %s\n", channel.c_str(), why.c_str());
    Env none;
    none.id = env_id;
    none.step = -1;
    if (env_id >= 0 && env_id < int(envs_.size())) {
      none.episode = envs_[env_id].episode;
      none.step = envs_[env_id].step;
    }
    event(none, event_t::REJECTED_INPUT, channel + ": " + why, request_id);
  }

  template <class T>
  bool decode(const lcm::ReceiveBuffer* rb, const std::string& ch, T& msg, const char* type) {
    int n = -1;
    try {
      n = msg.decode(rb->data, 0, int(rb->data_size));
    } catch (const std::exception&) {
      n = -1;
    }
    if (n < 0) {
      reject(ch, -1, -1,
             std::string("cannot decode ") + std::to_string(rb->data_size) + " bytes as " + type +
                 " (wrong type or truncated)");
      return false;
    }
    return true;
  }

  bool env_ok(const std::string& ch, int env_id, int64_t req) {
    if (env_id >= 0 && env_id < int(envs_.size())) return true;
    reject(ch, env_id, req,
           "no env " + std::to_string(env_id) + " (this sim has envs 0-" + std::to_string(envs_.size() - 1) + ")");
    return false;
  }

  bool valid_task(const std::string& ch, const std::string& text, int env_id, int64_t req, int& task) {
    task = scene_.task_index(text);
    if (task >= 0) return true;
    reject(ch, env_id, req, "unknown instruction '" + text + "' for scene " + scene_.name);
    return false;
  }

  void on_command(const lcm::ReceiveBuffer* rb, const std::string& ch) {
    sim_command_t c;
    if (!decode(rb, ch, c, "sim_command_t")) return;
    if (c.sim_id != o_.sim_id && !(c.sim_id.empty() && c.command == sim_command_t::SHUTDOWN)) return;
    const int64_t req = c.request_id;
    if (c.command == sim_command_t::SHUTDOWN) {
      std::fprintf(stderr, "resteer-sim: shutdown requested\n");
      shutdown_ = true;
      return;
    }
    if (c.command == sim_command_t::CLOSE) {
      if (c.env_id != -1 && !env_ok(ch, c.env_id, req)) return;
      for (auto& e : envs_)
        if (c.env_id == -1 || e.id == c.env_id) {
          std::lock_guard<std::mutex> g(env_mu_[e.id]);
          end_episode(e, event_t::END_CLOSED);
          e.status = sim_info_t::ENV_IDLE;
          event(e, event_t::CLOSED, "closed", req);
        }
      return;
    }
    if (c.command != sim_command_t::RESET && c.command != sim_command_t::SET_STATE) {
      reject(ch, c.env_id, req, "unknown command " + std::to_string(c.command));
      return;
    }
    if (!env_ok(ch, c.env_id, req)) return;
    Env& e = envs_[c.env_id];
    std::lock_guard<std::mutex> g(env_mu_[e.id]);
    Kick kick_after{this, e};  // a reset env has warm-up work: put it in line when done
    if (!c.scene.empty() && c.scene != scene_.name) {
      reject(ch, c.env_id, req, "unknown scene '" + c.scene + "' (this sim runs " + scene_.name + ")");
      return;
    }
    int task = -1, stop = -1;
    if (!valid_task(ch, c.instruction, c.env_id, req, task)) return;
    if (!c.stop_on_success.empty() && !valid_task(ch, c.stop_on_success, c.env_id, req, stop)) return;
    if (c.step_limit <= 0) {
      reject(ch, c.env_id, req, "step_limit must be > 0, got " + std::to_string(c.step_limit));
      return;
    }
    if (c.command == sim_command_t::RESET) {
      if (c.warmup_steps < 0 || c.warmup_steps > kMaxWarmupSteps) {
        reject(ch, c.env_id, req, "warmup_steps must be in [0, 1000], got " + std::to_string(c.warmup_steps));
        return;
      }
      end_episode(e, event_t::END_CLOSED);
      scene_.layout(m_, e.d, uint64_t(c.layout_seed));
      e.seed = c.layout_seed;
      e.step = 0;
      begin(e, c, task, stop);
      e.gripper_cmd = -1;
      if (c.warmup_steps == 0)
        start_running(e, event_t::EPISODE_START, "reset, layout seed " + std::to_string(e.seed));
      else {
        e.status = sim_info_t::ENV_WARMUP;
        e.warmup_left = c.warmup_steps;
      }
      return;
    }
    // SET_STATE: check everything before touching the env
    const auto& s = c.state;
    std::string bad;
    if (s.nq != m_->nq || s.nv != m_->nv || s.nu != m_->nu || s.na != m_->na || s.nmocap != m_->nmocap)
      bad = "state sizes nq " + std::to_string(s.nq) + " nv " + std::to_string(s.nv) + " nu " + std::to_string(s.nu) +
            " na " + std::to_string(s.na) + " nmocap " + std::to_string(s.nmocap) + " do not match the model (nq " +
            std::to_string(m_->nq) + " nv " + std::to_string(m_->nv) + " nu " + std::to_string(m_->nu) + " na " +
            std::to_string(m_->na) + " nmocap " + std::to_string(m_->nmocap) + ")";
    else if (c.step < 0 || c.step >= c.step_limit)
      bad = "step must be in [0, step_limit), got " + std::to_string(c.step);
    else {
      bool finite = std::isfinite(s.time_s);
      for (auto* v : {&s.qpos, &s.qvel, &s.qacc_warmstart, &s.ctrl, &s.act})
        for (double x : *v) finite = finite && std::isfinite(x);
      for (auto& r : s.mocap_pos)
        for (double x : r) finite = finite && std::isfinite(x);
      for (auto& r : s.mocap_quat)
        for (double x : r) finite = finite && std::isfinite(x);
      if (!finite) bad = "state contains NaN or inf";
    }
    if (!bad.empty()) {
      reject(ch, c.env_id, req, bad);
      return;
    }
    end_episode(e, event_t::END_CLOSED);
    mjData* d = e.d;
    mj_resetData(m_, d);
    d->time = s.time_s;
    std::copy(s.qpos.begin(), s.qpos.end(), d->qpos);
    std::copy(s.qvel.begin(), s.qvel.end(), d->qvel);
    std::copy(s.qacc_warmstart.begin(), s.qacc_warmstart.end(), d->qacc_warmstart);
    std::copy(s.ctrl.begin(), s.ctrl.end(), d->ctrl);
    std::copy(s.act.begin(), s.act.end(), d->act);
    for (int i = 0; i < m_->nmocap; i++) {
      std::copy(s.mocap_pos[i].begin(), s.mocap_pos[i].end(), d->mocap_pos + 3 * i);
      std::copy(s.mocap_quat[i].begin(), s.mocap_quat[i].end(), d->mocap_quat + 4 * i);
    }
    mj_forward(m_, d);
    // mj_forward refines qacc_warmstart; the saved value is the one the next step must see
    std::copy(s.qacc_warmstart.begin(), s.qacc_warmstart.end(), d->qacc_warmstart);
    e.bad_qacc = d->warning[mjWARN_BADQACC].number;
    for (size_t t = 0; t < scene_.tasks.size(); t++) e.success_now[t] = scene_.tasks[t].done(m_, d);
    e.seed = -1;
    e.step = c.step;
    begin(e, c, task, stop);
    e.gripper_cmd = d->ctrl[arm_.finger_act[0]] > 0 ? 1.0 : -1.0;
    start_running(e, event_t::STATE_SET, "state set at step " + std::to_string(c.step));
  }

  void begin(Env& e, const sim_command_t& c, int task, int stop) {
    e.episode = c.episode_id;
    e.request_id = c.request_id;
    e.step_limit = c.step_limit;
    e.instruction = c.instruction;
    e.task = task;
    e.stop_task = stop;
    e.instruction_step = e.step;
    e.queue.clear();
    e.pending.clear();
    e.stalled = false;
    std::fill(e.first_success.begin(), e.first_success.end(), -1);
  }

  void on_action(const lcm::ReceiveBuffer* rb, const std::string& ch) {
    resteer::action_chunk_t a;
    if (!decode(rb, ch, a, "action_chunk_t")) return;
    if (a.sim_id != o_.sim_id) return;  // for another sim
    if (!env_ok(ch, a.env_id, -1)) return;
    Env& e = envs_[a.env_id];
    std::lock_guard<std::mutex> g(env_mu_[e.id]);
    Kick kick_after{this, e};
    std::string bad;
    const int dim = ctl_.dim;
    if (a.action_space != ctl_.space)
      bad = "action_space " + std::to_string(a.action_space) + " is not " + space_name() + ", the space of scene " +
            scene_.name;
    else if (a.dim != dim || a.horizon < 1 || int(a.actions.size()) != a.horizon)
      bad = "chunk must be horizon x " + std::to_string(dim) + ", got " + std::to_string(a.horizon) + " x " +
            std::to_string(a.dim);
    else if (a.n_execute < 1 || a.n_execute > a.horizon)
      bad = "n_execute " + std::to_string(a.n_execute) + " outside [1, " + std::to_string(a.horizon) + "]";
    else if (a.obs_step > e.step && a.episode_id == e.episode)
      bad = "chunk answers step " + std::to_string(a.obs_step) + " but env " + std::to_string(e.id) + " is at step " +
            std::to_string(e.step);
    for (int i = 0; bad.empty() && i < a.n_execute; i++)
      for (int k = 0; k < dim; k++) {
        float v = a.actions[i][k];
        if (!std::isfinite(v) || v < -1.0f || v > 1.0f) {
          bad = "action " + std::to_string(i) + "[" + std::to_string(k) + "] = " + std::to_string(v) +
                " is not finite or outside [-1, 1]";
          break;
        }
      }
    if (!bad.empty()) {
      reject(ch, a.env_id, -1, bad);
      return;
    }
    // Real-time: the clock did not wait for the policy, so a chunk answering an earlier step of
    // this episode (same instruction, no switch since) runs from the action for the current step.
    int skip = 0;
    if (o_.realtime_hz > 0 && e.status == sim_info_t::ENV_RUNNING && a.episode_id == e.episode &&
        a.instruction == e.instruction && a.obs_step < e.step && a.obs_step >= e.instruction_step &&
        e.queue.empty())
      skip = e.step - a.obs_step;
    // valid but late (an old episode, step or instruction, or all its actions are past): drop quietly
    if (e.status != sim_info_t::ENV_RUNNING || a.episode_id != e.episode ||
        (a.obs_step != e.step && skip == 0) || skip >= a.n_execute || a.instruction != e.instruction ||
        !e.queue.empty()) {
      stale_++;
      if (o_.verbose)
        std::fprintf(stderr, "resteer-sim: stale chunk for env %d (episode %lld step %d)\n", e.id,
                     (long long)a.episode_id, a.obs_step);
      return;
    }
    for (int i = skip; i < a.n_execute; i++) {
      Action act{};
      for (int k = 0; k < dim; k++) act[k] = a.actions[i][k];
      e.queue.push_back(act);
    }
  }

  void on_instruction(const lcm::ReceiveBuffer* rb, const std::string& ch) {
    resteer::instruction_t in;
    if (!decode(rb, ch, in, "instruction_t")) return;
    if (!in.sim_id.empty() && in.sim_id != o_.sim_id) return;
    if (in.env_id != -1 && !env_ok(ch, in.env_id, -1)) return;
    int task = -1;
    if (!valid_task(ch, in.text, in.env_id, -1, task)) return;
    if (in.apply_at_step < -1) {
      reject(ch, in.env_id, -1, "apply_at_step must be >= -1, got " + std::to_string(in.apply_at_step));
      return;
    }
    for (auto& e : envs_) {
      if (in.env_id != -1 && e.id != in.env_id) continue;
      std::lock_guard<std::mutex> g(env_mu_[e.id]);
      if (in.episode_id != -1 && in.episode_id != e.episode) {
        if (in.env_id != -1) reject(ch, e.id, -1, "episode " + std::to_string(in.episode_id) + " is not running");
        continue;
      }
      if (e.status != sim_info_t::ENV_RUNNING && e.status != sim_info_t::ENV_WARMUP) {
        if (in.env_id != -1) reject(ch, e.id, -1, "env " + std::to_string(e.id) + " has no running episode");
        continue;
      }
      int at = in.apply_at_step;
      if (e.status == sim_info_t::ENV_WARMUP) {
        e.pending.push_back({in.text, task, at < 0 ? 0 : at});
      } else if (at == -1 || at == e.step) {  // now: switch, drop the queue, re-publish this step
        switch_instruction(e, in.text, task);
        update_success(e);
        publish_obs(e, false);
      } else if (at < e.step) {
        reject(ch, e.id, -1,
               "apply_at_step " + std::to_string(at) + " already passed (env at step " + std::to_string(e.step) + ")");
      } else {
        e.pending.push_back({in.text, task, at});
      }
    }
  }

  void publish_info() {
    sim_info_t s;
    s.utime = now_us();
    s.sim_id = o_.sim_id;
    s.version = kVersion;
    s.scene = scene_.name;
    s.mode = o_.realtime_hz > 0 ? sim_info_t::REALTIME : sim_info_t::LOCKSTEP;
    s.control_hz = ctl_.hz;
    s.substeps = ctl_.substeps;
    s.timestep_s = m_->opt.timestep;
    s.action_space = ctl_.space;  // implies the action dim: EEF_DELTA 7, JOINT_VELOCITY 8
    s.n_tasks = int(scene_.tasks.size());
    for (auto& t : scene_.tasks) {
      s.task_names.push_back(t.name);
      s.task_instructions.push_back(t.instruction);
    }
    s.n_objects = int(scene_.objects.size());
    s.object_names = scene_.objects;
    s.n_fixture_joints = int(scene_.fixture_joints.size());
    s.fixture_joint_names = scene_.fixture_joints;
    for (int i = 0; i < m_->ncam; i++) s.camera_names.push_back(mj_id2name(m_, mjOBJ_CAMERA, i));
    s.n_cameras = int(s.camera_names.size());
    s.nq = m_->nq;
    s.nv = m_->nv;
    s.nu = m_->nu;
    s.na = m_->na;
    s.nmocap = m_->nmocap;
    s.n_envs = int(envs_.size());
    for (auto& e : envs_) {
      std::lock_guard<std::mutex> g(env_mu_[e.id]);
      s.env_status.push_back(e.status);
      s.env_episode_id.push_back(e.episode);
      s.env_step.push_back(e.step);
    }
    s.control_steps_total = steps_total_.load();
    s.rejected_messages = rejected_ + stale_;
    lcm_.publish("RESTEER_SIM_INFO", &s);
  }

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
  std::thread::id main_tid_;
  std::vector<std::mutex> env_mu_;  // one per env: a worker stepping it, or a handler changing it
  std::mutex ready_m_;              // guards ready_, render_, stop_workers_
  std::condition_variable ready_cv_;
  std::deque<int> ready_, render_;  // envs in line for a step / for their frames
  bool stop_workers_ = false;
  int wake_fd_[2] = {-1, -1};       // workers wake the main thread to render
};

int main(int argc, char** argv) {
  Options o;
  static option longopts[] = {{"lcm-url", required_argument, 0, 'u'},   {"scene", required_argument, 0, 's'},
                              {"scene-dir", required_argument, 0, 'D'}, {"envs", required_argument, 0, 'n'},
                              {"threads", required_argument, 0, 't'},   {"sim-id", required_argument, 0, 'i'},
                              {"realtime-hz", required_argument, 0, 'r'}, {"cameras", required_argument, 0, 'c'},
                              {"camera-hz", required_argument, 0, 'C'}, {"camera-size", required_argument, 0, 'S'},
                              {"jpeg-quality", required_argument, 0, 'q'}, {"info-hz", required_argument, 0, 'I'},
                              {"verbose", no_argument, 0, 'v'},         {"help", no_argument, 0, 'h'},
                              {"bench-raw-steps", required_argument, 0, 'B'},
                              {"republish-s", required_argument, 0, 'R'},
                              {0, 0, 0, 0}};
  auto num = [&](const char* name, const char* s, double lo, double hi) {
    char* end = nullptr;
    double v = std::strtod(s, &end);
    if (!end || *end || !(v >= lo && v <= hi)) {
      std::fprintf(stderr, "error: --%s must be a number in [%g, %g], got '%s'\n", name, lo, hi, s);
      std::exit(2);
    }
    return v;
  };
  for (int c; (c = getopt_long(argc, argv, "h", longopts, nullptr)) != -1;) {
    switch (c) {
      case 'u': o.lcm_url = optarg; break;
      case 's': o.scene = optarg; break;
      case 'D': o.scene_dir = optarg; break;
      case 'n': o.envs = int(num("envs", optarg, 1, 4096)); break;
      case 't': o.threads = int(num("threads", optarg, 1, 256)); break;
      case 'i': o.sim_id = optarg; break;
      case 'r': o.realtime_hz = num("realtime-hz", optarg, 0, 1000); break;
      case 'c': o.cameras = optarg; break;
      case 'C': o.camera_hz = num("camera-hz", optarg, 0, kMaxControlHz); break;
      case 'S': o.camera_size = int(num("camera-size", optarg, 16, 2048)); break;
      case 'q': o.jpeg_quality = int(num("jpeg-quality", optarg, 0, 100)); break;
      case 'I': o.info_hz = num("info-hz", optarg, 0.01, 100); break;
      case 'v': o.verbose = true; break;
      case 'R': o.republish_s = num("republish-s", optarg, 0.05, 3600); break;
      case 'B': o.bench_raw_steps = long(num("bench-raw-steps", optarg, 1, 1e9)); break;
      case 'h': usage(argv[0]); return 0;
      default: usage(argv[0]); return 2;
    }
  }
  if (optind < argc) {
    std::fprintf(stderr, "error: unexpected argument '%s'\n", argv[optind]);
    return 2;
  }
  if (o.scene_dir.empty()) {
    char exe[4096];
    ssize_t n = readlink("/proc/self/exe", exe, sizeof exe - 1);
    std::string dir = n > 0 ? std::string(exe, n) : std::string(".");
    o.scene_dir = dir.substr(0, dir.rfind('/')) + "/../sim/scenes";
  }
  if (o.sim_id.empty()) {
    char host[256] = "host";
    gethostname(host, sizeof host - 1);
    o.sim_id = std::string("sim-") + host + "-" + std::to_string(getpid());
  }
  mju_user_error = mj_error_throw;
  mju_user_warning = mj_warning_print;
  lcm::LCM lcm(o.lcm_url);
  if (!lcm.good()) {
    std::fprintf(stderr, "error: cannot open LCM '%s'\n", o.lcm_url.c_str());
    return 1;
  }
  Daemon daemon(o, lcm);
  if (!daemon.init()) return 1;
  if (o.bench_raw_steps > 0) return daemon.bench_raw(o.bench_raw_steps);
  return daemon.run();
}
