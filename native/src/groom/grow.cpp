// Growing a style at roots: comb field, length map, guide-free growth under gravity with collisions,
// then the local modifiers (curl, wave, clumping, frizz, flyaways) and arc-length resampling.
//
// Every strand is a function of (style, root) only, computed independently: that is what lets the same
// style be evaluated at strand roots (a groom) or at texel roots (a geometry texture) with equal results.
#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <vector>

#include "groom_detail.h"
#include "perm/groom.h"
#include "perm/hair.h"

namespace perm::groom {
using namespace detail;
namespace {

constexpr float kPi = 3.14159265358979f;

// A smooth random phase field over the scalp (radians), fixed by `seed`: a constant plus three plane waves
// of 6-15 cm wavelength in random directions, each of amplitude 0.25-0.75 pi. Neighbouring roots get nearly
// the same phase; across the head it drifts by a few radians.
float phase_field(uint64_t seed, V p) {
  Rng r(seed);
  float ph = r.uniform(0, 2 * kPi);
  for (int i = 0; i < 3; ++i) {
    const V k = normalized(V(r.normal(), r.normal(), r.normal()), V(1, 0, 0)) * (2 * kPi / r.uniform(0.06f, 0.15f));
    const float a = r.uniform(0.25f, 0.75f) * kPi, b = r.uniform(0, 2 * kPi);
    ph += a * std::sin(dot(k, p) + b);
  }
  return ph;
}

const V kUp{0, 0, 1};
const V kBack{0, 1, 0};  // the face looks toward -Y, so +Y points to the back of the head

// Where a root sits on the head, in head-relative terms.
struct RootFrame {
  V p, n;        // root position, unit surface normal
  V q;           // p - head centre
  V dir;         // unit q
  float az = 0;  // azimuth around +Z: 0 at the face (-Y), +pi/2 at the character's left (+X)
  float elev = 0;  // dir.z
};

RootFrame make_frame(const Environment& env, const float* p, const float* n) {
  RootFrame f;
  f.p = V(p);
  f.q = f.p - V(env.centre);
  f.dir = normalized(f.q, kUp);
  f.n = n ? normalized(V(n), f.dir) : f.dir;
  f.az = std::atan2(f.q.x, -f.q.y);
  f.elev = f.dir.z;
  return f;
}

V crown_direction() { return normalized(V(0, 0.45f, 0.89f)); }

bool is_bald(const GlobalParams& g, const RootFrame& f) {
  if (g.bald_crown > 0) {
    const float ang = std::acos(std::clamp(dot(f.dir, crown_direction()), -1.0f, 1.0f));
    if (ang < g.bald_crown * 0.65f) return true;
  }
  if (g.recede > 0 && std::fabs(f.az) < 1.2f) {
    // An M-shaped recession of the frontal hairline: the temples (about 45 degrees off the face) go
    // back most. Polar angles are measured from the top of the head around the centre (at ear height),
    // where our head's frontal hairline sits at about 0.74 rad (centre) to 0.86 rad (temples).
    const float polar = std::acos(std::clamp(f.elev, -1.0f, 1.0f));
    const float a = std::fabs(f.az);
    const float temple = std::exp(-std::pow((a - 0.8f) / 0.35f, 2.0f));
    const float hairline = 0.74f + 0.12f * std::min(1.0f, a / 0.8f);
    if (polar > hairline - g.recede * (0.12f + 0.4f * temple)) return true;
  }
  return false;
}

float region_length(const GlobalParams& g, const RootFrame& f) {
  const float c = std::cos(f.az), s = std::sin(f.az);
  const float wf = std::max(0.0f, c) * std::max(0.0f, c), wb = std::max(0.0f, -c) * std::max(0.0f, -c), ws = s * s;
  const float around = (wf * g.length_front + wb * g.length_back + ws * g.length_side) / std::max(1e-6f, wf + wb + ws);
  const float wt = smoothstep(0.55f, 0.9f, f.elev);
  float L = wt * g.length_top + (1 - wt) * around;
  if (g.fringe > 0) {  // same region weight as the fringe's comb direction
    const float front = g.fringe * smoothstep(0.3f, 0.8f, c) * smoothstep(0.1f, 0.5f, f.elev);
    L = L * (1 - front) + std::min(L, g.fringe_length) * front;
  }
  if (g.undercut_height > -0.9f && f.q.z < g.undercut_height && f.elev < 0.75f)
    L = g.undercut_length;
  return L;
}

// Unit comb direction in the tangent plane at the root.
V comb_direction(const GlobalParams& g, const RootFrame& f) {
  const V down = normalized(tangential(V(0, 0, -1), f.n), normalized(tangential(kBack, f.n)));
  // Natural fall: away from a source point on the forehead, below the hairline (polar 0.95 rad; the hairline
  // is at 0.74-0.86), bending down low on the back and sides. The source, the only singular point of this
  // field, is off the scalp. (It used to be the crown: hair radiated from a point on the scalp, and the
  // texture models, which are smooth, averaged the opposite directions around it into a tuft of upright
  // strands, issue 5.) `down` is singular at the top of the head, so its weight is zero there.
  const V source = V(0, -std::sin(0.95f), std::cos(0.95f));
  V away = normalized(tangential(f.dir - source, f.n), down);
  const float w_down = 0.4f * (1 - smoothstep(0.55f, 0.85f, f.elev));
  V d = normalized(away + down * w_down, down);
  // Hair off the front of the head is swept to the sides, clear of the face, unless it is a fringe. The side
  // changes smoothly across a 3 cm band at the midline (a hard switch would be a reversal, see above).
  {
    const float front = smoothstep(0.15f, 0.7f, std::cos(f.az)) * (1 - g.fringe);
    const float side = std::clamp(f.p.x / 0.015f, -1.0f, 1.0f);
    const V aside = normalized(tangential(V(side, 0.6f, 0.15f), f.n), down);
    d = normalized(d * (1 - 0.85f * front) + aside * (0.85f * front), down);
  }
  if (g.parting != Parting::none) {
    const float off = g.parting == Parting::left ? g.parting_offset : g.parting == Parting::right ? -g.parting_offset : 0.0f;
    // Away from the part line on each side; within 1.2 cm of the line the hair turns to run back along it,
    // so the field stays continuous (a hard switch across the line is a reversal, which the texture models
    // average into a ridge of upright strands).
    const float side = std::clamp((f.p.x - off) / 0.012f, -1.0f, 1.0f);  // world x of the root vs the part line
    const V across = normalized(tangential(V(side, 1 - std::fabs(side), 0), f.n), down);
    const float top = smoothstep(0.2f, 0.6f, f.elev) * smoothstep(-0.2f, 0.3f, std::cos(f.az) + 0.5f);
    d = normalized(d * (1 - top) + (across * 0.8f + down * 0.2f) * top, down);
  }
  if (g.comb_back > 0) d = normalized(d * (1 - g.comb_back) + away * g.comb_back, down);
  if (g.fringe > 0) {
    const float front = smoothstep(0.3f, 0.8f, std::cos(f.az)) * smoothstep(0.1f, 0.5f, f.elev);
    const V fwd = normalized(tangential(V(0, -1, -0.6f), f.n), down);
    d = normalized(d * (1 - g.fringe * front) + fwd * (g.fringe * front), down);
  }
  if (g.whorl > 0) {
    // A twist of the fall around the crown: at most atan(0.6) = 31 degrees, so it never reverses it.
    const float ang = std::acos(std::clamp(dot(f.dir, crown_direction()), -1.0f, 1.0f));
    const float w = g.whorl * std::exp(-ang / 0.35f);
    d = normalized(d + normalized(cross(f.n, d)) * w, down);
  }
  return d;
}

// Keeps p at least `margin` outside the head/body; returns true if it moved. *clearance receives the
// signed distance after the move (approximately; exact when nothing moved).
// Iterates: near thin or concave parts (the ears) one step along the gradient can land inside again.
bool push_out(const Environment& env, V& p, float margin, float* clearance = nullptr, int max_steps = 4) {
  bool moved = false;
  float phi = 0;
  for (int it = 0; it < max_steps; ++it) {
    float grad[3];
    const float pp[3] = {p.x, p.y, p.z};
    phi = env.sdf(pp, grad);
    if (phi >= margin) break;
    p += normalized(V(grad), kUp) * (margin - phi);
    moved = true;
  }
  if (clearance) *clearance = std::max(phi, margin);
  return moved;
}

// The margin kept at arc length s from the root. It ramps in over the first centimetre, from slightly
// below zero, so a strand leaves its root smoothly: the root lies on the mesh, where the distance grid
// can be off by a fraction of a millimetre, and a full push there would kink short hair.
float ramped_margin(float margin, float s) {
  const float start = -0.0008f;
  return start + (margin - start) * std::min(1.0f, s / 0.01f);
}

// Arc-length resampling of one polyline to n points.
void resample_polyline(const std::vector<V>& in, std::vector<V>& out, size_t n) {
  out.resize(n);
  thread_local std::vector<float> cum;
  cum.assign(in.size(), 0.0f);
  for (size_t k = 1; k < in.size(); ++k) cum[k] = cum[k - 1] + length(in[k] - in[k - 1]);
  const float total = cum.back();
  size_t seg = 0;
  for (size_t j = 0; j < n; ++j) {
    const float t = total * float(j) / float(n - 1);
    while (seg + 2 < in.size() && cum[seg + 1] < t) ++seg;
    const float span = cum[seg + 1] - cum[seg];
    const float a = span > 0 ? std::clamp((t - cum[seg]) / span, 0.0f, 1.0f) : 0.0f;
    out[j] = in[seg] + (in[seg + 1] - in[seg]) * a;
  }
  out.front() = in.front();
  out.back() = in.back();
}

void grow_one(const Style& style, const Environment& env, const RootFrame& f, const GrowOptions& opt, float* out) {
  const GlobalParams& g = style.global;
  const LocalParams& l = style.local;
  Rng rng(hash_point(&f.p.x, style.seed));
  // Length jitter: mostly a smooth field (neighbours are cut alike) and 5 % per strand. Strands are resampled
  // to 100 points along their length, so independent per-strand lengths would shift every curl's phase
  // along the strand and make the residual texture noise (see the curl phases below).
  const float smooth_jitter = std::sin(phase_field(style.seed ^ 0x1e96u, f.p));
  float L = region_length(g, f) * (1.0f + l.length_jitter * (0.95f * smooth_jitter + 0.05f * (2 * rng.uniform01() - 1)));
  L = std::max(L, 0.002f);
  const V out_dir = normalized(f.p - V(env.centre), f.n);

  // Centreline length: curls coil the strand, so its centreline is shorter than the strand itself.
  const float curl_len = std::max(0.0f, L - l.curl_start);
  const float coil = l.curl_radius > 0 ? l.curl_period / std::sqrt(std::pow(2 * kPi * l.curl_radius, 2.0f) +
                                                                      l.curl_period * l.curl_period)
                                       : 1.0f;
  const float Lc = std::min(L, l.curl_start) + curl_len * coil;

  // 1) Centreline growth: M points, fixed step, bending under gravity, sliding on the head.
  const int M = std::clamp(int(Lc / 0.005f) + 2, 6, 80);
  const float h = Lc / float(M - 1);
  // Per-thread scratch: growing is called for millions of strands, so no allocation per strand.
  thread_local std::vector<V> c, fine, T, N, pts, res;
  thread_local std::vector<float> clear, s;  // clear: clearance of each centreline point (m)
  c.clear();
  clear.clear();
  c.push_back(f.p);
  clear.push_back(0.0f);
  const V comb = comb_direction(g, f);
  // Hair leaves the scalp at a modest angle and then lies on it under its weight (afros use `volume`).
  const float lift_angle = (0.03f + 0.6f * g.lift) * (kPi / 2);
  V d = normalized(comb * std::cos(lift_angle) + f.n * std::sin(lift_angle), f.n);
  const bool tail = g.ponytail > 0.5f;
  // A fringe strand: a front root of a style with a fringe (same region weight as its comb direction).
  const bool fringe_strand =
      g.fringe * smoothstep(0.3f, 0.8f, std::cos(f.az)) * smoothstep(0.1f, 0.5f, f.elev) > 0.3f;
  const V tie = V(env.centre) + V(0, env.radius * 1.08f, g.ponytail_height);
  bool tied = false;
  const float bend_rate = 40.0f;  // 1/m: direction change per metre at full gravity
  // Stiffness: the first few centimetres from the root resist bending (absolute arc length, so long
  // and short hair bend alike near the scalp).
  const float stiff_len = 0.01f + 0.05f * g.stiffness;
  for (int k = 1; k < M; ++k) {
    V p = c.back();
    if (tail && !tied) {
      const V to_tie = tie - p;
      if (length(to_tie) < 0.012f) {
        tied = true;
        d = normalized(V(0.3f * (rng.uniform01() - 0.5f), 0.35f, -1.0f));
      } else {
        d = normalized(d * 0.3f + normalized(to_tie) * 0.7f, d);
      }
    }
    if (!tail || tied) {
      const float bend = g.gravity * bend_rate * h * smoothstep(0.0f, stiff_len, float(k) * h);
      d = normalized(d + V(0, 0, -bend), d);
      if (g.volume > 0) {
        const V radial = normalized(p - V(env.centre), out_dir);
        d = normalized(d + radial * (g.volume * bend_rate * h * 0.5f), d);
      }
    }
    // Hair that would fall in front of the face is tucked beside it (fringes excepted): inside a corridor
    // in front of the face, steer sideways and back.
    if (!fringe_strand) {
      const V q = p - V(env.centre);
      const float half_width = 0.8f * env.radius;
      if (q.y < -0.35f * env.radius && std::fabs(q.x) < half_width && q.z < 0.7f * env.radius &&
          q.z > -1.6f * env.radius) {
        const float inside = 1.0f - std::fabs(q.x) / half_width;
        d = normalized(d + V(q.x >= 0 ? 1.0f : -1.0f, 0.6f, 0.0f) * (bend_rate * 1.5f * h * inside), d);
      }
    }
    V pn = p + d * h;
    const float margin = ramped_margin(opt.surface_margin, float(k) * h);
    float clearance = 0;
    for (int it = 0; it < 2; ++it) {
      // One step per try here: the loop re-checks after re-projecting onto the step length anyway.
      if (!push_out(env, pn, margin, &clearance, 1)) break;
      pn = p + normalized(pn - p, d) * h;
    }
    d = normalized(pn - p, d);
    c.push_back(pn);
    clear.push_back(clearance);
  }

  // 2) Blunt cut (bob): end the strand where it first falls below the cut line.
  if (g.cut_height > -0.9f) {
    const float z_cut = env.centre[2] + g.cut_height - g.cut_slope * std::max(0.0f, -f.q.y);
    for (size_t k = 2; k < c.size(); ++k) {
      if (c[k].z < z_cut && c[k - 1].z >= z_cut) {
        const float a = (c[k - 1].z - z_cut) / std::max(1e-9f, c[k - 1].z - c[k].z);
        c[k] = c[k - 1] + (c[k] - c[k - 1]) * a;
        c.resize(k + 1);
        clear.resize(k + 1);
        break;
      }
    }
    if (c.size() < 2 || length(c.back() - c.front()) < 1e-4f) c = {f.p, f.p + f.n * 0.005f}, clear = {0.0f, 0.0f};
  }

  // 3) Fine centreline with a rotation-minimising frame (double reflection).
  const size_t F = std::max<size_t>(size_t(opt.points) * 3 / 2, 64);
  resample_polyline(c, fine, F);
  s.assign(F, 0.0f);
  for (size_t k = 1; k < F; ++k) s[k] = s[k - 1] + length(fine[k] - fine[k - 1]);
  const float centre_len = std::max(s.back(), 1e-6f);
  T.resize(F);
  N.resize(F);
  for (size_t k = 0; k < F; ++k)
    T[k] = normalized(k + 1 < F ? fine[k + 1] - fine[k] : fine[k] - fine[k - 1], d);
  N[0] = normalized(tangential(f.n, T[0]), normalized(cross(T[0], kUp), V(1, 0, 0)));
  for (size_t k = 0; k + 1 < F; ++k) {
    const V v1 = fine[k + 1] - fine[k];
    const float c1 = dot(v1, v1);
    if (c1 < 1e-20f) {
      N[k + 1] = N[k];
      continue;
    }
    const V rL = N[k] - v1 * (2 / c1 * dot(v1, N[k]));
    const V tL = T[k] - v1 * (2 / c1 * dot(v1, T[k]));
    const V v2 = T[k + 1] - tL;
    const float c2 = dot(v2, v2);
    N[k + 1] = normalized(c2 > 1e-20f ? rL - v2 * (2 / c2 * dot(v2, rL)) : rL, N[k]);
  }

  // 4) Local modifiers. Clumps share a cell of the scalp: strands there pull toward one centre and, when
  // strongly clumped, curl in phase (ringlets).
  const float cell = 2 * l.clump_size;
  const float cell_key[3] = {std::floor(f.p.x / cell), std::floor(f.p.y / cell), std::floor(f.p.z / cell)};
  Rng cell_rng(hash_point(cell_key, style.seed ^ 0xc1u));
  const V clump_centre = V((cell_key[0] + 0.25f + 0.5f * cell_rng.uniform01()) * cell,
                           (cell_key[1] + 0.25f + 0.5f * cell_rng.uniform01()) * cell,
                           (cell_key[2] + 0.25f + 0.5f * cell_rng.uniform01()) * cell);
  // A clump cannot pull a strand sideways by more than a third of its length.
  V clump_offset = tangential(clump_centre - f.p, f.n);
  if (length(clump_offset) > 0.3f * L) clump_offset = clump_offset * (0.3f * L / length(clump_offset));
  // Curl and wave phases vary smoothly over the scalp (a random field per style, see phase_field), with a
  // small offset per clump cell and per strand (jittered less the stronger the clump): real curls and waves
  // are coherent between neighbours, and a geometry texture of per-strand (or per-cell) random phases is
  // noise that an L1-trained texture model can only average away: the VAE learnt only its mean (issue 5).
  const float clump_phase = phase_field(style.seed ^ 0x5eedc0u, f.p) + cell_rng.uniform(-0.2f, 0.2f);
  const float cell_wave_phase = phase_field(style.seed ^ 0x3a7eu, f.p) + cell_rng.uniform(-0.2f, 0.2f);
  const float jitter = 0.2f * std::max(0.0f, 1.0f - l.clump);  // radians
  const float phase = clump_phase + jitter * (2 * rng.uniform01() - 1);
  // Short hair cannot carry a curl, wave or frizz larger than itself: amplitudes fade in with length.
  const float radius = l.curl_radius * (1.0f + 0.1f * (2 * rng.uniform01() - 1)) *
                       std::min(1.0f, curl_len / std::max(1e-4f, l.curl_period));
  const float wave_amp = l.wave_amplitude * std::min(1.0f, curl_len / l.wave_period);
  const float frizz = l.frizz * std::min(1.0f, L / 0.1f);
  const float period_c = l.curl_period;  // centreline length per turn (coil above keeps the arc length)
  const float wave_phase = cell_wave_phase + jitter * (2 * rng.uniform01() - 1);
  const bool flyaway = rng.uniform01() < l.flyaway_fraction;
  const V fly_dir = normalized(V(rng.normal(), rng.normal(), rng.normal()) + out_dir * 1.5f, out_dir);
  V frizz_dir[3];
  float frizz_freq[3], frizz_phase[3];
  for (int i = 0; i < 3; ++i) {
    frizz_dir[i] = normalized(V(rng.normal(), rng.normal(), rng.normal()));
    frizz_freq[i] = rng.uniform(8.0f, 40.0f);
    frizz_phase[i] = rng.uniform(0, 2 * kPi);
  }
  const float reach = radius * (1 + std::fabs(l.curl_taper)) + wave_amp + 1.8f * frizz +
                      l.clump * length(clump_offset) + (flyaway ? 0.12f * L : 0.0f);
  pts.resize(F);
  thread_local std::vector<uint8_t> near;  // fine point k was close enough to the surface to be checked
  near.assign(F, 0);
  for (size_t k = 0; k < F; ++k) {
    const float t = s[k] / centre_len;
    const V B = cross(T[k], N[k]);
    V p = fine[k];
    const float sc = s[k] - l.curl_start;
    if (sc > 0) {
      const float ramp = smoothstep(0.0f, 0.012f, sc);
      if (radius > 0) {
        const float r = radius * ramp * std::max(0.1f, 1.0f + l.curl_taper * t);
        const float th = phase + 2 * kPi * sc / period_c;
        p += (N[k] * std::cos(th) + B * std::sin(th)) * r;
      }
      if (wave_amp > 0) p += B * (wave_amp * ramp * std::sin(wave_phase + 2 * kPi * sc / l.wave_period));
    }
    if (l.clump > 0) p += clump_offset * (l.clump * t * t);
    if (frizz > 0) {
      const float a = frizz * std::pow(t, 1.5f);
      for (int i = 0; i < 3; ++i) p += frizz_dir[i] * (a * std::sin(frizz_phase[i] + 2 * kPi * frizz_freq[i] * s[k]));
    }
    if (flyaway) p += fly_dir * (0.12f * L * t * t);
    if (k > 0) {
      // The SDF is 1-Lipschitz: a fine point within h of centreline point j, displaced by at most
      // reach, cannot be inside if clear[j] - h > reach + margin. Skips most distance lookups.
      const size_t j = std::min(clear.size() - 1, size_t(s[k] / h + 0.5f));
      near[k] = clear[j] - h <= reach + opt.surface_margin;
      if (near[k]) push_out(env, p, ramped_margin(opt.surface_margin, s[k]));
    }
    pts[k] = p;
  }
  pts[0] = f.p;
  near[0] = 1;

  resample_polyline(pts, res, size_t(opt.points));
  // Output points lie on chords between fine points, which can cut into concave parts: re-check the
  // ones whose fine neighbourhood was near the surface.
  for (size_t k = 1; k < res.size(); ++k) {
    const size_t j = std::min(F - 1, (k * (F - 1) + (res.size() - 1) / 2) / (res.size() - 1));
    if (near[j] || near[j > 0 ? j - 1 : 0] || near[std::min(F - 1, j + 1)])
      push_out(env, res[k], ramped_margin(opt.surface_margin, centre_len * float(k) / float(res.size() - 1)));
  }
  for (size_t k = 0; k < res.size(); ++k) out[3 * k] = res[k].x, out[3 * k + 1] = res[k].y, out[3 * k + 2] = res[k].z;
}

}  // namespace

namespace {
float capsule_sdf(const float* p, const float* a_, const float* b_, float r, V& g) {
  const V P(p), a(a_), ab = V(b_) - a;
  const float t = std::clamp(dot(P - a, ab) / dot(ab, ab), 0.0f, 1.0f);
  const V diff = P - (a + ab * t);
  g = normalized(diff, kUp);
  return length(diff) - r;
}
}  // namespace

float body_proxy_sdf(const BodyProxy& body, const float* p, float* grad) {
  // Most hair points are well above the neck: the height above the proxy's top is a lower bound on the
  // distance to it, and enough for callers that only need to know it is positive and large.
  const float top = std::max(std::max(body.neck_a[2], body.neck_b[2]) + body.neck_radius,
                             std::max(body.shoulder_a[2], body.shoulder_b[2]) + body.shoulder_radius);
  if (p[2] > top + 0.02f) {
    if (grad) grad[0] = 0, grad[1] = 0, grad[2] = 1;
    return p[2] - top;
  }
  V g1, g2;
  const float neck = capsule_sdf(p, body.neck_a, body.neck_b, body.neck_radius, g1);
  const float shoulders = capsule_sdf(p, body.shoulder_a, body.shoulder_b, body.shoulder_radius, g2);
  const bool first = neck < shoulders;
  const V g = first ? g1 : g2;
  if (grad) grad[0] = g.x, grad[1] = g.y, grad[2] = g.z;
  return first ? neck : shoulders;
}

Mesh body_proxy_mesh(const BodyProxy& body, int segments) {
  if (segments < 4 || segments > 512) throw std::invalid_argument("body_proxy_mesh: segments must be in 4..512");
  Mesh m;
  // A capsule = a UV sphere whose two hemispheres are moved to the segment's ends.
  auto capsule = [&](const float* a_, const float* b_, float r) {
    const V a(a_), b(b_), axis = normalized(b - a);
    const V u = normalized(cross(axis, std::fabs(axis.z) < 0.9f ? kUp : V(1, 0, 0)));
    const V w = cross(axis, u);
    const int rings = segments / 2;
    const int32_t base = int32_t(m.num_vertices());
    for (int i = 0; i <= rings; ++i) {
      const float th = kPi * float(i) / float(rings);  // 0 at the a end
      const V centre = i <= rings / 2 ? a : b;
      for (int j = 0; j < segments; ++j) {
        const float ph = 2 * kPi * float(j) / float(segments);
        const V p = centre + (axis * -std::cos(th) + (u * std::cos(ph) + w * std::sin(ph)) * std::sin(th)) * r;
        m.vertices.insert(m.vertices.end(), {p.x, p.y, p.z});
      }
    }
    for (int i = 0; i < rings; ++i)
      for (int j = 0; j < segments; ++j) {
        const int32_t v00 = base + i * segments + j, v01 = base + i * segments + (j + 1) % segments;
        const int32_t v10 = v00 + segments, v11 = v01 + segments;
        m.faces.insert(m.faces.end(), {v00, v11, v10, v00, v01, v11});
      }
  };
  capsule(body.neck_a, body.neck_b, body.neck_radius);
  capsule(body.shoulder_a, body.shoulder_b, body.shoulder_radius);
  return m;
}

Environment sphere_environment(float radius) {
  Environment env;
  env.radius = radius;
  const BodyProxy body = env.body;
  env.sdf = [radius, body](const float* p, float* grad) {
    const V P(p);
    const float d = length(P) - radius;
    float gb[3];
    const float b = body_proxy_sdf(body, p, gb);
    if (b < d) {
      if (grad) grad[0] = gb[0], grad[1] = gb[1], grad[2] = gb[2];
      return b;
    }
    const V g = normalized(P, kUp);
    if (grad) grad[0] = g.x, grad[1] = g.y, grad[2] = g.z;
    return d;
  };
  return env;
}

Strands grow(const Style& style, const Environment& env, const RootSet& roots, const GrowOptions& opt,
             std::vector<uint8_t>* has_hair) {
  validate(style);
  if (!env.sdf) throw std::invalid_argument("groom: environment has no signed distance function");
  if (opt.points < 3 || opt.points > 10000)
    throw std::invalid_argument("groom: points per strand must be in 3..10000, got " + std::to_string(opt.points));
  if (roots.positions.size() % 3 != 0 || (!roots.normals.empty() && roots.normals.size() != roots.positions.size()))
    throw std::invalid_argument("groom: root positions/normals sizes do not match");
  for (float v : roots.positions)
    if (!std::isfinite(v)) throw std::invalid_argument("groom: root positions contain NaN/inf");
  const size_t n = roots.size();
  Strands out = Strands::uniform(n, size_t(opt.points));
  if (has_hair) has_hair->assign(n, 1);
#pragma omp parallel for schedule(dynamic, 64)
  for (long long ii = 0; ii < (long long)n; ++ii) {
    const size_t i = size_t(ii);
    const RootFrame f =
        make_frame(env, &roots.positions[3 * i], roots.normals.empty() ? nullptr : &roots.normals[3 * i]);
    float* dst = out.strand(i);
    if (is_bald(style.global, f)) {
      if (has_hair) (*has_hair)[i] = 0;
      for (int k = 0; k < opt.points; ++k) {
        const V p = f.p + f.n * (0.001f * float(k) / float(opt.points - 1));
        dst[3 * k] = p.x, dst[3 * k + 1] = p.y, dst[3 * k + 2] = p.z;
      }
      continue;
    }
    grow_one(style, env, f, opt, dst);
  }
  return out;
}

GroomStats groom_stats(const Strands& s, const std::vector<uint8_t>& has_hair, const Environment& env) {
  if (has_hair.size() != s.num_strands())
    throw std::invalid_argument("groom_stats: has_hair has " + std::to_string(has_hair.size()) + " entries for " +
                                std::to_string(s.num_strands()) + " strands");
  GroomStats st;
  double sl = 0, sl2 = 0, sk = 0, sk2 = 0;
  size_t haired = 0, kcount = 0, inside = 0, hair_points = 0;
  for (size_t i = 0; i < s.num_strands(); ++i) {
    const float* p = s.strand(i);
    const size_t n = s.strand_size(i);
    if (!has_hair[i]) continue;  // bald stubs are not hair
    ++haired;
    for (size_t k = 1; k < n; ++k, ++hair_points)
      if (env.sdf(p + 3 * k, nullptr) < -0.001f) ++inside;
    const double L = strand_length(s, i);
    sl += L, sl2 += L * L;
    for (size_t k = 0; k + 2 < n; ++k) {
      const double kap = curvature(p + 3 * k, p + 3 * k + 3, p + 3 * k + 6);
      sk += kap, sk2 += kap * kap, ++kcount;
    }
  }
  st.bald_fraction = s.num_strands() ? 1.0 - double(haired) / double(s.num_strands()) : 0.0;
  st.penetration_rate = hair_points ? double(inside) / double(hair_points) : 0.0;
  if (haired) {
    st.length_mean = sl / haired;
    st.length_std = std::sqrt(std::max(0.0, sl2 / haired - st.length_mean * st.length_mean));
  }
  if (kcount) {
    st.curvature_mean = sk / kcount;
    st.curvature_std = std::sqrt(std::max(0.0, sk2 / kcount - st.curvature_mean * st.curvature_mean));
  }
  return st;
}

}  // namespace perm::groom
