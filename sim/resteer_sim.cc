// resteer-sim: MuJoCo 2.2 simulation daemon on the LCM bus.
//
//   build/resteer-sim --envs 8 --threads 2 &          # lock-step physics, 8 envs
//   build/resteer-sim --realtime-hz 20 --cameras agentview,wrist --camera-hz 10 &
//   build/resteer-sim --scene droid_kitchen --cameras exterior_1_left,exterior_2_left,wrist --camera-hz 15 &
//
// Many environments of one scene per process, stepped by a thread pool.
// Protocol (docs/messages.md): RESTEER_SIM_CMD resets/restores/closes envs,
// RESTEER_ACTION queues action chunks, RESTEER_INSTRUCTION switches the
// instruction at an exact step (and drops the queue), RESTEER_INSTRUCTION2 too,
// dropping or finishing the queued actions as it says, RESTEER_OBS carries one
// observation per env and step, RESTEER_EVENT episode starts/ends and
// rejected input, RESTEER_SIM_INFO a 1 Hz heartbeat. Bad input never changes
// an env: it gets one stderr line and a REJECTED_INPUT event.
// Scenes: libero_goal (LIBERO: 20 Hz, EEF_DELTA 7-D actions, OSC in osc.h) and droid_kitchen
// (DROID: 15 Hz, JOINT_VELOCITY 8-D actions, joint-space PD in joint_velocity.h).
#include "daemon.h"

#include <getopt.h>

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
               "  --verbose                              also report stale (late) chunks on stderr (--bench-replay:\n"
               "                                         every step that differs from the log)\n"
               "  --bench-raw-steps N 0                  print the raw mj_step rate of the scene and exit\n"
               "  --bench-replay LOG                     replay the physics of a log's observation pairs, print costs, exit\n"
               "  --bench-repeats N   5                  timed passes over the pairs (--bench-replay)\n",
               prog);
}

// SIGTERM / SIGINT: leave the loop, print the stats line, exit 0
static volatile std::sig_atomic_t g_signal = 0;
static void on_signal(int sig) { g_signal = sig; }

// MuJoCo's default error handler exits the process; ours throws, and the step catches it.
static void mj_error_throw(const char* msg) { throw std::runtime_error(std::string("mujoco: ") + msg); }
static void mj_warning_print(const char* msg) { std::fprintf(stderr, "resteer-sim: mujoco warning: %s\n", msg); }

bool Daemon::init() {
  std::string path = o_.scene_dir + "/" + o_.scene + ".xml";
  if (access(path.c_str(), R_OK) != 0) return fail("--scene-dir " + o_.scene_dir + ": no readable " + path);
  char err[1000] = "";
  m_ = mj_loadXML(path.c_str(), nullptr, err, sizeof err);
  for (char* p = err; *p; p++)
    if (*p == '\n') *p = ' ';  // one error line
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
  sub(resteer_channels::SIM_CMD, &Daemon::on_command);
  sub(resteer_channels::ACTION, &Daemon::on_action);
  sub(resteer_channels::INSTRUCTION, &Daemon::on_instruction);
  sub(resteer_channels::INSTRUCTION2, &Daemon::on_instruction2);
  std::fprintf(stderr, "resteer-sim: %s ready: scene %s, %d envs, %d threads, %s, nq %d nv %d\n",
               o_.sim_id.c_str(), o_.scene.c_str(), o_.envs, o_.threads,
               o_.realtime_hz > 0 ? "real-time" : "lock-step", m_->nq, m_->nv);
  return true;
}

int Daemon::run() {
  main_tid_ = std::this_thread::get_id();
  return o_.realtime_hz > 0 ? run_realtime() : run_lockstep();
}

