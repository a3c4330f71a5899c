#include "client/sim/scene.h"

#include <cmath>
#include <cstdio>
#include <cstring>
#include <memory>
#include <sstream>
#include <stdexcept>

namespace stwam::sim {

std::string Vec(std::initializer_list<double> v) {
  std::string out;
  char buf[32];
  for (double x : v) {
    std::snprintf(buf, sizeof(buf), "%.6g", x);
    if (!out.empty()) out += ' ';
    out += buf;
  }
  return out;
}

std::string LookAtXyAxes(const std::array<double, 3>& pos, const std::array<double, 3>& target,
                         const std::array<double, 3>& up) {
  // MuJoCo cameras look along their -z axis with image up = +y: z = -forward, x = up x z, y = z x x.
  mjtNum f[3] = {target[0] - pos[0], target[1] - pos[1], target[2] - pos[2]};
  mju_normalize3(f);
  mjtNum z[3] = {-f[0], -f[1], -f[2]};
  mjtNum u[3] = {up[0], up[1], up[2]};
  mjtNum x[3], y[3];
  mju_cross(x, u, z);
  if (mju_normalize3(x) < 1e-9) throw std::invalid_argument("LookAtXyAxes: up is parallel to the view direction");
  mju_cross(y, z, x);
  return Vec({x[0], x[1], x[2], y[0], y[1], y[2]});
}

namespace {

// The arm, on a 10 cm pedestal: Piper-like proportions (shoulder 0.123 m above the base, upper arm 0.285 m, forearm
// 0.25 m, wrist-to-flange 0.091 m: 0.626 m reach to the flange).
std::string ArmXml() {
  std::ostringstream x;
  x << R"(
    <geom name="pedestal" type="box" pos="0 0 0.05" size="0.08 0.08 0.05" material="mat_dark"/>
    <body name="base" pos="0 0 0.1">
      <geom name="base_geom" type="cylinder" size="0.055 0.03" pos="0 0 0.03" material="mat_dark" class="visual"/>
      <body name="link1" pos="0 0 0.06">
        <inertial pos="0 0 0.03" mass="0.6" diaginertia="0.002 0.002 0.001"/>
        <joint name="j1" axis="0 0 1" range="-2.618 2.618" class="big"/>
        <geom type="cylinder" size="0.045 0.0315" pos="0 0 0.0315" material="mat_arm" class="visual"/>
        <body name="link2" pos="0 0 0.063">
          <inertial pos="0 0 0.14" mass="0.8" diaginertia="0.006 0.006 0.0005"/>
          <joint name="j2" axis="0 1 0" range="0 3.14" class="big"/>
          <geom type="cylinder" size="0.04 0.035" quat="0.7071068 0.7071068 0 0" material="mat_dark" class="visual"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.285" size="0.03" material="mat_arm" class="visual"/>
          <body name="link3" pos="0 0 0.285">
            <inertial pos="0 0 0.03" mass="0.25" diaginertia="0.0004 0.0004 0.0002"/>
            <joint name="j3" axis="0 -1 0" range="-2.967 0" class="big"/>
            <geom type="cylinder" size="0.036 0.032" quat="0.7071068 0.7071068 0 0" material="mat_dark" class="visual"/>
            <geom type="capsule" fromto="0 0 0 0 0 0.06" size="0.027" material="mat_arm" class="visual"/>
            <body name="link4" pos="0 0 0.06">
              <inertial pos="0 0 0.09" mass="0.4" diaginertia="0.0015 0.0015 0.0002"/>
              <joint name="j4" axis="0 0 1" range="-1.745 1.745" class="small"/>
              <geom type="capsule" fromto="0 0 0 0 0 0.19" size="0.024" material="mat_arm" class="visual"/>
              <body name="link5" pos="0 0 0.19">
                <inertial pos="0 0 0.02" mass="0.15" diaginertia="0.0001 0.0001 0.0001"/>
                <joint name="j5" axis="0 1 0" range="-1.22 1.22" class="small"/>
                <geom type="cylinder" size="0.03 0.03" quat="0.7071068 0.7071068 0 0" material="mat_dark" class="visual"/>
                <body name="link6" pos="0 0 0.04">
                  <inertial pos="0 0 0.06" mass="0.3" diaginertia="0.0004 0.0004 0.0002"/>
                  <joint name="j6" axis="0 0 1" range="-2.094 2.094" class="small"/>
                  <geom type="cylinder" size="0.03 0.0255" pos="0 0 0.0255" material="mat_arm" class="visual"/>
                  <geom name="palm" type="box" size="0.02 0.045 0.015" pos="0 0 0.066" material="mat_dark"
                        class="gripper"/>
                  <camera name="wrist" pos="0.075 0 0.045" xyaxes=")"
    << LookAtXyAxes({0.075, 0, 0.045}, {0, 0, 0.22}, {-1, 0, 0}) << R"(" fovy="75"/>
                  <site name="eef" pos="0 0 0.121" quat="0 0 1 0" size="0.004" rgba="1 0 0 1" group="4"/>
                  <body name="finger_left" pos="0 0 0.081">
                    <inertial pos="0 0.005 0.025" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
                    <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.035" class="finger"/>
                    <geom name="finger_left" type="box" size="0.01 0.005 0.025" pos="0 0.005 0.025"
                          material="mat_finger" class="gripper"/>
                  </body>
                  <body name="finger_right" pos="0 0 0.081">
                    <inertial pos="0 -0.005 0.025" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
                    <joint name="finger_right" type="slide" axis="0 1 0" range="-0.035 0" class="finger"/>
                    <geom name="finger_right" type="box" size="0.01 0.005 0.025" pos="0 -0.005 0.025"
                          material="mat_finger" class="gripper"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>)";
  return x.str();
}

const char* kActuators = R"(
  <actuator>
    <position name="a_j1" joint="j1" kp="600" ctrllimited="true" ctrlrange="-2.618 2.618" forcelimited="true" forcerange="-80 80"/>
    <position name="a_j2" joint="j2" kp="600" ctrllimited="true" ctrlrange="0 3.14" forcelimited="true" forcerange="-80 80"/>
    <position name="a_j3" joint="j3" kp="600" ctrllimited="true" ctrlrange="-2.967 0" forcelimited="true" forcerange="-80 80"/>
    <position name="a_j4" joint="j4" kp="150" ctrllimited="true" ctrlrange="-1.745 1.745" forcelimited="true" forcerange="-30 30"/>
    <position name="a_j5" joint="j5" kp="150" ctrllimited="true" ctrlrange="-1.22 1.22" forcelimited="true" forcerange="-30 30"/>
    <position name="a_j6" joint="j6" kp="150" ctrllimited="true" ctrlrange="-2.094 2.094" forcelimited="true" forcerange="-30 30"/>
    <position name="a_finger_left" joint="finger_left" kp="400" ctrllimited="true" ctrlrange="0 0.035" forcelimited="true" forcerange="-12 12"/>
    <position name="a_finger_right" joint="finger_right" kp="400" ctrllimited="true" ctrlrange="-0.035 0" forcelimited="true" forcerange="-12 12"/>
  </actuator>)";

}  // namespace

