// zero-client: the lightest LCM policy, for bench/sim_throughput.py: it resets every env of one
// sim, answers each observation that has no queued actions with a zero-action chunk (horizon 10,
// execute 5, gripper open), resets episodes that end, and prints the observations per second it
// received in a window (= the daemon's control steps/s) on stdout.
//
//   build/resteer-sim --envs 8 --threads 2 --sim-id bench &
//   build/zero-client --sim-id bench --envs 8 --window-s 4
//
// A C++ client keeps the client's share of the CPU small (~1 % of a core instead of ~13 % for the
// Python one), so the benchmark measures the daemon rather than its driver.
#include <getopt.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <lcm/lcm-cpp.hpp>
#include <string>

#include "../sim/channels.h"
#include "resteer/action_chunk_t.hpp"
#include "resteer/observation_t.hpp"
#include "resteer/sim_command_t.hpp"

static int64_t now_us() {
  return std::chrono::duration_cast<std::chrono::microseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

static void usage(const char* prog) {
  std::printf(
      "usage: %s [options]\n"
      "  option              default            meaning\n"
      "  --lcm-url URL       (LCM default)      LCM provider\n"
      "  --sim-id ID         bench              sim to drive\n"
      "  --envs N            8                  envs of that sim to reset and drive\n"
      "  --instruction TEXT  put the bowl on the plate   instruction of every episode\n"
      "  --seed-base S       0                  layout seed of env e = S + e (+ 1000 per episode)\n"
      "  --warmup-s S        1                  drive this long before counting\n"
      "  --window-s S        4                  count observations for this long\n",
      prog);
}

struct Client {
  lcm::LCM* lc;
  std::string sim_id, instruction;
  int64_t seed_base = 0, episode = 0;
  long count = 0;
  bool counting = false;
  resteer::action_chunk_t chunk;

  void reset(int env) {
    resteer::sim_command_t c{};
    c.utime = now_us();
    c.sim_id = sim_id;
    c.env_id = env;
    c.request_id = ++episode;
    c.command = resteer::sim_command_t::RESET;
    c.episode_id = episode;
    c.instruction = instruction;
    c.step_limit = 300;
    c.layout_seed = seed_base + env + 1000 * episode;
    c.warmup_steps = 10;
    lc->publish(resteer_channels::SIM_CMD, &c);
  }
  void on_obs(const lcm::ReceiveBuffer*, const std::string&, const resteer::observation_t* o) {
    if (o->sim_id != sim_id) return;
    if (counting) count++;
    if (o->episode_over) return reset(o->env_id);
    if (o->queued_actions != 0) return;
    chunk.utime = now_us();
    chunk.sim_id = o->sim_id;
    chunk.env_id = o->env_id;
    chunk.episode_id = o->episode_id;
    chunk.obs_step = o->step;
    chunk.instruction = o->instruction;
    lc->publish(resteer_channels::ACTION, &chunk);
  }
};

int main(int argc, char** argv) {
  std::string url;
  Client cl;
  cl.sim_id = "bench";
  cl.instruction = "put the bowl on the plate";
  int envs = 8;
  double warmup_s = 1, window_s = 4;
  static option longopts[] = {{"lcm-url", required_argument, 0, 'u'},  {"sim-id", required_argument, 0, 'i'},
                              {"envs", required_argument, 0, 'n'},     {"instruction", required_argument, 0, 'I'},
                              {"seed-base", required_argument, 0, 's'}, {"warmup-s", required_argument, 0, 'w'},
                              {"window-s", required_argument, 0, 'W'}, {"help", no_argument, 0, 'h'},
                              {0, 0, 0, 0}};
  for (int c; (c = getopt_long(argc, argv, "h", longopts, nullptr)) != -1;) {
    switch (c) {
      case 'u': url = optarg; break;
      case 'i': cl.sim_id = optarg; break;
      case 'n': envs = std::atoi(optarg); break;
      case 'I': cl.instruction = optarg; break;
      case 's': cl.seed_base = std::atoll(optarg); break;
      case 'w': warmup_s = std::atof(optarg); break;
      case 'W': window_s = std::atof(optarg); break;
      case 'h': usage(argv[0]); return 0;
      default: usage(argv[0]); return 2;
    }
  }
  if (envs < 1 || window_s <= 0 || warmup_s < 0) {
    std::fprintf(stderr, "error: --envs must be >= 1, --window-s > 0, --warmup-s >= 0\n");
    return 2;
  }
  lcm::LCM lc(url);
  if (!lc.good()) {
    std::fprintf(stderr, "error: cannot open LCM '%s'\n", url.c_str());
    return 1;
  }
  cl.lc = &lc;
  cl.chunk.action_space = resteer::action_chunk_t::EEF_DELTA;
  cl.chunk.horizon = 10;
  cl.chunk.dim = 7;
  cl.chunk.n_execute = 5;
  cl.chunk.actions.assign(10, std::vector<float>(7, 0.0f));
  for (auto& a : cl.chunk.actions) a[6] = -1.0f;  // gripper open
  lc.subscribe(resteer_channels::OBS, &Client::on_obs, &cl)->setQueueCapacity(10000);
  for (int e = 0; e < envs; e++) cl.reset(e);
  auto run_for = [&](double s) {
    const int64_t end = now_us() + int64_t(s * 1e6);
    while (now_us() < end) lc.handleTimeout(10);
  };
  run_for(warmup_s);
  cl.counting = true;
  const int64_t t0 = now_us();
  run_for(window_s);
  const double dt = (now_us() - t0) * 1e-6;
  std::printf("%.1f\n", cl.count / dt);
  return 0;
}
