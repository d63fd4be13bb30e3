// resteer-sim's LCM protocol (docs/messages.md): commands, action chunks and instructions in;
// observations, images, events and the heartbeat out. Handlers run on the main thread (or,
// for after_step and publishing, on the worker stepping the env) under the env's mutex.
#include "daemon.h"

void Daemon::after_step(Env& e) {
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

void Daemon::republish_waiting() {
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

void Daemon::start_running(Env& e, int8_t type, const std::string& msg) {
  e.status = sim_info_t::ENV_RUNNING;
  e.last_action = Action{};
  e.queue.clear();
  e.stalled = false;
  event(e, type, msg, e.request_id);
  apply_pending(e);
  update_success(e);
  publish_obs(e, false);
}

void Daemon::apply_pending(Env& e) {
  for (size_t i = 0; i < e.pending.size();) {
    if (e.pending[i].at_step <= e.step) {
      switch_instruction(e, e.pending[i].text, e.pending[i].task, e.pending[i].keep_queue);
      e.pending.erase(e.pending.begin() + i);
    } else {
      i++;
    }
  }
}

// keep_queue (FINISH_CHUNK) changes only what happens to the queue: the instruction, instruction_step
// and the success bookkeeping switch here either way. A chunk answering an observation published
// before the switch is then never queued by on_action: it carries the old instruction (not the one in
// force), or, if the new text equals the old, it answers a step < instruction_step (lock-step: not the
// current step; real time: no skip before instruction_step) -- except an answer to the step re-published
// by a "now" switch to the same text, whose state and instruction are identical. A kept queue also
// refuses every chunk until it has run out; the next observation with an empty queue carries the new
// instruction, so the policy's next chunk is conditioned on it.
void Daemon::switch_instruction(Env& e, const std::string& text, int task, bool keep_queue) {
  e.instruction = text;
  e.task = task;
  e.instruction_step = e.step;
  const size_t kept = keep_queue ? e.queue.size() : 0;
  if (!keep_queue) e.queue.clear();
  std::fill(e.first_success.begin(), e.first_success.end(), -1);
  event(e, event_t::INSTRUCTION_APPLIED,
        "instruction now '" + text + "'" +
            (keep_queue ? ", finishing " + std::to_string(kept) + " queued actions" : std::string()));
}

void Daemon::update_success(Env& e) {
  for (size_t t = 0; t < e.success_now.size(); t++)
    if (e.success_now[t] && e.first_success[t] < 0 && e.step > e.instruction_step) e.first_success[t] = e.step;
}

void Daemon::end_episode(Env& e, int8_t reason) {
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
  lcm_.publish(resteer_channels::EVENT, &ev);
  e.status = reason == event_t::END_CLOSED ? sim_info_t::ENV_IDLE : sim_info_t::ENV_DONE;
  e.queue.clear();
  e.pending.clear();
}

void Daemon::fill_state(const mjData* d, resteer::physics_state_t& s) {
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

void Daemon::publish_obs(Env& e, bool over, bool fresh) {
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
  lcm_.publish(resteer_channels::OBS, &o);
  if (!fresh) return;
  steps_total_++;
  if (std::this_thread::get_id() != main_tid_)  // GL context lives on the main thread
    e.render_due = renderer_.ready;
  else
    publish_images(e);
}

void Daemon::publish_images(Env& e) {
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
    std::string ch = resteer_channels::IMAGE_PREFIX + c.first;
    for (auto& ch_c : ch) ch_c = char(toupper(ch_c));
    lcm_.publish(ch, &img);
  }
}

event_t Daemon::make_event(const Env& e, int8_t type, const std::string& msg, int64_t request_id) {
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

void Daemon::event(const Env& e, int8_t type, const std::string& msg, int64_t request_id) {
  event_t ev = make_event(e, type, msg, request_id);
  lcm_.publish(resteer_channels::EVENT, &ev);
}

void Daemon::error_event(const Env& e, const std::string& msg) {
  std::fprintf(stderr, "resteer-sim: error: %s\n", msg.c_str());
  event(e, event_t::ERROR, msg);
}

void Daemon::reject(const std::string& channel, int env_id, int64_t request_id, const std::string& why) {
  rejected_++;
  if (rejected_ <= kRejectLinesFirst || rejected_ % kRejectLinesEvery == 0)
    std::fprintf(stderr, "resteer-sim: rejected %s: %s%s\n", channel.c_str(), why.c_str(),
                 rejected_ == kRejectLinesFirst ? " (further rejections: one line per 1000)"
                 : rejected_ > kRejectLinesFirst ? (" (" + std::to_string(rejected_) + " so far)").c_str() : "");
  if (env_id < 0 && request_id < 0) {
    const int64_t t = now_us();
    if (t - reject_window_us_ >= 1000000) {
      reject_window_us_ = t;
      reject_events_in_window_ = 0;
    }
    if (++reject_events_in_window_ > kRejectEventsPerS) return;
  }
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
bool Daemon::decode(const lcm::ReceiveBuffer* rb, const std::string& ch, T& msg, const char* type) {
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

bool Daemon::env_ok(const std::string& ch, int env_id, int64_t req) {
  if (env_id >= 0 && env_id < int(envs_.size())) return true;
  reject(ch, env_id, req,
         "no env " + std::to_string(env_id) + " (this sim has envs 0-" + std::to_string(envs_.size() - 1) + ")");
  return false;
}

bool Daemon::valid_task(const std::string& ch, const std::string& text, int env_id, int64_t req, int& task) {
  task = scene_.task_index(text);
  if (task >= 0) return true;
  reject(ch, env_id, req, "unknown instruction '" + text + "' for scene " + scene_.name);
  return false;
}

void Daemon::on_command(const lcm::ReceiveBuffer* rb, const std::string& ch) {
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
  restore(d, s);
  e.bad_qacc = d->warning[mjWARN_BADQACC].number;
  for (size_t t = 0; t < scene_.tasks.size(); t++) e.success_now[t] = scene_.tasks[t].done(m_, d);
  e.seed = -1;
  e.step = c.step;
  begin(e, c, task, stop);
  e.gripper_cmd = d->ctrl[arm_.finger_act[0]] > 0 ? 1.0 : -1.0;
  start_running(e, event_t::STATE_SET, "state set at step " + std::to_string(c.step));
}

void Daemon::restore(mjData* d, const resteer::physics_state_t& s) {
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
  // mj_forward refines qacc_warmstart, and MuJoCo 2.2's kinematics re-normalizes the quaternions in
  // qpos in place (a last-bit change): the saved values are the ones the next step must see
  std::copy(s.qacc_warmstart.begin(), s.qacc_warmstart.end(), d->qacc_warmstart);
  std::copy(s.qpos.begin(), s.qpos.end(), d->qpos);
}

void Daemon::begin(Env& e, const sim_command_t& c, int task, int stop) {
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

void Daemon::on_action(const lcm::ReceiveBuffer* rb, const std::string& ch) {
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

void Daemon::on_instruction(const lcm::ReceiveBuffer* rb, const std::string& ch) {
  resteer::instruction_t in;
  if (!decode(rb, ch, in, "instruction_t")) return;
  resteer::instruction2_t in2;  // instruction_t is instruction2_t with DROP_QUEUE
  in2.utime = in.utime;
  in2.sim_id = in.sim_id;
  in2.env_id = in.env_id;
  in2.episode_id = in.episode_id;
  in2.text = in.text;
  in2.apply_at_step = in.apply_at_step;
  in2.source = in.source;
  in2.queue_at_switch = resteer::instruction2_t::DROP_QUEUE;
  instruct(ch, in2);
}

void Daemon::on_instruction2(const lcm::ReceiveBuffer* rb, const std::string& ch) {
  resteer::instruction2_t in;
  if (!decode(rb, ch, in, "instruction2_t")) return;
  instruct(ch, in);
}

void Daemon::instruct(const std::string& ch, const resteer::instruction2_t& in) {
  if (!in.sim_id.empty() && in.sim_id != o_.sim_id) return;
  if (in.env_id != -1 && !env_ok(ch, in.env_id, -1)) return;
  int task = -1;
  if (!valid_task(ch, in.text, in.env_id, -1, task)) return;
  if (in.apply_at_step < -1) {
    reject(ch, in.env_id, -1, "apply_at_step must be >= -1, got " + std::to_string(in.apply_at_step));
    return;
  }
  if (in.queue_at_switch != resteer::instruction2_t::DROP_QUEUE &&
      in.queue_at_switch != resteer::instruction2_t::FINISH_CHUNK) {
    reject(ch, in.env_id, -1,
           "queue_at_switch must be 0 (DROP_QUEUE) or 1 (FINISH_CHUNK), got " + std::to_string(in.queue_at_switch));
    return;
  }
  const bool keep = in.queue_at_switch == resteer::instruction2_t::FINISH_CHUNK;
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
    if (e.pending.size() >= kMaxPending && !(e.status == sim_info_t::ENV_RUNNING && (at == -1 || at == e.step))) {
      reject(ch, e.id, -1, "env " + std::to_string(e.id) + " already has " + std::to_string(kMaxPending) +
                               " pending instructions");
      continue;
    }
    if (e.status == sim_info_t::ENV_WARMUP) {  // the queue is empty at step 0: both modes are the same
      e.pending.push_back({in.text, task, at < 0 ? 0 : at, keep});
    } else if (at == -1 || at == e.step) {  // now: switch, drop (or keep) the queue, re-publish this step
      switch_instruction(e, in.text, task, keep);
      update_success(e);
      publish_obs(e, false);
    } else if (at < e.step) {
      reject(ch, e.id, -1,
             "apply_at_step " + std::to_string(at) + " already passed (env at step " + std::to_string(e.step) + ")");
    } else {
      e.pending.push_back({in.text, task, at, keep});
    }
  }
}

void Daemon::publish_info() {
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
  lcm_.publish(resteer_channels::SIM_INFO, &s);
}
