// The libero_goal scene: object/fixture names, random layouts and the 10 task
// predicates of LIBERO-Goal (relaxed on() threshold 0.1 m as in ReSteer).
#pragma once
#include <mujoco/mujoco.h>
#include <cmath>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

namespace scene {

// Deterministic, platform-independent random numbers (splitmix64).
struct Rng {
  uint64_t s;
  explicit Rng(uint64_t seed) : s(seed * 0x9E3779B97F4A7C15ull + 0x632BE59BD9B4E019ull) {}
  uint64_t next() {
    uint64_t z = (s += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
  }
  double uniform(double lo, double hi) { return lo + (hi - lo) * ((next() >> 11) * 0x1.0p-53); }
};

struct Task {
  std::string name, instruction;
  std::function<bool(const mjModel*, const mjData*)> done;
};

// Layout range of one placeable thing: the nominal xy of the model +/- half widths, m.
struct Placement {
  std::string body;
  double half_x_m, half_y_m;
};

struct Scene {
  std::string name;
  std::vector<std::string> objects, fixtures, fixture_joints;
  std::vector<int> object_body, fixture_body, fixture_joint_qadr;
  std::vector<Task> tasks;
  std::vector<Placement> placements;
  // scene-specific layout draws after the placements (e.g. a door angle); empty for libero_goal
  std::function<void(const mjModel*, mjData*, Rng&)> randomize;
  std::string error;  // set by build() when the model lacks something

  int task_index(const std::string& instruction) const {
    for (size_t i = 0; i < tasks.size(); i++)
      if (tasks[i].instruction == instruction) return int(i);
    return -1;
  }

