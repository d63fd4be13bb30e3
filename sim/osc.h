// Operational-space pose controller (LIBERO / robosuite OSC_POSE, torque mode).
//
// An action a in [-1, 1]^7 sets a goal once per control step:
//   goal_pos = eef_pos + 0.05 m * a[0:3]                 (world frame)
//   goal_rot = Rot(0.5 rad * a[3:6]) * R_eef             (axis-angle, world frame)
//   fingers  = +40 N (close) if a[6] > 0 else -40 N (open)
// and every physics substep computes
//   tau = J^T Lambda (kp e - kd J qdot) + N^T M (kp_null (q_home - q) - kd_null qdot) + bias
// with the full 6x6 operational-space inertia Lambda = (J M^-1 J^T)^+.
#pragma once
#include <mujoco/mujoco.h>
#include <Eigen/Dense>
#include <array>
#include <cmath>
#include <string>
#include <vector>

namespace osc {

constexpr double kPosScaleM = 0.05;     // action unit -> metres
constexpr double kRotScaleRad = 0.5;    // action unit -> radians
constexpr double kFingerForceN = 40.0;  // finger motor force
constexpr double kKp = 150.0;           // task-space stiffness (1/s^2)
constexpr double kKpNull = 10.0;        // posture stiffness in the null space (1/s^2)

using Mat3 = Eigen::Matrix3d;
using Vec3 = Eigen::Vector3d;

// Arm indices resolved once from the model by name.
struct Arm {
  int site = -1;                 // grasp-centre site "eef"
  std::array<int, 7> dof{};      // dof address of joint1..7
  std::array<int, 7> qadr{};     // qpos address of joint1..7
  std::array<int, 7> act{};      // actuator of joint1..7
  std::array<int, 2> finger_act{};
  std::array<int, 2> finger_qadr{};
  std::array<double, 7> q_home{};  // posture target (keyframe "home")

