// Style parameters: names, validation, the prior over hairstyles, JSON.
#include <cmath>
#include <nlohmann/json.hpp>
#include <sstream>
#include <stdexcept>

#include "groom_detail.h"
#include "perm/groom.h"

namespace perm::groom {
namespace {

const char* kFamilyNames[] = {"buzz",       "pixie",        "bob",       "layered", "long_straight",
                              "slicked_back", "side_part",  "centre_part", "afro",  "ponytail",
                              "undercut",   "receding"};
static_assert(sizeof(kFamilyNames) / sizeof(kFamilyNames[0]) == size_t(Family::count));

void check(bool ok, const std::string& field, const std::string& expected, double value) {
  if (!ok) {
    std::ostringstream o;
    o << "groom style: " << field << " = " << value << " is invalid (expected " << expected << ")";
    throw std::invalid_argument(o.str());
  }
}
void in_range(float v, float lo, float hi, const std::string& field) {
  std::ostringstream e;
  e << "a finite value in [" << lo << ", " << hi << "]";
  check(std::isfinite(v) && v >= lo && v <= hi, field, e.str(), v);
}

}  // namespace

const char* family_name(Family f) {
  const int i = int(f);
  if (i < 0 || i >= int(Family::count)) throw std::invalid_argument("groom: unknown family index " + std::to_string(i));
  return kFamilyNames[i];
}

Family family_from_name(const std::string& name) {
  std::string all;
  for (int i = 0; i < int(Family::count); ++i) {
    if (name == kFamilyNames[i]) return Family(i);
    all += (i ? ", " : "") + std::string(kFamilyNames[i]);
  }
  throw std::invalid_argument("groom: unknown style family '" + name + "' (expected one of " + all + ")");
}

const char* parting_name(Parting p) {
  switch (p) {
    case Parting::none: return "none";
    case Parting::left: return "left";
    case Parting::right: return "right";
    case Parting::centre: return "centre";
  }
  throw std::invalid_argument("groom: unknown parting " + std::to_string(int(p)));
}

void validate(const Style& s) {
  const GlobalParams& g = s.global;
  const LocalParams& l = s.local;
  check(int(s.family) >= 0 && int(s.family) < int(Family::count), "family", "a known family", int(s.family));
  in_range(g.length_top, 0.0f, 1.5f, "global.length_top (m)");
  in_range(g.length_front, 0.0f, 1.5f, "global.length_front (m)");
  in_range(g.length_side, 0.0f, 1.5f, "global.length_side (m)");
  in_range(g.length_back, 0.0f, 1.5f, "global.length_back (m)");
  check(int(g.parting) >= 0 && int(g.parting) <= 3, "global.parting", "none/left/right/centre (0..3)", int(g.parting));
  in_range(g.parting_offset, 0.0f, 0.08f, "global.parting_offset (m)");
  in_range(g.whorl, 0.0f, 1.0f, "global.whorl");
  in_range(g.comb_back, 0.0f, 1.0f, "global.comb_back");
  in_range(g.lift, 0.0f, 1.0f, "global.lift");
  in_range(g.volume, 0.0f, 1.0f, "global.volume");
  in_range(g.gravity, 0.0f, 1.0f, "global.gravity");
  in_range(g.stiffness, 0.0f, 1.0f, "global.stiffness");
  in_range(g.fringe, 0.0f, 1.0f, "global.fringe");
  in_range(g.fringe_length, 0.005f, 0.4f, "global.fringe_length (m)");
  in_range(g.cut_height, -1.0f, 0.3f, "global.cut_height (m, relative to the head centre)");
  in_range(g.cut_slope, 0.0f, 2.0f, "global.cut_slope");
  in_range(g.undercut_height, -1.0f, 0.3f, "global.undercut_height (m, relative to the head centre)");
  in_range(g.undercut_length, 0.0f, 0.05f, "global.undercut_length (m)");
  in_range(g.bald_crown, 0.0f, 1.0f, "global.bald_crown");
  in_range(g.recede, 0.0f, 1.0f, "global.recede");
  in_range(g.ponytail, 0.0f, 1.0f, "global.ponytail");
  in_range(g.ponytail_height, -0.1f, 0.2f, "global.ponytail_height (m)");
  check(l.curl_type >= 1 && l.curl_type <= 6, "local.curl_type", "an integer 1..6 (I..VI)", l.curl_type);
  in_range(l.curl_radius, 0.0f, 0.05f, "local.curl_radius (m)");
  in_range(l.curl_period, 0.002f, 0.5f, "local.curl_period (m)");
  in_range(l.curl_start, 0.0f, 0.5f, "local.curl_start (m)");
  in_range(l.curl_taper, -1.0f, 1.0f, "local.curl_taper");
  in_range(l.wave_amplitude, 0.0f, 0.05f, "local.wave_amplitude (m)");
  in_range(l.wave_period, 0.005f, 0.5f, "local.wave_period (m)");
  in_range(l.clump, 0.0f, 1.0f, "local.clump");
  in_range(l.clump_size, 0.002f, 0.1f, "local.clump_size (m)");
  in_range(l.frizz, 0.0f, 0.02f, "local.frizz (m)");
  in_range(l.flyaway_fraction, 0.0f, 0.2f, "local.flyaway_fraction");
  in_range(l.length_jitter, 0.0f, 0.5f, "local.length_jitter");
}

LocalParams sample_local(uint64_t seed, int curl_type) {
  if (curl_type < 1 || curl_type > 6)
    throw std::invalid_argument("groom: curl type " + std::to_string(curl_type) + " out of range 1..6");
  detail::Rng r(seed ^ 0x10ca1ULL);
  LocalParams l;
  l.curl_type = curl_type;
  l.curl_start = r.uniform(0.01f, 0.05f);
  l.curl_taper = r.uniform(-0.3f, 0.3f);
  switch (curl_type) {
    case 1: break;
    case 2:
      l.wave_amplitude = r.uniform(0.004f, 0.012f);
      l.wave_period = r.uniform(0.06f, 0.12f);
      break;
    case 3:
      l.curl_radius = r.uniform(0.008f, 0.014f);
      l.curl_period = r.uniform(0.024f, 0.042f);
      break;
    case 4:
      l.curl_radius = r.uniform(0.005f, 0.008f);
      l.curl_period = r.uniform(0.015f, 0.024f);
      break;
    case 5:
      l.curl_radius = r.uniform(0.0035f, 0.005f);
      l.curl_period = r.uniform(0.010f, 0.015f);
      break;
    case 6:
      l.curl_radius = r.uniform(0.0025f, 0.0035f);
      l.curl_period = r.uniform(0.006f, 0.010f);
      l.curl_start = r.uniform(0.003f, 0.015f);
      break;
  }
  // Curly hair forms defined ringlets (strong clumps curling in phase); straight hair clumps loosely.
  if (curl_type >= 3) {
    l.clump = r.uniform(0.35f, 0.8f);
    l.clump_size = r.uniform(0.005f, 0.012f);
  } else {
    l.clump = r.uniform(0.0f, 1.0f) < 0.6f ? r.uniform(0.1f, 0.5f) : 0.0f;
    l.clump_size = r.uniform(0.008f, 0.025f);
  }
  l.frizz = r.uniform(0.0f, 1.0f) < 0.4f ? r.uniform(0.0002f, curl_type >= 3 ? 0.0008f : 0.002f) : 0.0f;
  l.flyaway_fraction = r.uniform(0.0f, 1.0f) < 0.5f ? r.uniform(0.0f, 0.02f) : 0.0f;
  l.length_jitter = r.uniform(0.03f, 0.18f);
  return l;
}

namespace {

int draw_curl_type(detail::Rng& r, Family f) {
  if (f == Family::afro) return 4 + int(r.uniform(0.0f, 2.999f));
  if (f == Family::buzz) return r.uniform(0.0f, 1.0f) < 0.8f ? 1 : 2;
  const float cdf[6] = {0.45f, 0.70f, 0.85f, 0.93f, 0.97f, 1.0f};
  const float u = r.uniform(0.0f, 1.0f);
  for (int i = 0; i < 6; ++i)
    if (u <= cdf[i]) return i + 1;
  return 1;
}

Parting draw_parting(detail::Rng& r) { return Parting(int(r.uniform(0.0f, 3.999f))); }

}  // namespace

Style sample_style(uint64_t seed, Family f) {
  detail::Rng r(seed * 0x9E3779B97F4A7C15ULL + 0x5eedULL);
  Style s;
  s.seed = seed;
  s.family = f;
  GlobalParams& g = s.global;
  auto lengths = [&](float top_lo, float top_hi, float other_lo, float other_hi) {
    g.length_top = r.uniform(top_lo, top_hi);
    g.length_front = r.uniform(other_lo, other_hi);
    g.length_side = r.uniform(other_lo, other_hi);
    g.length_back = r.uniform(other_lo, other_hi);
  };
  g.parting = draw_parting(r);
  g.parting_offset = g.parting == Parting::centre ? 0.0f : r.uniform(0.015f, 0.04f);
  g.whorl = r.uniform(0.0f, 0.6f);
  g.fringe_length = r.uniform(0.06f, 0.12f);
  g.lift = r.uniform(0.1f, 0.35f);
  g.gravity = r.uniform(0.6f, 1.0f);
  g.stiffness = r.uniform(0.2f, 0.8f);
  switch (f) {
    case Family::buzz:
      lengths(0.004f, 0.02f, 0.003f, 0.012f);
      g.lift = r.uniform(0.4f, 0.8f), g.gravity = r.uniform(0.1f, 0.4f), g.parting = Parting::none;
      break;
    case Family::pixie:
      g.length_top = r.uniform(0.04f, 0.09f), g.length_front = r.uniform(0.04f, 0.09f);
      g.length_side = r.uniform(0.015f, 0.04f), g.length_back = r.uniform(0.015f, 0.04f);
      g.fringe = r.uniform(0.0f, 0.7f);
      break;
    case Family::bob:
      lengths(0.18f, 0.3f, 0.18f, 0.3f);
      g.cut_height = r.uniform(-0.13f, -0.07f);
      g.cut_slope = r.uniform(0.0f, 0.4f);
      g.fringe = r.uniform(0.0f, 1.0f) < 0.4f ? r.uniform(0.5f, 1.0f) : 0.0f;
      break;
    case Family::layered:
      g.length_top = r.uniform(0.12f, 0.3f), g.length_front = r.uniform(0.12f, 0.3f);
      g.length_side = r.uniform(0.2f, 0.35f), g.length_back = r.uniform(0.25f, 0.45f);
      break;
    case Family::long_straight: lengths(0.4f, 0.7f, 0.4f, 0.75f); break;
    case Family::slicked_back:
      lengths(0.06f, 0.2f, 0.05f, 0.15f);
      g.comb_back = r.uniform(0.8f, 1.0f), g.lift = r.uniform(0.03f, 0.15f), g.parting = Parting::none;
      g.gravity = r.uniform(0.3f, 0.7f);
      break;
    case Family::side_part:
      lengths(0.08f, 0.4f, 0.08f, 0.4f);
      g.parting = r.uniform(0.0f, 1.0f) < 0.5f ? Parting::left : Parting::right;
      g.parting_offset = r.uniform(0.02f, 0.045f);
      break;
    case Family::centre_part:
      lengths(0.2f, 0.6f, 0.2f, 0.6f);
      g.parting = Parting::centre, g.parting_offset = 0.0f;
      break;
    case Family::afro:
      lengths(0.08f, 0.2f, 0.06f, 0.16f);
      g.volume = r.uniform(0.6f, 1.0f), g.gravity = r.uniform(0.05f, 0.3f), g.lift = r.uniform(0.7f, 1.0f);
      g.parting = Parting::none;
      break;
    case Family::ponytail:
      lengths(0.3f, 0.6f, 0.3f, 0.6f);
      g.ponytail = 1.0f, g.ponytail_height = r.uniform(-0.02f, 0.08f), g.comb_back = r.uniform(0.5f, 0.9f);
      g.parting = Parting::none, g.lift = r.uniform(0.05f, 0.15f);
      break;
    case Family::undercut:
      g.length_top = r.uniform(0.08f, 0.2f), g.length_front = r.uniform(0.08f, 0.2f);
      g.length_side = r.uniform(0.04f, 0.1f), g.length_back = r.uniform(0.04f, 0.1f);
      g.undercut_height = r.uniform(0.0f, 0.04f);
      g.undercut_length = r.uniform(0.002f, 0.008f);
      g.comb_back = r.uniform(0.0f, 0.8f);
      break;
    case Family::receding:
      lengths(0.01f, 0.12f, 0.01f, 0.12f);
      g.recede = r.uniform(0.4f, 1.0f), g.bald_crown = r.uniform(0.0f, 1.0f) < 0.5f ? r.uniform(0.2f, 0.7f) : 0.0f;
      break;
    case Family::count: throw std::invalid_argument("groom: 'count' is not a family");
  }
  s.local = sample_local(seed, draw_curl_type(r, f));
  validate(s);
  return s;
}

Style sample_style(uint64_t seed) {
  // Family weights: common everyday haircuts more often than rarer ones.
  const float w[int(Family::count)] = {0.06f, 0.08f, 0.1f, 0.14f, 0.1f, 0.06f, 0.11f, 0.1f, 0.06f, 0.06f, 0.06f, 0.07f};
  detail::Rng r(seed ^ 0xfa111e5ULL);
  float total = 0;
  for (float x : w) total += x;
  float u = r.uniform(0.0f, total);
  int f = 0;
  for (; f < int(Family::count) - 1; ++f) {
    if (u < w[f]) break;
    u -= w[f];
  }
  return sample_style(seed, Family(f));
}

Style with_other_curls(const Style& style, uint64_t seed) {
  detail::Rng r(seed ^ 0xc0ffeeULL);
  int type = 1 + int(r.uniform(0.0f, 5.999f));
  if (type == style.local.curl_type) type = type % 6 + 1;
  Style out = style;
  out.local = sample_local(seed, type);
  return out;
}

Style with_other_haircut(const Style& style, uint64_t seed) {
  Style out = sample_style(seed);
  if (out.family == style.family) out = sample_style(seed, Family((int(style.family) + 1) % int(Family::count)));
  out.seed = style.seed;
  out.local = style.local;
  validate(out);
  return out;
}

std::string to_json(const Style& s) {
  const GlobalParams& g = s.global;
  const LocalParams& l = s.local;
  nlohmann::json j;
  j["seed"] = s.seed;
  j["family"] = family_name(s.family);
  j["global"] = {{"length_top", g.length_top}, {"length_front", g.length_front}, {"length_side", g.length_side},
                 {"length_back", g.length_back}, {"parting", parting_name(g.parting)},
                 {"parting_offset", g.parting_offset}, {"whorl", g.whorl}, {"comb_back", g.comb_back},
                 {"lift", g.lift}, {"volume", g.volume}, {"gravity", g.gravity}, {"stiffness", g.stiffness},
                 {"fringe", g.fringe}, {"fringe_length", g.fringe_length}, {"cut_height", g.cut_height}, {"cut_slope", g.cut_slope},
                 {"undercut_height", g.undercut_height}, {"undercut_length", g.undercut_length},
                 {"bald_crown", g.bald_crown}, {"recede", g.recede}, {"ponytail", g.ponytail},
                 {"ponytail_height", g.ponytail_height}};
  j["local"] = {{"curl_type", l.curl_type}, {"curl_radius", l.curl_radius}, {"curl_period", l.curl_period},
                {"curl_start", l.curl_start}, {"curl_taper", l.curl_taper}, {"wave_amplitude", l.wave_amplitude},
                {"wave_period", l.wave_period}, {"clump", l.clump}, {"clump_size", l.clump_size},
                {"frizz", l.frizz}, {"flyaway_fraction", l.flyaway_fraction}, {"length_jitter", l.length_jitter}};
  return j.dump(1);
}

Style style_from_json(const std::string& text) {
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const std::exception& e) {
    throw std::invalid_argument(std::string("groom style JSON: ") + e.what());
  }
  Style s;
  auto get = [&](const nlohmann::json& obj, const char* section, const char* key, float& out) {
    if (!obj.contains(key)) return;  // missing keys keep their defaults
    if (!obj[key].is_number())
      throw std::invalid_argument(std::string("groom style JSON: ") + section + "." + key + " must be a number");
    out = obj[key].get<float>();
  };
  auto bad = [](const std::string& field, const std::string& expected, const nlohmann::json& v) {
    return std::invalid_argument("groom style JSON: " + field + " must be " + expected + ", got " +
                                 (v.is_string() ? "\"" + v.get<std::string>().substr(0, 40) + "\"" : v.dump().substr(0, 40)));
  };
  auto string_field = [&](const nlohmann::json& obj, const std::string& field, const char* key) {
    if (!obj[key].is_string()) throw bad(field, "a string", obj[key]);
    return obj[key].get<std::string>();
  };
  if (!j.is_object()) throw bad("the top level", "an object {seed, family, global, local}", j);
  try {
    if (j.contains("seed")) {
      if (!j["seed"].is_number_unsigned()) throw bad("seed", "an integer >= 0", j["seed"]);
      s.seed = j["seed"].get<uint64_t>();
    }
    if (j.contains("family")) s.family = family_from_name(string_field(j, "family", "family"));
    for (const char* section : {"global", "local"})
      if (j.contains(section) && !j[section].is_object()) throw bad(section, "an object", j[section]);
    const auto g = j.value("global", nlohmann::json::object());
    const auto l = j.value("local", nlohmann::json::object());
    GlobalParams& G = s.global;
    get(g, "global", "length_top", G.length_top), get(g, "global", "length_front", G.length_front);
    get(g, "global", "length_side", G.length_side), get(g, "global", "length_back", G.length_back);
    if (g.contains("parting")) {
      const std::string p = string_field(g, "global.parting", "parting");
      if (p == "none") G.parting = Parting::none;
      else if (p == "left") G.parting = Parting::left;
      else if (p == "right") G.parting = Parting::right;
      else if (p == "centre") G.parting = Parting::centre;
      else throw std::invalid_argument("groom style JSON: global.parting '" + p + "' (expected none/left/right/centre)");
    }
    get(g, "global", "parting_offset", G.parting_offset), get(g, "global", "whorl", G.whorl);
    get(g, "global", "comb_back", G.comb_back), get(g, "global", "lift", G.lift);
    get(g, "global", "volume", G.volume), get(g, "global", "gravity", G.gravity);
    get(g, "global", "stiffness", G.stiffness), get(g, "global", "fringe", G.fringe);
    get(g, "global", "fringe_length", G.fringe_length);
    get(g, "global", "cut_height", G.cut_height), get(g, "global", "cut_slope", G.cut_slope);
    get(g, "global", "undercut_height", G.undercut_height), get(g, "global", "undercut_length", G.undercut_length);
    get(g, "global", "bald_crown", G.bald_crown), get(g, "global", "recede", G.recede);
    get(g, "global", "ponytail", G.ponytail), get(g, "global", "ponytail_height", G.ponytail_height);
    LocalParams& L = s.local;
    float curl_type = float(L.curl_type);
    get(l, "local", "curl_type", curl_type);
    // Range-check before the cast: a float outside int's range (or inf) is undefined behaviour to convert.
    if (!(curl_type >= -1000.f && curl_type <= 1000.f) || curl_type != std::floor(curl_type))
      throw std::invalid_argument("groom style JSON: local.curl_type must be a small integer (1..6)");
    L.curl_type = int(curl_type);
    get(l, "local", "curl_radius", L.curl_radius), get(l, "local", "curl_period", L.curl_period);
    get(l, "local", "curl_start", L.curl_start), get(l, "local", "curl_taper", L.curl_taper);
    get(l, "local", "wave_amplitude", L.wave_amplitude), get(l, "local", "wave_period", L.wave_period);
    get(l, "local", "clump", L.clump), get(l, "local", "clump_size", L.clump_size);
    get(l, "local", "frizz", L.frizz), get(l, "local", "flyaway_fraction", L.flyaway_fraction);
    get(l, "local", "length_jitter", L.length_jitter);
  } catch (const nlohmann::json::exception& e) {
    throw std::invalid_argument(std::string("groom style JSON: ") + e.what());
  }
  validate(s);
  return s;
}

}  // namespace perm::groom
