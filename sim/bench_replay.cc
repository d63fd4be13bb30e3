// --bench-replay LOG: the physics of logged rollouts, replayed on their own states.
//
//   build/resteer-sim --lcm-url memq:// --bench-replay /tmp/rollouts.lcmlog --bench-repeats 5
//
// Every pair of consecutive observations of one episode in the log (step t, then t + 1) gives a
// fixed state S_t and the action that was executed from it (observation t + 1's last_action).
// For each pair the state is restored exactly and the control step is run twice:
//   full: the daemon's own control step (controller + mj_step1/mj_step2, as in a rollout); the
//         result is compared with the logged S_t+1 (0 = the log reproduces bit for bit);
//   raw:  bare mj_step with the controls the full pass produced, substep by substep (the same
//         trajectory without the controller: the physics ceiling on these states).
// CPU time of this thread, full and raw alternating pair by pair (this VM drifts), median over
// --bench-repeats passes over all pairs; then one pass with MuJoCo's stage timers. Scene variants
// (solver, contacts) load with --scene-dir, on the same log.
#include <algorithm>
#include <map>
#include <tuple>

#include "daemon.h"

namespace {
mjtNum wall_clock_us() {
  return std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

struct Pair {
  resteer::physics_state_t s0, s1;
  Action a{};
  int64_t episode;
  int step;  // of s1
};

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}
}  // namespace