std::string BuildSceneXml(const std::string& task_xml, const std::string& task_assets, int offwidth, int offheight) {
  std::ostringstream x;
  x << R"(<mujoco model="stwam_piper">
  <compiler angle="radian" autolimits="false"/>
  <option timestep="0.002" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth=")"
    << offwidth << "\" offheight=\"" << offheight << R"("/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <map znear="0.005"/>
  </visual>
  <default>
    <joint type="hinge" limited="true"/>
    <geom contype="1" conaffinity="1" condim="3" friction="0.8 0.005 0.0001"/>
    <default class="big"><joint damping="25" armature="0.15"/></default>
    <default class="small"><joint damping="4" armature="0.03"/></default>
    <default class="finger"><joint damping="3" armature="0.01"/></default>
    <default class="visual"><geom contype="0" conaffinity="0" mass="0"/></default>
    <default class="gripper"><geom condim="4" friction="1.5 0.01 0.0002" mass="0"/></default>
  </default>
  <asset>
    <texture name="tex_sky" type="skybox" builtin="gradient" rgb1="0.55 0.62 0.7" rgb2="0.1 0.1 0.12" width="64" height="64"/>
    <texture name="tex_floor" type="2d" builtin="checker" rgb1="0.36 0.36 0.38" rgb2="0.28 0.28 0.3" width="128" height="128"/>
    <texture name="tex_bg_checker" type="2d" builtin="checker" rgb1="0.9 0.3 0.2" rgb2="0.95 0.85 0.3" width="128" height="128"/>
    <texture name="tex_bg_grad" type="2d" builtin="gradient" rgb1="0.2 0.6 0.3" rgb2="0.05 0.1 0.4" width="128" height="128"/>
    <texture name="tex_bg_noise" type="2d" builtin="flat" mark="random" random="0.3" rgb1="0.5 0.4 0.7" markrgb="0.95 0.95 0.95" width="128" height="128"/>
    <material name="mat_floor" texture="tex_floor" texrepeat="6 6"/>
    <material name="mat_table" rgba="0.62 0.48 0.34 1" specular="0.1"/>
    <material name="mat_wall" rgba="0.72 0.75 0.78 1" specular="0"/>
    <material name="mat_bg_checker" texture="tex_bg_checker" texrepeat="4 4"/>
    <material name="mat_bg_grad" texture="tex_bg_grad"/>
    <material name="mat_bg_noise" texture="tex_bg_noise" texrepeat="2 2"/>
    <material name="mat_arm" rgba="0.85 0.86 0.88 1" specular="0.3" shininess="0.3"/>
    <material name="mat_dark" rgba="0.15 0.15 0.17 1" specular="0.2"/>
    <material name="mat_finger" rgba="0.25 0.25 0.28 1"/>)"
    << task_assets << R"(
  </asset>
  <worldbody>
    <light name="key" directional="true" pos="0.3 0.3 2" dir="-0.2 -0.2 -1" diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1" castshadow="false"/>
    <light name="fill" directional="true" pos="1 -1 1.5" dir="-0.5 0.5 -0.7" diffuse="0.25 0.25 0.25" specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" material="mat_floor" class="visual"/>
    <geom name="wall" type="box" pos="-0.9 0 0.1" size="0.02 2.5 1.2" material="mat_wall" class="visual"/>
    <geom name="table" type="box" pos="0.3 0 -0.025" size="0.5 0.6 0.025" material="mat_table" class="visual"/>
    <!-- Collision surface of the table: a plane (analytic contacts with cylinders, unlike a box). -->
    <geom name="table_plane" type="plane" pos="0 0 0" size="3 3 0.1" rgba="0 0 0 0" friction="0.5 0.005 0.0001"/>
    <geom name="table_leg1" type="box" pos="-0.15 -0.55 -0.4" size="0.025 0.025 0.35" material="mat_dark" class="visual"/>
    <geom name="table_leg2" type="box" pos="-0.15 0.55 -0.4" size="0.025 0.025 0.35" material="mat_dark" class="visual"/>
    <geom name="table_leg3" type="box" pos="0.75 -0.55 -0.4" size="0.025 0.025 0.35" material="mat_dark" class="visual"/>
    <geom name="table_leg4" type="box" pos="0.75 0.55 -0.4" size="0.025 0.025 0.35" material="mat_dark" class="visual"/>
    <geom name="marker_magenta" type="box" pos="0.6 0.12 0.0006" size="0.025 0.025 0.0006" rgba="1 0 1 1" class="visual"/>
    <camera name="front" pos="1.1 0 0.7" xyaxes=")"
    << LookAtXyAxes({1.1, 0, 0.7}, {0.25, 0, 0.12}, {0, 0, 1}) << R"(" fovy="45"/>)" << ArmXml() << task_xml << R"(
  </worldbody>
  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>)"
    << kActuators << "\n</mujoco>\n";
  return x.str();
}

ModelPtr LoadModelFromString(const std::string& xml) {
  // mjVFS is ~2 MB; keep it off the stack.
  auto vfs = std::make_unique<mjVFS>();
  mj_defaultVFS(vfs.get());
  const char* kName = "stwam_scene.xml";
  if (mj_makeEmptyFileVFS(vfs.get(), kName, static_cast<int>(xml.size())) != 0) {
    throw std::runtime_error("LoadModelFromString: cannot create the virtual MJCF file");
  }
  const int idx = mj_findFileVFS(vfs.get(), kName);
  std::memcpy(vfs->filedata[idx], xml.data(), xml.size());
  char error[1024] = "";
  mjModel* m = mj_loadXML(kName, vfs.get(), error, sizeof(error));
  mj_deleteVFS(vfs.get());
  if (!m) throw std::runtime_error(std::string("MuJoCo rejected the scene: ") + error);
  return ModelPtr(m);
}

}  // namespace stwam::sim
