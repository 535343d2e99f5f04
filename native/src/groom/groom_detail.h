// Internals of the groom engine: a small deterministic RNG and 3-vector helpers.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

namespace perm::groom::detail {

inline uint64_t splitmix64(uint64_t x) {
  x += 0x9E3779B97F4A7C15ULL;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ULL;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBULL;
  return x ^ (x >> 31);
}

// Deterministic per-strand stream: seeded from the style seed and the root's float bits, so a root's
// strand does not depend on which other roots are grown or in which order.
struct Rng {
  uint64_t state;
  explicit Rng(uint64_t seed) : state(splitmix64(seed)) {}
  uint64_t next() { return state = splitmix64(state); }
  float uniform01() { return float(next() >> 40) * (1.0f / 16777216.0f); }
  float uniform(float lo, float hi) { return lo + (hi - lo) * uniform01(); }
  float normal() {
    const float u1 = std::fmax(uniform01(), 1e-7f), u2 = uniform01();
    return std::sqrt(-2.0f * std::log(u1)) * std::cos(6.2831853f * u2);
  }
};

inline uint64_t hash_point(const float* p, uint64_t seed) {
  uint32_t b[3];
  std::memcpy(b, p, sizeof b);
  uint64_t h = splitmix64(seed);
  for (uint32_t v : b) h = splitmix64(h ^ v);
  return h;
}

struct V {
  float x = 0, y = 0, z = 0;
  V() = default;
  V(float a, float b, float c) : x(a), y(b), z(c) {}
  explicit V(const float* p) : x(p[0]), y(p[1]), z(p[2]) {}
  V operator+(V o) const { return {x + o.x, y + o.y, z + o.z}; }
  V operator-(V o) const { return {x - o.x, y - o.y, z - o.z}; }
  V operator*(float s) const { return {x * s, y * s, z * s}; }
  V& operator+=(V o) { return *this = *this + o; }
  V& operator-=(V o) { return *this = *this - o; }
};
inline float dot(V a, V b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline V cross(V a, V b) { return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x}; }
inline float length(V a) { return std::sqrt(dot(a, a)); }
inline V normalized(V a, V fallback = {0, 0, -1}) {
  const float l = length(a);
  return l > 1e-12f ? a * (1.0f / l) : fallback;
}
// Component of v in the plane with unit normal n.
inline V tangential(V v, V n) { return v - n * dot(v, n); }
inline float smoothstep(float e0, float e1, float x) {
  const float t = std::fmin(1.0f, std::fmax(0.0f, (x - e0) / (e1 - e0)));
  return t * t * (3 - 2 * t);
}

}  // namespace perm::groom::detail