int Daemon::bench_replay(const std::string& path, int repeats) {
  if (joint_space()) return fail("--bench-replay: only EEF_DELTA scenes (observations log 7-D actions)"), 1;
  lcm::LogFile log(path, "r");
  if (!log.good()) return fail("--bench-replay: cannot read LCM log '" + path + "'"), 1;
  std::vector<Pair> pairs;
  std::map<std::tuple<std::string, int, int64_t>, resteer::observation_t> last;
  long n_obs = 0, n_bad = 0, n_other = 0;
  while (const lcm::LogEvent* ev = log.readNextEvent()) {
    if (ev->channel != resteer_channels::OBS) continue;
    resteer::observation_t o;
    if (o.decode(ev->data, 0, ev->datalen) != ev->datalen) {
      n_bad++;
      continue;
    }
    const auto& s = o.state;
    if (o.scene != o_.scene || s.nq != m_->nq || s.nv != m_->nv || s.nu != m_->nu || s.na != m_->na ||
        s.nmocap != m_->nmocap) {
      n_other++;
      continue;
    }
    n_obs++;
    auto key = std::make_tuple(o.sim_id, o.env_id, o.episode_id);
    auto it = last.find(key);
    if (it != last.end() && o.step == it->second.step + 1 && !it->second.episode_over) {
      Pair p{it->second.state, s, {}, o.episode_id, o.step};
      std::copy(o.last_action, o.last_action + 7, p.a.begin());
      pairs.push_back(std::move(p));
    }
    last[key] = std::move(o);
  }
  if (n_bad || n_other)
    std::fprintf(stderr, "resteer-sim: bench-replay: skipped %ld undecodable and %ld other-scene observations\n",
                 n_bad, n_other);
  if (pairs.empty()) return fail("--bench-replay: no consecutive observation pairs of scene " + o_.scene + " in '" +
                                 path + "'"), 1;

  Env& e = envs_[0];
  mjData* d = e.d;
  const int nu = m_->nu, S = ctl_.substeps;
  std::vector<double> ctrl(pairs.size() * S * nu);
  double max_dq = 0, max_dv = 0;
  long raw_mismatch = 0, exact = 0, ncon = 0, nefc = 0, solver_iter = 0;
  std::vector<double> q_full(m_->nq);
  auto raw_step = [&](size_t i) {  // bare mj_step with the controls the controller produced
    const double* c = &ctrl[i * S * nu];
    for (int s = 0; s < S; s++) {
      std::copy(c + s * nu, c + (s + 1) * nu, d->ctrl);
      mj_step(m_, d);
    }
  };
  // untimed: does each logged step reproduce, and do the recorded controls give the same state?
  for (size_t i = 0; i < pairs.size(); i++) {
    restore(d, pairs[i].s0);
    control_step(e, pairs[i].a, &ctrl[i * S * nu]);
    std::copy(d->qpos, d->qpos + m_->nq, q_full.begin());
    mj_kinematics(m_, d);  // as after every control step of a rollout (it re-normalizes quaternions)
    mj_collision(m_, d);
    double dq = 0, dv = 0;
    for (int k = 0; k < m_->nq; k++) dq = std::max(dq, std::fabs(d->qpos[k] - pairs[i].s1.qpos[k]));
    for (int k = 0; k < m_->nv; k++) dv = std::max(dv, std::fabs(d->qvel[k] - pairs[i].s1.qvel[k]));
    exact += dq == 0 && dv == 0;
    if ((dq > 0 || dv > 0) && o_.verbose)
      std::fprintf(stderr, "pair episode %lld step %d: %.3g\n", (long long)pairs[i].episode, pairs[i].step,
                   std::max(dq, dv));
    max_dq = std::max(max_dq, dq);
    max_dv = std::max(max_dv, dv);
    restore(d, pairs[i].s0);
    raw_step(i);
    raw_mismatch += !std::equal(q_full.begin(), q_full.end(), d->qpos);
    ncon += d->ncon;
    nefc += d->nefc;
    solver_iter += d->solver_iter;
  }
  // timed: full and raw alternate pair by pair, so this VM's drift hits both alike
  std::vector<double> full_us, raw_us;
  for (int r = 0; r < repeats; r++) {
    int64_t ns_full = 0, ns_raw = 0;
    for (size_t i = 0; i < pairs.size(); i++) {
      restore(d, pairs[i].s0);
      int64_t t0 = thread_cpu_ns();
      control_step(e, pairs[i].a);
      ns_full += thread_cpu_ns() - t0;
      restore(d, pairs[i].s0);
      t0 = thread_cpu_ns();
      raw_step(i);
      ns_raw += thread_cpu_ns() - t0;
    }
    full_us.push_back(ns_full * 1e-3 / pairs.size());
    raw_us.push_back(ns_raw * 1e-3 / pairs.size());
  }
  // one pass with MuJoCo's stage timers (they cost a little, so not in the timed passes)
  double stage[mjNTIMER] = {0};
  mjcb_time = wall_clock_us;
  for (size_t i = 0; i < pairs.size(); i++) {
    restore(d, pairs[i].s0);
    for (int k = 0; k < mjNTIMER; k++) d->timer[k].duration = 0;
    raw_step(i);
    for (int k = 0; k < mjNTIMER; k++) stage[k] += d->timer[k].duration;
  }
  mjcb_time = nullptr;
  const double fm = median(full_us), rm = median(raw_us);
  std::printf("pairs %zu\nobservations %ld\nrepeats %d\nsubsteps %d\n", pairs.size(), n_obs, repeats, S);
  std::printf("full_us_per_control_step %.2f\nraw_us_per_control_step %.2f\ncontroller_fraction %.4f\n", fm, rm,
              (fm - rm) / fm);
  std::printf("max_abs_dqpos_vs_log %.3g\nmax_abs_dqvel_vs_log %.3g\npairs_reproduced_exactly %ld\n", max_dq,
              max_dv, exact);
  std::printf("raw_mismatch_pairs %ld\n", raw_mismatch);
  std::printf("mean_ncon %.2f\nmean_nefc %.2f\nmean_solver_iterations %.2f\n", double(ncon) / pairs.size(),
              double(nefc) / pairs.size(), double(solver_iter) / pairs.size());
  const std::pair<const char*, int> stages[] = {
      {"kinematics", mjTIMER_POS_KINEMATICS}, {"inertia", mjTIMER_POS_INERTIA}, {"collision", mjTIMER_POS_COLLISION},
      {"make_constraints", mjTIMER_POS_MAKE}, {"project_constraints", mjTIMER_POS_PROJECT},
      {"velocity", mjTIMER_VELOCITY},         {"actuation", mjTIMER_ACTUATION},
      {"acceleration", mjTIMER_ACCELERATION}, {"solver", mjTIMER_CONSTRAINT}};
  double step = stage[mjTIMER_STEP], named = 0;
  for (auto& [name, k] : stages) {
    std::printf("stage_%s_fraction %.4f\n", name, stage[k] / step);
    named += stage[k];
  }
  std::printf("stage_other_fraction %.4f\n", (step - named) / step);
  return 0;
}
