// DROID joint-velocity control (droid_kitchen): an action a in [-1, 1]^8 sets, once per control
// step of period T (1/15 s), a joint-space ramp from the measured q0:
//   q_des(t) = q0 + 0.2 rad * a[0:7] * t / T,   qd_des = 0.2 rad * a[0:7] / T,   0 <= t <= T
// (so the target of the step is q0 + 0.2 a, as DROID's RobotEnv turns velocities into joint deltas)
// tracked by a gravity-compensated, inertia-scaled PD every physics substep:
//   tau = M (kp (q_des - q) + kd (qd_des - qd)) + bias,   clipped to the actuators' torque limits,
// and a[7] is the absolute gripper position (0 open .. 1 closed): each finger is driven toward
// its opening (1 - g) x 0.04 m by a P controller saturating at the 40 N finger force (the target
// lies 5 mm past either end of the stroke, so a full open/close command pushes with 25 N).
#pragma once
#include <mujoco/mujoco.h>
#include <Eigen/Dense>
#include <array>

#include "osc.h"  // Arm (indices), arm_mass, kFingerForceN

namespace jv {

constexpr double kDeltaPerStepRad = 0.2;    // action 1.0 = 0.2 rad per control step (DROID)
constexpr double kOmegaRadS = 40.0;         // PD bandwidth (critically damped), rad/s
constexpr double kFingerStrokeM = 0.04;     // per finger, 0 closed .. 0.04 open
constexpr double kFingerOvershootM = 0.005; // target past the stroke ends (holding force)
constexpr double kFingerKpNPerM = 5000.0;   // finger position gain; saturates at osc::kFingerForceN

struct Goal {
  std::array<double, 7> q0{}, dq{};  // measured joints at the step start, commanded delta (rad)
  double finger_target_m = kFingerStrokeM + kFingerOvershootM;
};

// Goal from the measured joints and a validated action (8 values).
inline Goal make_goal(const mjData* d, const osc::Arm& arm, const double* a) {
  Goal g;
  for (int i = 0; i < 7; i++) {
    g.q0[i] = d->qpos[arm.qadr[i]];
    g.dq[i] = kDeltaPerStepRad * a[i];
  }
  double grip = a[7] < 0 ? 0.0 : (a[7] > 1 ? 1.0 : a[7]);
  g.finger_target_m = (1.0 - grip) * (kFingerStrokeM + 2 * kFingerOvershootM) - kFingerOvershootM;
  return g;
}

// Writes arm torques and finger forces into d->ctrl for substep `s` (0-based) of `n`, period T = n dt.
// Requires mj_step1 (or mj_forward) state.
inline void apply(const mjModel* m, mjData* d, const osc::Arm& arm, const Goal& g, int s, int n) {
  const double period_s = n * m->opt.timestep, frac = double(s + 1) / n;
  const Eigen::Matrix<double, 7, 7> M = osc::arm_mass(m, d, arm);
  Eigen::Matrix<double, 7, 1> acc;
  const double kp = kOmegaRadS * kOmegaRadS, kd = 2.0 * kOmegaRadS;
  for (int i = 0; i < 7; i++) {
    int di = arm.dof[i];
    double q_des = g.q0[i] + g.dq[i] * frac, qd_des = g.dq[i] / period_s;
    acc(i) = kp * (q_des - d->qpos[arm.qadr[i]]) + kd * (qd_des - d->qvel[di]);
  }
  Eigen::Matrix<double, 7, 1> tau = M * acc;
  for (int i = 0; i < 7; i++) {
    int a = arm.act[i];
    double t = tau(i) + d->qfrc_bias[arm.dof[i]];
    if (m->actuator_ctrllimited[a]) {
      double lo = m->actuator_ctrlrange[2 * a], hi = m->actuator_ctrlrange[2 * a + 1];
      t = t < lo ? lo : (t > hi ? hi : t);
    }
    d->ctrl[a] = t;
  }
  for (int f = 0; f < 2; f++) {  // motor gear -1: positive force closes
    double force = kFingerKpNPerM * (d->qpos[arm.finger_qadr[f]] - g.finger_target_m);
    double lim = osc::kFingerForceN;
    d->ctrl[arm.finger_act[f]] = force < -lim ? -lim : (force > lim ? lim : force);
  }
}

}  // namespace jv