int Daemon::run_lockstep() {
  const int64_t info_period_us = int64_t(1e6 / std::max(o_.info_hz, 1e-3));
  if (pipe(wake_fd_) != 0) return fail("cannot create the wake-up pipe");
  fcntl(wake_fd_[1], F_SETFL, O_NONBLOCK);
  std::vector<std::thread> workers;
  without_signals([&] {  // SIGTERM/SIGINT reach the main thread (its select wakes up)
    for (int i = 0; i < o_.threads; i++) workers.emplace_back([this] { work(); });
  });
  int64_t next_info = 0;
  while (!shutdown_ && !g_signal) {
    int64_t t = now_us();
    if (t >= next_info) {
      publish_info();
      next_info = t + info_period_us;
    }
    republish_waiting();
    wait_bus(std::min(next_info, next_republish_) - now_us() + 1);
    // drain what is queued, but for at most kDrainUs: a continuous stream of messages (a busy bus,
    // or a flood) must not starve the heartbeat and the lock-step re-publish
    const int64_t drain_end_us = now_us() + kDrainUs;
    while (!shutdown_ && now_us() < drain_end_us && lcm_.handleTimeout(0) > 0) {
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
  print_stats();
  return 0;
}

void Daemon::kick(Env& e) {
  if (o_.realtime_hz > 0 || e.scheduled || e.render_due || !has_work(e)) return;
  e.scheduled = true;
  {
    std::lock_guard<std::mutex> l(ready_m_);
    ready_.push_back(e.id);
  }
  ready_cv_.notify_one();
}

void Daemon::work() {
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

void Daemon::render_pending() {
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

int Daemon::run_realtime() {
  without_signals([&] { pool_.reset(new Pool(o_.threads)); });
  const int64_t info_period_us = int64_t(1e6 / std::max(o_.info_hz, 1e-3));
  const int64_t tick_us = int64_t(1e6 / o_.realtime_hz);
  int64_t next_info = 0, next_tick = now_us();
  std::vector<int> ready;
  while (!shutdown_ && !g_signal) {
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
  print_stats();
  return 0;
}

void Daemon::print_stats() {
  int64_t steps = 0, ns = 0;
  for (auto& e : envs_) {
    std::lock_guard<std::mutex> g(env_mu_[e.id]);
    steps += e.control_steps;
    ns += e.physics_cpu_ns;
  }
  std::fprintf(stderr, "resteer-sim: %s: exit: control_steps %lld physics_cpu_s %.3f (%.1f us per step, %d substeps)\n",
               o_.sim_id.c_str(), (long long)steps, ns * 1e-9, steps ? ns * 1e-3 / steps : 0.0, ctl_.substeps);
}

int Daemon::bench_raw(long steps) {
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

void Daemon::wait_bus(int64_t timeout_us) {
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

void Daemon::control_step(Env& e, const Action& a, double* ctrl_out) {
  mjData* d = e.d;
  const bool jv_ctl = joint_space();
  jv::Goal jg;
  osc::Goal og;
  for (int s = 0; s < ctl_.substeps; s++) {
    mj_step1(m_, d);
    if (jv_ctl) {
      if (s == 0) jg = jv::make_goal(d, arm_, a.data());
      jv::apply(m_, d, arm_, jg, s, ctl_.substeps);
    } else {
      if (s == 0) og = osc::make_goal(d, arm_, a.data());
      osc::apply(m_, d, arm_, og, e.scratch);
    }
    if (ctrl_out) std::copy(d->ctrl, d->ctrl + m_->nu, ctrl_out + s * m_->nu);
    mj_step2(m_, d);
  }
}

void Daemon::step_env(Env& e) {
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
    const int64_t cpu0 = thread_cpu_ns();
    control_step(e, a);
    e.physics_cpu_ns += thread_cpu_ns() - cpu0;
    e.control_steps++;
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
                              {"bench-replay", required_argument, 0, 'P'},
                              {"bench-repeats", required_argument, 0, 'N'},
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
  auto whole = [&](const char* name, const char* s, double lo, double hi) {  // an integer option
    double v = num(name, s, lo, hi);
    if (v != double(long(v))) {
      std::fprintf(stderr, "error: --%s must be an integer in [%g, %g], got '%s'\n", name, lo, hi, s);
      std::exit(2);
    }
    return long(v);
  };
  opterr = 0;  // getopt's own messages are two lines; ours below are one
  for (int c; (c = getopt_long(argc, argv, ":h", longopts, nullptr)) != -1;) {
    switch (c) {
      case 'u': o.lcm_url = optarg; break;
      case 's':
        o.scene = optarg;
        if (o.scene != "libero_goal" && o.scene != "droid_kitchen") {  // the scenes Daemon::init knows
          std::fprintf(stderr, "error: --scene %s: unknown scene (known: libero_goal, droid_kitchen)\n", optarg);
          return 2;
        }
        break;
      case 'D': o.scene_dir = optarg; break;
      case 'n': o.envs = int(whole("envs", optarg, 1, 4096)); break;
      case 't': o.threads = int(whole("threads", optarg, 1, 256)); break;
      case 'i': o.sim_id = optarg; break;
      case 'r': o.realtime_hz = num("realtime-hz", optarg, 0, 1000); break;
      case 'c': o.cameras = optarg; break;
      case 'C': o.camera_hz = num("camera-hz", optarg, 0, kMaxControlHz); break;
      case 'S': o.camera_size = int(whole("camera-size", optarg, 16, 2048)); break;
      case 'q': o.jpeg_quality = int(whole("jpeg-quality", optarg, 0, 100)); break;
      case 'I': o.info_hz = num("info-hz", optarg, 0.01, 100); break;
      case 'v': o.verbose = true; break;
      case 'R': o.republish_s = num("republish-s", optarg, 0.05, 3600); break;
      case 'B': o.bench_raw_steps = whole("bench-raw-steps", optarg, 1, 1e9); break;
      case 'P':
        o.bench_replay = optarg;
        if (access(optarg, R_OK) != 0) {
          std::fprintf(stderr, "error: --bench-replay %s: no such readable file\n", optarg);
          return 2;
        }
        break;
      case 'N': o.bench_repeats = int(whole("bench-repeats", optarg, 1, 1000)); break;
      case 'h': usage(argv[0]); return 0;
      case ':':
        std::fprintf(stderr, "error: option '%s' needs a value (see --help)\n", argv[optind - 1]);
        return 2;
      default:
        std::fprintf(stderr, "error: unknown option '%s' (see --help)\n", argv[optind - 1]);
        return 2;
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
  struct sigaction sa {};
  sa.sa_handler = on_signal;  // no SA_RESTART: the main loop's select returns
  sigaction(SIGTERM, &sa, nullptr);
  sigaction(SIGINT, &sa, nullptr);
  Daemon daemon(o, lcm);
  if (!daemon.init()) return 1;
  if (o.bench_raw_steps > 0) return daemon.bench_raw(o.bench_raw_steps);
  if (!o.bench_replay.empty()) return daemon.bench_replay(o.bench_replay, o.bench_repeats);
  return daemon.run();
}
