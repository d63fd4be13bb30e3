// The droid_kitchen scene: the paper's real-world DROID kitchen (oven with a hinged door, countertop
// shelf, sink, yellow drawer, white bowl, tea bag) with its 4 tasks; sim/scenes/droid_kitchen.xml.
#pragma once
#include "libero_goal.h"  // Scene, Rng, Task, Placement and the predicate helpers

namespace scene {

inline Scene droid_kitchen(const mjModel* m) {
  Scene s;
  s.name = "droid_kitchen";
  s.objects = {"tea_bag", "white_bowl"};
  s.fixtures = {"drawer_unit", "oven", "sink"};
  s.fixture_joints = {"drawer_joint", "oven_door_joint"};
  // layout: objects +-1.5 cm (x) / +-1 cm (y), fixtures +-1 cm, oven door opened 1.0-1.35 rad
  s.placements = {{"white_bowl", 0.015, 0.01}, {"tea_bag", 0.015, 0.01},
                  {"oven", 0.01, 0.01},        {"drawer_unit", 0.01, 0.01}, {"sink", 0.01, 0.01}};

  Lookup look{m, s};
  look.resolve_lists();
  if (!s.error.empty()) return s;

  const int bowl = look.body("white_bowl"), tea = look.body("tea_bag"), unit = look.body("drawer_unit");
  const int sink = look.body("sink"), r_drawer = look.site("drawer_region"), r_shelf = look.site("shelf_region");
  const int r_sink = look.site("sink_region");
  const int q_door = look.joint_qadr("oven_door_joint"), q_drawer = look.joint_qadr("drawer_joint");
  if (!s.error.empty()) return s;
  const double door_closed_rad = numeric(m, "oven_closed_threshold_rad", 0.1);
  const double drawer_closed_m = numeric(m, "drawer_closed_threshold_m", 0.02);
  const double door_open_min_rad = 1.0, door_open_max_rad = 1.35;

  s.randomize = [=](const mjModel*, mjData* d, Rng& rng) {
    d->qpos[q_door] = rng.uniform(door_open_min_rad, door_open_max_rad);
  };
  auto region_on = [=](int obj, int region, int fixture) {
    return [=](const mjModel* m, const mjData* d) {
      return inside_site(m, d, obj, region) && touching(m, d, obj, fixture);
    };
  };
  // names as the robot bridge derives them ("_".join(instruction.split())), alphabetical
  s.tasks = {
      {"close_the_oven", "close the oven",
       [=](const mjModel*, const mjData* d) { return d->qpos[q_door] < door_closed_rad; }},
      {"put_the_tea_bag_in_the_drawer", "put the tea bag in the drawer",  // in it, and the drawer closed again
       [=](const mjModel* m, const mjData* d) {
         return d->qpos[q_drawer] < drawer_closed_m && inside_site(m, d, tea, r_drawer);
       }},
      {"put_the_white_bowl_in_the_sink", "put the white bowl in the sink", region_on(bowl, r_sink, sink)},
      {"put_the_white_bowl_on_the_shelf", "put the white bowl on the shelf", region_on(bowl, r_shelf, unit)},
  };
  return s;
}

}  // namespace scene
