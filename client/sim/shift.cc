#include "client/sim/shift.h"

#include <algorithm>
#include <cmath>
#include <random>
#include <stdexcept>

namespace stwam::sim {

namespace {

uint64_t Mix(uint64_t a, uint64_t b) {
  uint64_t x = a * 0x9E3779B97F4A7C15ull ^ (b + 0x7F4A7C159E3779B9ull + (a << 6) + (a >> 2));
  x ^= x >> 31;
  x *= 0xBF58476D1CE4E5B9ull;
  x ^= x >> 27;
  return x;
}

double U(std::mt19937_64& rng, double lo, double hi) { return std::uniform_real_distribution<double>(lo, hi)(rng); }

void Blend(float* rgb, double s, std::mt19937_64& rng) {
  for (int i = 0; i < 3; ++i) rgb[i] = static_cast<float>((1 - s) * rgb[i] + s * U(rng, 0, 1));
}

bool Has(ShiftType t, ShiftType want) { return t == want || t == ShiftType::kCompound; }

int Named(const mjModel* m, mjtObj type, const char* name) { return mj_name2id(m, type, name); }

}  // namespace

std::vector<std::string> ShiftNames() {
  return {"none", "background", "lighting", "object_color", "camera", "noise", "compound"};
}

std::string ShiftName(ShiftType type) { return ShiftNames()[static_cast<size_t>(type)]; }

ShiftType ParseShift(const std::string& name) {
  const auto names = ShiftNames();
  for (size_t i = 0; i < names.size(); ++i) {
    if (names[i] == name) return static_cast<ShiftType>(i);
  }
  std::string known;
  for (const auto& n : names) known += (known.empty() ? "" : ", ") + n;
  throw std::invalid_argument("unknown shift '" + name + "' (known: " + known + ")");
}

VisualShifter::VisualShifter(const mjModel* m, std::vector<int> object_geoms, const ShiftOptions& options)
    : options_(options), object_geoms_(std::move(object_geoms)) {
  if (!(options.strength >= 0 && options.strength <= 1)) {
    throw std::invalid_argument("shift_strength " + std::to_string(options.strength) + " is not in [0, 1]");
  }
  geom_rgba_.assign(m->geom_rgba, m->geom_rgba + 4 * m->ngeom);
  mat_rgba_.assign(m->mat_rgba, m->mat_rgba + 4 * m->nmat);
  geom_matid_.assign(m->geom_matid, m->geom_matid + m->ngeom);
  light_diffuse_.assign(m->light_diffuse, m->light_diffuse + 3 * m->nlight);
  light_ambient_.assign(m->light_ambient, m->light_ambient + 3 * m->nlight);
  light_dir_.assign(m->light_dir, m->light_dir + 3 * m->nlight);
  cam_pos_.assign(m->cam_pos, m->cam_pos + 3 * m->ncam);
  cam_quat_.assign(m->cam_quat, m->cam_quat + 4 * m->ncam);
  cam_fovy_.assign(m->cam_fovy, m->cam_fovy + m->ncam);
  for (int i = 0; i < 3; ++i) {
    head_ambient_[i] = m->vis.headlight.ambient[i];
    head_diffuse_[i] = m->vis.headlight.diffuse[i];
  }
}

void VisualShifter::Apply(uint64_t episode_seed, mjModel* m, mjData* d) {
  episode_seed_ = episode_seed;
  std::copy(geom_rgba_.begin(), geom_rgba_.end(), m->geom_rgba);
  std::copy(mat_rgba_.begin(), mat_rgba_.end(), m->mat_rgba);
  std::copy(geom_matid_.begin(), geom_matid_.end(), m->geom_matid);
  std::copy(light_diffuse_.begin(), light_diffuse_.end(), m->light_diffuse);
  std::copy(light_ambient_.begin(), light_ambient_.end(), m->light_ambient);
  std::copy(light_dir_.begin(), light_dir_.end(), m->light_dir);
  std::copy(cam_pos_.begin(), cam_pos_.end(), m->cam_pos);
  std::copy(cam_quat_.begin(), cam_quat_.end(), m->cam_quat);
  std::copy(cam_fovy_.begin(), cam_fovy_.end(), m->cam_fovy);
  for (int i = 0; i < 3; ++i) {
    m->vis.headlight.ambient[i] = head_ambient_[i];
    m->vis.headlight.diffuse[i] = head_diffuse_[i];
  }
  const ShiftType t = options_.type;
  const double s = options_.strength;
  if (t != ShiftType::kNone && s > 0) {
    std::mt19937_64 rng(Mix(options_.seed, episode_seed));
    if (Has(t, ShiftType::kBackground)) {
      const int alt[3] = {Named(m, mjOBJ_MATERIAL, "mat_bg_checker"), Named(m, mjOBJ_MATERIAL, "mat_bg_grad"),
                          Named(m, mjOBJ_MATERIAL, "mat_bg_noise")};
      for (const char* name : {"table", "wall", "floor"}) {
        const int g = Named(m, mjOBJ_GEOM, name);
        if (g < 0) continue;
        if (U(rng, 0, 1) < s) m->geom_matid[g] = alt[std::uniform_int_distribution<int>(0, 2)(rng)];
        const int mat = m->geom_matid[g];
        if (mat >= 0) {
          // Materials of the background are private to it (alternates included).
          Blend(m->mat_rgba + 4 * mat, s, rng);
        } else {
          Blend(m->geom_rgba + 4 * g, s, rng);
        }
      }
    }
    if (Has(t, ShiftType::kLighting)) {
      for (int l = 0; l < m->nlight; ++l) {
        const double gain = U(rng, 1 - 0.7 * s, 1 + 0.7 * s);
        float* dif = m->light_diffuse + 3 * l;
        float tint[3] = {dif[0], dif[1], dif[2]};
        Blend(tint, 0.5 * s, rng);
        for (int i = 0; i < 3; ++i) dif[i] = static_cast<float>(std::clamp(gain * tint[i], 0.0, 1.0));
        // Tilt the direction by up to 60 deg * s about a random horizontal axis.
        mjtNum axis[3] = {U(rng, -1, 1), U(rng, -1, 1), 0};
        if (mju_normalize3(axis) > 1e-6) {
          mjtNum q[4], dir[3];
          mju_axisAngle2Quat(q, axis, U(rng, 0, 1.047 * s));
          mju_rotVecQuat(dir, m->light_dir + 3 * l, q);
          mju_copy3(m->light_dir + 3 * l, dir);
        }
      }
      const double head = U(rng, 1 - 0.7 * s, 1 + 0.7 * s);
      for (int i = 0; i < 3; ++i) {
        m->vis.headlight.ambient[i] = static_cast<float>(std::clamp(head * head_ambient_[i], 0.0, 1.0));
        m->vis.headlight.diffuse[i] = static_cast<float>(std::clamp(head * head_diffuse_[i], 0.0, 1.0));
      }
    }
    if (Has(t, ShiftType::kObjectColor)) {
      std::vector<bool> done(static_cast<size_t>(m->nmat), false);  // Geoms may share a material.
      for (int g : object_geoms_) {
        const int mat = m->geom_matid[g];
        if (mat >= 0) {
          if (!done[static_cast<size_t>(mat)]) Blend(m->mat_rgba + 4 * mat, s, rng);
          done[static_cast<size_t>(mat)] = true;
        } else {
          Blend(m->geom_rgba + 4 * g, s, rng);
        }
      }
    }
    if (Has(t, ShiftType::kCamera)) {
      const int front = Named(m, mjOBJ_CAMERA, "front");
      if (front >= 0) {
        // Re-aim: the unshifted aim point is 1 m along the view axis.
        mjtNum* pos = m->cam_pos + 3 * front;
        mjtNum mat[9], fwd[3], target[3];
        mju_quat2Mat(mat, m->cam_quat + 4 * front);
        for (int i = 0; i < 3; ++i) fwd[i] = -mat[3 * i + 2];
        for (int i = 0; i < 3; ++i) target[i] = pos[i] + fwd[i] + U(rng, -0.08, 0.08) * s;
        for (int i = 0; i < 3; ++i) pos[i] += U(rng, -0.12, 0.12) * s;
        mjtNum z[3] = {pos[0] - target[0], pos[1] - target[1], pos[2] - target[2]};
        mju_normalize3(z);
        mjtNum up[3] = {0, 0, 1}, x[3], y[3];
        mju_cross(x, up, z);
        mju_normalize3(x);
        mju_cross(y, z, x);
        const mjtNum r[9] = {x[0], y[0], z[0], x[1], y[1], z[1], x[2], y[2], z[2]};
        mju_mat2Quat(m->cam_quat + 4 * front, r);
        m->cam_fovy[front] *= U(rng, 1 - 0.15 * s, 1 + 0.15 * s);
      }
      const int wrist = Named(m, mjOBJ_CAMERA, "wrist");
      if (wrist >= 0) {
        mjtNum axis[3] = {U(rng, -1, 1), U(rng, -1, 1), U(rng, -1, 1)};
        if (mju_normalize3(axis) > 1e-6) {
          mjtNum q[4], out[4];
          mju_axisAngle2Quat(q, axis, U(rng, 0, 0.105 * s));
          mju_mulQuat(out, m->cam_quat + 4 * wrist, q);
          mju_copy4(m->cam_quat + 4 * wrist, out);
        }
      }
    }
  }
  mj_forward(m, d);
}

void VisualShifter::ApplyImageNoise(int64_t step, int camera_index, std::vector<uint8_t>* rgb) const {
  if (!Has(options_.type, ShiftType::kNoise) || options_.strength <= 0) return;
  std::mt19937_64 rng(Mix(Mix(options_.seed, episode_seed_), static_cast<uint64_t>(step) * 16 + camera_index));
  std::normal_distribution<double> n(0.0, 40.0 * options_.strength);
  for (auto& px : *rgb) px = static_cast<uint8_t>(std::clamp(px + n(rng), 0.0, 255.0));
}

}  // namespace stwam::sim
