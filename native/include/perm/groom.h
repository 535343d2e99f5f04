// The procedural groom engine: hairstyles as small parameter sets, grown on the head. It makes the
// training data (no hair dataset may be used), so every style is a deterministic function of
// (style parameters, root position): the same root always gets the same strand, whatever else is grown.
//
// Frame: ours (metres, +Z up, face toward -Y). A style splits the way Perm splits hair: GlobalParams
// (the haircut: lengths, flow, parting, volume, gravity, cut, baldness) and LocalParams (the curls:
// type I-VI after Loussouarn et al. 2007, wave, clumping, frizz, flyaways).
#pragma once

#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "perm/mesh.h"
#include "perm/roots.h"
#include "perm/strands.h"
#include "perm/texture.h"

namespace perm {
class Head;
class StrandCodec;
}  // namespace perm

namespace perm::groom {

// The engine's output version: bump it with any change that alters what a style grows into for a given
// seed. Cached pool textures carry it ("groom_engine") and are rebuilt when it differs; `perm train all`
// records it in the model's training metadata and `perm eval` compares it with the engine that regrows the
// held-out styles (a model's precision / recall moves with the engine). 1: the reversal-free fall (docs/history/LOG.md).
constexpr int kEngineVersion = 1;

enum class Parting : int { none = 0, left = 1, right = 2, centre = 3 };
enum class Family : int {
  buzz = 0, pixie, bob, layered, long_straight, slicked_back, side_part, centre_part, afro, ponytail,
  undercut, receding, count
};
const char* family_name(Family f);
Family family_from_name(const std::string& name);  // throws std::invalid_argument listing valid names
const char* parting_name(Parting p);

struct GlobalParams {
  // Strand arc length (m) by scalp region; blended smoothly by azimuth/elevation around the head.
  float length_top = 0.20f, length_front = 0.15f, length_side = 0.18f, length_back = 0.22f;
  Parting parting = Parting::none;
  float parting_offset = 0.02f;   // m from the midline toward the parting side (left = +X)
  float whorl = 0.3f;             // 0..1 swirl around the crown
  float comb_back = 0.0f;         // 0..1: 0 follows the natural fall/parting, 1 combed straight back
  float lift = 0.25f;             // 0..1: angle off the scalp at the root (0 flat, 1 along the normal)
  float volume = 0.0f;            // 0..1: outward push along the length (afro: high)
  float gravity = 0.8f;           // 0..1: how strongly the strand bends down
  float stiffness = 0.5f;         // 0..1: resistance to bending near the root
  float fringe = 0.0f;            // 0..1: front hair combed forward over the forehead
  float fringe_length = 0.09f;    // m, length of the fringe (it ends above the eyes, not at the chin)
  float cut_height = -1.0f;       // m, ends cut where they fall below this Z (bob); < -0.9 = no cut
  float cut_slope = 0.0f;         // m of extra length per m toward the back (A-line bob), >= 0
  float undercut_height = -1.0f;  // m: roots below this Z on sides/back get undercut_length; < -0.9 = none
  float undercut_length = 0.006f; // m
  float bald_crown = 0.0f;        // 0..1 radius fraction of a bald crown patch
  float recede = 0.0f;            // 0..1 temple recession
  float ponytail = 0.0f;          // 0 or 1: gather hair to a tie point at the back of the head
  float ponytail_height = 0.05f;  // m above the head centre for the tie point
};

struct LocalParams {
  int curl_type = 1;              // 1..6: I straight, II wavy, III curly, IV very curly, V/VI coily
  float curl_radius = 0.0f;       // m, helix radius (derived from the type by the prior; 0 = none)
  float curl_period = 0.05f;      // m of centreline per turn
  float curl_start = 0.03f;       // m from the root before curls start
  float curl_taper = 0.0f;        // -1..1: radius change toward the tip (relative)
  float wave_amplitude = 0.0f;    // m, planar wave (type II)
  float wave_period = 0.08f;      // m
  float clump = 0.0f;             // 0..1: pull toward the clump centre strand at the tip
  float clump_size = 0.02f;       // m, clump radius on the scalp
  float frizz = 0.0f;             // m, random displacement amplitude at the tip
  float flyaway_fraction = 0.0f;  // 0..0.2 of strands that stray
  float length_jitter = 0.1f;     // 0..0.5 relative random length variation per strand
};

struct Style {
  uint64_t seed = 0;  // per-strand randomness (phases, jitter); deterministic
  Family family = Family::layered;
  GlobalParams global;
  LocalParams local;
};

// Throws std::invalid_argument naming the first bad field (NaN, negative length, curl type out of 1..6...).
void validate(const Style& style);

// The prior: a random style by seed (family drawn too), or within a family.
// Python: returns the style as JSON text.
Style sample_style(uint64_t seed);
Style sample_style(uint64_t seed, Family family);
// Local parameters typical of a curl type, drawn by seed (the prior uses it; pairs use it to re-curl).
LocalParams sample_local(uint64_t seed, int curl_type);

// Pairs for disentanglement tests: the same haircut (global parameters and per-strand seed) with the curls of
// another curl type, and the same curls on another haircut.
Style with_other_curls(const Style& style, uint64_t seed);
// The same curls on another haircut.
Style with_other_haircut(const Style& style, uint64_t seed);

// Style <-> JSON text (saved beside dataset files).
std::string to_json(const Style& style);
Style style_from_json(const std::string& text);

// The neck and shoulders the hair falls onto: two capsules (segment end points and radius, metres, our
// frame; origin of our head between the ear canals). Adult proportions: neck circumference ~36 cm,
// shoulder tops ~17 cm below the ear canals, ~46 cm across.
struct BodyProxy {
  float neck_a[3] = {0.0f, 0.012f, -0.05f}, neck_b[3] = {0.0f, 0.02f, -0.20f};
  float neck_radius = 0.057f;
  float shoulder_a[3] = {-0.17f, 0.025f, -0.235f}, shoulder_b[3] = {0.17f, 0.025f, -0.235f};
  float shoulder_radius = 0.06f;
};
// Signed distance (m) to the proxy; grad (3 floats, unit) if non-null. More than 2 cm above the proxy
// it returns the height above its top instead (a lower bound on the distance, still > 2 cm).
float body_proxy_sdf(const BodyProxy& body, const float* p, float* grad);
// The neck/shoulder proxy as a closed triangle mesh (for renders).
// Python: (vertices float32 (V, 3), faces int32 (F, 3)).
Mesh body_proxy_mesh(const BodyProxy& body, int segments = 32);

// What the hair grows around: our head's signed-distance grid plus the neck/shoulder proxy (metres, our frame).
// centre is the pivot of the comb field and length map (the spherical map's centroid on our head); radius the
// head's mean scalp radius (m).
// C++: sdf(p, grad) returns the signed distance (m, negative inside) to the head and body and writes its unit
// gradient.
// Python: GroomEnvironment(head) for a perm.Head; GroomEnvironment.sphere(radius) for an analytic test head.
struct Environment {
  std::function<float(const float* p, float* grad)> sdf;
  float centre[3] = {0, 0, 0};
  float radius = 0.09f;
  BodyProxy body;
  // Bound in Python only (native/python/src), documented here:
  // Python Environment.grow: Grow a style at roots (N, 3) [normals (N, 3)]: returns (Strands with N strands of
  // `points` points, has_hair uint8 (N,)); bald roots get 1 mm stubs.
  // Python Environment.texture: Geometry texture of a style: (coeffs float32 (K, R, R), mask uint8 (R, R)); no
  // fitting.
  // Python Environment.stats: Statistics (metres, 1/m): lengths, curvature, penetration rate (> 1 mm inside), bald
  // fraction.
  // Python Environment.signed_distance: Signed distance (m, negative inside) of points (N, 3) to head and body.

};

// An environment for tests and a fallback: a sphere head of `radius` at the origin plus the body proxy,
// with an analytic signed distance.
Environment sphere_environment(float radius = 0.09f);

// Our head (its signed-distance grid) plus the neck/shoulder proxy. The head must outlive the result.
Environment head_environment(const Head& head);

struct GrowOptions {
  int points = 100;            // points per output strand (arc-length resampled)
  float surface_margin = 0.001f;  // m kept between hair and the head surface
};

// Grows the style at every root. has_hair[i] = 0 where the style is bald (the strand is then a short
// stub along the normal, length 1 mm, so output stays aligned with the roots). Parallel, deterministic.
Strands grow(const Style& style, const Environment& env, const RootSet& roots, const GrowOptions& options,
             std::vector<uint8_t>* has_hair = nullptr);

// The style as a geometry texture, with no fitting: grow the strand at every valid texel root and encode
// it. Channels = codec.num_coeffs(); mask = valid texel with hair. Texels without hair get the code of an
// all-zero strand (as the official textures do, PERM_REFERENCE §5.7 step 3).
GeometryTexture groom_texture(const Style& style, const Environment& env, const TexelRoots& texels,
                              const StrandCodec& codec);

// Statistics of a grown groom (for the prior's report and tests).
struct GroomStats {
  double length_mean = 0, length_std = 0;      // m, over haired strands
  double curvature_mean = 0, curvature_std = 0;  // 1/m, per-point inverse circumradius
  double penetration_rate = 0;                 // fraction of non-root hair points > 1 mm inside (sdf < -1 mm)
  double bald_fraction = 0;                    // fraction of roots without hair
};
GroomStats groom_stats(const Strands& strands, const std::vector<uint8_t>& has_hair, const Environment& env);


// Bound in Python only (native/python/src), documented here:
// Python groom.families: Names of the style families of the groom prior.
// Python groom.validate_style: Parse and validate a style (ValueError naming the bad field); returns it normalised.
// Python groom.with_curl_type: The same haircut with local parameters typical of curl type 1..6 (I..VI).

}  // namespace perm::groom
