// Tasks of the simulator: scene objects, seeded initial-state randomisation, the language
// instruction, the success test, and a scripted expert that uses privileged state.
//
//   pick_place   "put the red cube on the blue plate": cube (4 cm, random pose) and plate (r 6 cm)
//                at least 12 cm apart. Success: cube resting on the plate (centre within 4.5 cm of
//                the plate's axis, bottom within 1.5 cm of its top) and the gripper open (> 5 cm).
//                Milestones: lifted (cube centre 2.5 cm above its resting height), over_plate (lifted and
//                within 4.5 cm of the plate's axis).
//   push         "push the green puck onto the yellow target": puck (r 2.5 cm) and target disc 8-15 cm
//                apart. Success: puck centre within 3 cm of the target centre. Milestones: moved (1 cm
//                from its start), halfway (half its starting distance to the target left).
//   open_drawer  "open the drawer": a cabinet at a random place, drawer on a slide with a bar
//                handle. Success: drawer pulled out >= 10 cm. Milestones: moved (2 cm beyond its
//                start), half_open (5 cm out).
#pragma once

#include <array>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "client/sim/env.h"

namespace stwam::sim {

class Expert {
 public:
  virtual ~Expert() = default;
  // The next 7-D eef-delta action for the env's current state (env in ActionMode::kEefDelta).
  virtual std::array<float, kActionDim> Act(const SimEnv& env) = 0;
};

class Task {
 public:
  virtual ~Task() = default;
  virtual std::string name() const = 0;
  virtual std::string ObjectsXml() const = 0;  // Bodies inside <worldbody>.
  virtual std::string AssetsXml() const { return ""; }
  // Called once after the scene compiled: look up ids.
  virtual void Bind(const mjModel* m) = 0;
  // After mj_resetData: place the objects from `rng` (static bodies through m->body_pos) and
  // return the instruction.
  virtual std::string Randomize(std::mt19937_64& rng, mjModel* m, mjData* d) = 0;
  virtual bool Success(const mjModel* m, const mjData* d) const = 0;
  // The task's milestones, steps on the way to success named for reading failures, in their usual order.
  virtual std::vector<std::string> MilestoneNames() const = 0;
  // Which milestones hold in the current state, in MilestoneNames' order. Valid after Randomize.
  virtual std::vector<bool> Milestones(const mjModel* m, const mjData* d) const = 0;
  // Geoms whose colour the object_color shift changes.
  virtual std::vector<int> ObjectGeoms(const mjModel* m) const = 0;
  // A fresh scripted expert for one episode.
  virtual std::unique_ptr<Expert> MakeExpert() const = 0;
};

std::vector<std::string> TaskNames();  // pick_place, push, open_drawer
// Throws std::invalid_argument naming the known tasks.
std::unique_ptr<Task> MakeTask(const std::string& name);

}  // namespace stwam::sim