  // Returns "" on success, else what is missing.
  std::string resolve(const mjModel* m) {
    site = mj_name2id(m, mjOBJ_SITE, "eef");
    if (site < 0) return "site 'eef'";
    for (int i = 0; i < 7; i++) {
      std::string j = "joint" + std::to_string(i + 1);
      int jid = mj_name2id(m, mjOBJ_JOINT, j.c_str());
      int aid = mj_name2id(m, mjOBJ_ACTUATOR, ("act_" + j).c_str());
      if (jid < 0) return "joint '" + j + "'";
      if (aid < 0) return "actuator 'act_" + j + "'";
      dof[i] = m->jnt_dofadr[jid];
      qadr[i] = m->jnt_qposadr[jid];
      act[i] = aid;
    }
    const char* fj[2] = {"finger_left", "finger_right"};
    for (int i = 0; i < 2; i++) {
      int jid = mj_name2id(m, mjOBJ_JOINT, fj[i]);
      int aid = mj_name2id(m, mjOBJ_ACTUATOR, (std::string("act_") + fj[i]).c_str());
      if (jid < 0) return std::string("joint '") + fj[i] + "'";
      if (aid < 0) return std::string("actuator 'act_") + fj[i] + "'";
      finger_qadr[i] = m->jnt_qposadr[jid];
      finger_act[i] = aid;
    }
    int key = mj_name2id(m, mjOBJ_KEY, "home");
    if (key < 0) return "keyframe 'home'";
    for (int i = 0; i < 7; i++) q_home[i] = m->key_qpos[key * m->nq + qadr[i]];
    return "";
  }
};

inline Mat3 site_rot(const mjData* d, int site) {
  Mat3 R;
  for (int r = 0; r < 3; r++)
    for (int c = 0; c < 3; c++) R(r, c) = d->site_xmat[9 * site + 3 * r + c];
  return R;
}

// Goal of one control step.
struct Goal {
  Vec3 pos;
  Mat3 rot;
  double finger_ctrl_n = -kFingerForceN;
};

// Goal from the measured pose (kinematics must be current) and a validated action.
inline Goal make_goal(const mjData* d, const Arm& arm, const double* a) {
  Goal g;
  Vec3 p(d->site_xpos + 3 * arm.site);
  g.pos = p + kPosScaleM * Vec3(a[0], a[1], a[2]);
  Vec3 w = kRotScaleRad * Vec3(a[3], a[4], a[5]);
  double angle = w.norm();
  Mat3 dR = angle > 1e-12 ? Mat3(Eigen::AngleAxisd(angle, w / angle)) : Mat3::Identity();
  g.rot = dR * site_rot(d, arm.site);
  g.finger_ctrl_n = a[6] > 0 ? kFingerForceN : -kFingerForceN;
  return g;
}

// robosuite's orientation_error(desired, current)
inline Vec3 orientation_error(const Mat3& desired, const Mat3& current) {
  return 0.5 * (current.col(0).cross(desired.col(0)) + current.col(1).cross(desired.col(1)) +
                current.col(2).cross(desired.col(2)));
}

// Scratch buffers per environment (no allocation in the loop).
struct Scratch {
  std::vector<mjtNum> jacp, jacr;
  void init(const mjModel* m) {
    jacp.assign(3 * m->nv, 0);
    jacr.assign(3 * m->nv, 0);
  }
};

// The arm's 7 x 7 block of the joint-space inertia, read straight from MuJoCo's sparse qM (row i
// holds dof i and then its ancestors, dof_Madr / dof_parentid): the same numbers mj_fullM would
// give, without filling the whole nv x nv matrix every substep.
inline Eigen::Matrix<double, 7, 7> arm_mass(const mjModel* m, const mjData* d, const Arm& arm) {
  Eigen::Matrix<double, 7, 7> M = Eigen::Matrix<double, 7, 7>::Zero();
  for (int i = 0; i < 7; i++) {
    int adr = m->dof_Madr[arm.dof[i]];
    M(i, i) = d->qM[adr];
    for (int j = m->dof_parentid[arm.dof[i]]; j >= 0; j = m->dof_parentid[j]) {
      adr++;
      for (int k = 0; k < 7; k++)
        if (arm.dof[k] == j) M(i, k) = M(k, i) = d->qM[adr];
    }
  }
  return M;
}

// Writes arm torques and finger forces into d->ctrl. Requires mj_step1 (or mj_forward) state.
inline void apply(const mjModel* m, mjData* d, const Arm& arm, const Goal& g, Scratch& s) {
  const int nv = m->nv;
  mj_jacSite(m, d, s.jacp.data(), s.jacr.data(), arm.site);
  Eigen::Matrix<double, 6, 7> J;
  const Eigen::Matrix<double, 7, 7> M = arm_mass(m, d, arm);
  Eigen::Matrix<double, 7, 1> q, qd, bias;
  for (int i = 0; i < 7; i++) {
    int di = arm.dof[i];
    for (int r = 0; r < 3; r++) {
      J(r, i) = s.jacp[r * nv + di];
      J(r + 3, i) = s.jacr[r * nv + di];
    }
    q(i) = d->qpos[arm.qadr[i]];
    qd(i) = d->qvel[di];
    bias(i) = d->qfrc_bias[di];
  }
  Eigen::Matrix<double, 7, 7> Minv = M.ldlt().solve(Eigen::Matrix<double, 7, 7>::Identity());
  Eigen::Matrix<double, 6, 6> lam_inv = J * Minv * J.transpose();
  // pseudo-inverse through the symmetric eigen-decomposition (robust near singularities)
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix<double, 6, 6>> es(lam_inv);
  Eigen::Matrix<double, 6, 1> ev = es.eigenvalues();
  for (int i = 0; i < 6; i++) ev(i) = ev(i) > 1e-6 ? 1.0 / ev(i) : 0.0;
  Eigen::Matrix<double, 6, 6> lam = es.eigenvectors() * ev.asDiagonal() * es.eigenvectors().transpose();

  Vec3 p(d->site_xpos + 3 * arm.site);
  Eigen::Matrix<double, 6, 1> err, vel = J * qd;
  err.head<3>() = g.pos - p;
  err.tail<3>() = orientation_error(g.rot, site_rot(d, arm.site));
  const double kd = 2.0 * std::sqrt(kKp);
  Eigen::Matrix<double, 6, 1> F = lam * (kKp * err - kd * vel);

  Eigen::Matrix<double, 7, 1> qh;
  for (int i = 0; i < 7; i++) qh(i) = arm.q_home[i];
  Eigen::Matrix<double, 7, 6> Jbar = Minv * J.transpose() * lam;
  Eigen::Matrix<double, 7, 7> N = Eigen::Matrix<double, 7, 7>::Identity() - J.transpose() * Jbar.transpose();
  Eigen::Matrix<double, 7, 1> tau_null = M * (kKpNull * (qh - q) - 2.0 * std::sqrt(kKpNull) * qd);
  Eigen::Matrix<double, 7, 1> tau = J.transpose() * F + N.transpose() * tau_null + bias;

  for (int i = 0; i < 7; i++) {
    int a = arm.act[i];
    double t = tau(i);
    if (m->actuator_ctrllimited[a]) {
      double lo = m->actuator_ctrlrange[2 * a], hi = m->actuator_ctrlrange[2 * a + 1];
      t = t < lo ? lo : (t > hi ? hi : t);
    }
    d->ctrl[a] = t;
  }
  for (int f = 0; f < 2; f++) d->ctrl[arm.finger_act[f]] = g.finger_ctrl_n;
}

}  // namespace osc