  // Random layout: objects and fixtures at their nominal xy plus a uniform
  // offset inside their layout box; arm at keyframe "home"; drawers closed.
  void layout(const mjModel* m, mjData* d, uint64_t seed) const {
    int key = mj_name2id(m, mjOBJ_KEY, "home");
    mj_resetDataKeyframe(m, d, key);
    Rng rng(seed);
    for (const auto& p : placements) {
      int b = mj_name2id(m, mjOBJ_BODY, p.body.c_str());
      double dx = rng.uniform(-p.half_x_m, p.half_x_m), dy = rng.uniform(-p.half_y_m, p.half_y_m);
      int mocap = m->body_mocapid[b];
      if (mocap >= 0) {
        d->mocap_pos[3 * mocap + 0] = m->body_pos[3 * b + 0] + dx;
        d->mocap_pos[3 * mocap + 1] = m->body_pos[3 * b + 1] + dy;
      } else {
        int adr = m->jnt_qposadr[m->body_jntadr[b]];
        d->qpos[adr + 0] = m->key_qpos[key * m->nq + adr + 0] + dx;
        d->qpos[adr + 1] = m->key_qpos[key * m->nq + adr + 1] + dy;
      }
    }
    if (randomize) randomize(m, d, rng);
    mj_forward(m, d);
  }
};

inline double numeric(const mjModel* m, const char* name, double fallback) {
  int id = mj_name2id(m, mjOBJ_NUMERIC, name);
  return id >= 0 && m->numeric_size[id] > 0 ? m->numeric_data[m->numeric_adr[id]] : fallback;
}

// Is any contact between a geom of body `a` and a geom of (the subtree rooted at) `b`?
inline bool touching(const mjModel* m, const mjData* d, int a, int b_root) {
  for (int i = 0; i < d->ncon; i++) {
    int b1 = m->geom_bodyid[d->contact[i].geom1], b2 = m->geom_bodyid[d->contact[i].geom2];
    if ((b1 == a && m->body_rootid[b2] == b_root) || (b2 == a && m->body_rootid[b1] == b_root)) return true;
  }
  return false;
}

// Is body a's position inside the box site (site frame, half extents = size)?
inline bool inside_site(const mjModel* m, const mjData* d, int body, int site) {
  const double* p = d->xpos + 3 * body;
  const double* c = d->site_xpos + 3 * site;
  const double* R = d->site_xmat + 9 * site;
  double v[3] = {p[0] - c[0], p[1] - c[1], p[2] - c[2]};
  for (int k = 0; k < 3; k++) {
    double l = R[0 + k] * v[0] + R[3 + k] * v[1] + R[6 + k] * v[2];  // R^T v
    if (std::fabs(l) > m->site_size[3 * site + k]) return false;
  }
  return true;
}

// on(a, b) for two objects: contact, a above b, xy offset below max_xy_m.
inline bool on_object(const mjModel* m, const mjData* d, int a, int b, double max_xy_m) {
  const double *pa = d->xpos + 3 * a, *pb = d->xpos + 3 * b;
  double dx = pa[0] - pb[0], dy = pa[1] - pb[1];
  return pa[2] > pb[2] && std::sqrt(dx * dx + dy * dy) < max_xy_m && touching(m, d, a, m->body_rootid[b]);
}

// Model ids by name for building a Scene: a missing name sets s.error (the first one wins).
struct Lookup {
  const mjModel* m;
  Scene& s;
  int id(mjtObj type, const char* kind, const std::string& n) {
    int i = mj_name2id(m, type, n.c_str());
    if (i < 0 && s.error.empty()) s.error = std::string(kind) + " '" + n + "'";
    return i;
  }
  int body(const std::string& n) { return id(mjOBJ_BODY, "body", n); }
  int site(const std::string& n) { return id(mjOBJ_SITE, "site", n); }
  int joint_qadr(const std::string& n) {
    int i = id(mjOBJ_JOINT, "joint", n);
    return i < 0 ? 0 : m->jnt_qposadr[i];
  }
  // object_body, fixture_body (fixtures must be mocap bodies) and fixture_joint_qadr from the name lists
  void resolve_lists() {
    for (auto& o : s.objects) s.object_body.push_back(body(o));
    for (auto& f : s.fixtures) {
      int b = body(f);
      if (b >= 0 && m->body_mocapid[b] < 0 && s.error.empty()) s.error = "fixture '" + f + "' is not a mocap body";
      s.fixture_body.push_back(b);
    }
    for (auto& j : s.fixture_joints) s.fixture_joint_qadr.push_back(joint_qadr(j));
  }
};

inline Scene libero_goal(const mjModel* m) {
  Scene s;
  s.name = "libero_goal";
  s.objects = {"bowl", "plate", "cream_cheese", "wine_bottle"};
  s.fixtures = {"cabinet", "stove", "wine_rack"};
  s.fixture_joints = {"drawer_top_joint", "drawer_middle_joint", "drawer_bottom_joint", "stove_knob_joint"};
  // layout boxes are 0.02 m x 0.02 m in LIBERO-Goal; nominal xy = box centre
  for (const char* b : {"plate", "bowl", "wine_bottle", "cream_cheese", "cabinet", "stove", "wine_rack"})
    s.placements.push_back({b, 0.01, 0.01});

  Lookup look{m, s};
  auto body = [&](const std::string& n) { return look.body(n); };
  auto site = [&](const std::string& n) { return look.site(n); };
  auto joint_qadr = [&](const std::string& n) { return look.joint_qadr(n); };
  look.resolve_lists();
  if (!s.error.empty()) return s;

  const int bowl = body("bowl"), plate = body("plate"), cheese = body("cream_cheese"), bottle = body("wine_bottle");
  const int cabinet = body("cabinet"), stove = body("stove"), rack = body("wine_rack");
  const int r_top = site("drawer_top_region"), r_cab = site("cabinet_top_region"), r_cook = site("stove_cook_region");
  const int r_rack = site("wine_rack_region"), r_front = site("stove_front_region");
  site("drawer_middle_region");
  site("drawer_bottom_region");
  const int q_top = joint_qadr("drawer_top_joint"), q_mid = joint_qadr("drawer_middle_joint");
  const int q_knob = joint_qadr("stove_knob_joint");
  if (!s.error.empty()) return s;
  const double open_m = numeric(m, "drawer_open_threshold_m", 0.12);
  const double stove_on = numeric(m, "stove_on_threshold", 0.5);
  const double on_xy_m = 0.1;     // ReSteer's relaxed on() threshold (LIBERO: 0.03)
  const double in_bowl_xy_m = 0.06;

  auto region_on = [=](int obj, int region, int fixture) {
    return [=](const mjModel* m, const mjData* d) {
      return inside_site(m, d, obj, region) && touching(m, d, obj, fixture);
    };
  };
  s.tasks = {
      {"open_middle_drawer", "open the middle drawer of the cabinet",
       [=](const mjModel*, const mjData* d) { return d->qpos[q_mid] >= open_m; }},
      {"open_top_drawer_put_bowl_inside", "open the top drawer and put the bowl inside",
       [=](const mjModel* m, const mjData* d) { return d->qpos[q_top] >= open_m && inside_site(m, d, bowl, r_top); }},
      {"push_plate_to_front_of_stove", "push the plate to the front of the stove",
       [=](const mjModel* m, const mjData* d) { return inside_site(m, d, plate, r_front); }},
      {"put_bowl_on_plate", "put the bowl on the plate",
       [=](const mjModel* m, const mjData* d) { return on_object(m, d, bowl, plate, on_xy_m); }},
      {"put_bowl_on_stove", "put the bowl on the stove", region_on(bowl, r_cook, stove)},
      {"put_bowl_on_top_of_cabinet", "put the bowl on top of the cabinet", region_on(bowl, r_cab, cabinet)},
      {"put_cream_cheese_in_bowl", "put the cream cheese in the bowl",
       [=](const mjModel* m, const mjData* d) { return on_object(m, d, cheese, bowl, in_bowl_xy_m); }},
      {"put_wine_bottle_on_rack", "put the wine bottle on the rack", region_on(bottle, r_rack, rack)},
      {"put_wine_bottle_on_top_of_cabinet", "put the wine bottle on top of the cabinet",
       region_on(bottle, r_cab, cabinet)},
      {"turn_on_stove", "turn on the stove",
       [=](const mjModel*, const mjData* d) { return d->qpos[q_knob] >= stove_on; }},
  };
  return s;
}

}  // namespace scene
