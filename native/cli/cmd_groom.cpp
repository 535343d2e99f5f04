// Groom sub-commands: sample (one style as a hair file), dataset (many styles as geometry textures and
// parameter files), stats (the prior over many styles), pairs (disentanglement pairs), body (proxy mesh).
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "perm/file.h"
#include "perm/assets.h"
#include "cli_outputs.h"
#include "cli_roots.h"
#include "commands.h"
#include "perm/codec.h"
#include "perm/groom.h"
#include "perm/hair.h"
#include "perm/io.h"
#include "perm/mesh.h"
#include "perm/scalp.h"
#include "perm/texture.h"

namespace perm::cli {
namespace {


double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

// "A-B" (inclusive) or a single "A".
std::pair<uint64_t, uint64_t> parse_seed_range(const std::string& text) {
  const auto dash = text.find('-');
  try {
    size_t used = 0;
    if (dash == std::string::npos) {
      const uint64_t a = std::stoull(text, &used);
      if (used != text.size()) throw std::invalid_argument("");
      return {a, a};
    }
    const uint64_t a = std::stoull(text.substr(0, dash), &used);
    if (used != dash) throw std::invalid_argument("");
    const std::string rest = text.substr(dash + 1);
    const uint64_t b = std::stoull(rest, &used);
    if (used != rest.size() || b < a) throw std::invalid_argument("");
    return {a, b};
  } catch (const std::exception&) {
    throw std::invalid_argument("--seeds '" + text + "': expected A or A-B with A <= B (non-negative integers)");
  }
}

groom::Style pick_style(uint64_t seed, const std::string& family) {
  return family.empty() ? groom::sample_style(seed) : groom::sample_style(seed, groom::family_from_name(family));
}

void write_text(const std::string& path, const std::string& text) {
  write_file_atomic(path, text + "\n");
}

std::string format_stats(const groom::GroomStats& s) {
  char buf[256];
  std::snprintf(buf, sizeof buf,
                "length %.1f ± %.1f mm, curvature %.3f ± %.3f 1/mm, penetration %.4f %%, bald %.1f %%",
                1e3 * s.length_mean, 1e3 * s.length_std, 1e-3 * s.curvature_mean, 1e-3 * s.curvature_std,
                100 * s.penetration_rate, 100 * s.bald_fraction);
  return buf;
}

}  // namespace

void register_groom_commands(CLI::App& app) {
  CLI::App* groom = app.add_subcommand("groom", "procedural groom engine: styles, grooms, textures, statistics");
  groom->require_subcommand(1);

  {
    struct Opts {
      uint64_t seed = 0;
      std::string family, out, params_out, roots_file, head = default_head_dir(), style_json;
      size_t roots = 10000;
      int points = 100;
    };
    auto o = std::make_shared<Opts>();
    CLI::App* c = groom->add_subcommand("sample", "grow one style on the head and write it as a hair file");
    c->add_option("--seed", o->seed, "style seed")->capture_default_str();
    c->add_option("--family", o->family, "style family (default: drawn from the prior)");
    c->add_option("--style", o->style_json, "grow this style (JSON file written by --params-out) instead");
    c->add_option("--roots", o->roots, "number of roots sampled uniformly on the scalp")->capture_default_str();
    c->add_option("--roots-file", o->roots_file, "use this root set (.txt) instead");
    c->add_option("--points", o->points, "points per strand")->capture_default_str();
    c->add_option("--head", o->head, "head directory")->capture_default_str();
    c->add_option("--out,-o", o->out, "output hair file (.data .hair .ply .obj)")->required();
    c->add_option("--params-out", o->params_out, "also write the style parameters (JSON)");
    c->callback([o] {
      groom::Style style;
      if (!o->style_json.empty()) {
        style = groom::style_from_json(read_file(o->style_json, size_t(1) << 20, "style JSON"));
      } else {
        style = pick_style(o->seed, o->family);
      }
      check_hair_output("--out", o->out);  // a bad extension or folder fails before any work
      check_output("--params-out", o->params_out);
      const auto t0 = std::chrono::steady_clock::now();
      const Head head = Head::load(o->head);
      const groom::Environment env = groom::head_environment(head);
      const RootSet roots = o->roots_file.empty() ? head.sample_roots(o->roots, o->seed)
                                                  : read_roots_reporting(o->roots_file, &head.mesh());
      groom::GrowOptions opt;
      opt.points = o->points;
      std::vector<uint8_t> has_hair;
      const auto t1 = std::chrono::steady_clock::now();
      Strands strands = groom::grow(style, env, roots, opt, &has_hair);
      const double grow_s = seconds_since(t1);
      const groom::GroomStats st = groom::groom_stats(strands, has_hair, env);
      // Bald roots carry 1 mm stubs for alignment; a groom file holds only real hair.
      Strands out;
      for (size_t i = 0; i < strands.num_strands(); ++i)
        if (has_hair[i]) out.add_strand(strands.strand(i), strands.strand_size(i));
      write_hair(o->out, out);
      if (!o->params_out.empty()) write_text(o->params_out, groom::to_json(style));
      std::printf("style %llu (%s, curl type %d): %zu strands x %d points grown in %.3f s\n",
                  (unsigned long long)style.seed, groom::family_name(style.family), style.local.curl_type,
                  out.num_strands(), o->points, grow_s);
      std::printf("%s\n", format_stats(st).c_str());
      std::printf("wrote %s%s%s (total %.2f s)\n", o->out.c_str(), o->params_out.empty() ? "" : " and ",
                  o->params_out.c_str(), seconds_since(t0));
    });
  }

  {
    struct Opts {
      std::string seeds = "0-15", out, codec, head = default_head_dir(), family, hair_format = "data";
      int resolution = 256;
      size_t strands = 0;
      bool pairs = false;
    };
    auto o = std::make_shared<Opts>();
    CLI::App* c = groom->add_subcommand(
        "dataset", "many styles by seed: parameters (JSON), geometry textures (with --codec), hair files (--strands)");
    c->add_option("--seeds", o->seeds, "seed range A-B (inclusive)")->capture_default_str();
    c->add_option("--out,-o", o->out, "output directory (created)")->required();
    c->add_option("--family", o->family, "restrict to one style family");
    c->add_option("--codec", o->codec, "strand codec (.safetensors): write texture_<seed>.safetensors");
    c->add_option("--resolution", o->resolution, "texture resolution")->capture_default_str();
    c->add_option("--strands", o->strands, "also write a groom of N strands per style")->capture_default_str();
    c->add_option("--format", o->hair_format, "hair file format for --strands: data | hair | ply | obj")
        ->capture_default_str();
    c->add_flag("--pairs", o->pairs, "also write each style with other curls (<seed>_curls) and another haircut "
                                     "(<seed>_haircut), for disentanglement tests");
    c->add_option("--head", o->head, "head directory")->capture_default_str();
    c->callback([o] {
      const auto [first, last] = parse_seed_range(o->seeds);
      if (o->codec.empty() && o->strands == 0)
        std::printf("note: neither --codec nor --strands given: writing parameters only\n");
      StrandCodec codec;
      if (!o->codec.empty()) codec = StrandCodec::load(o->codec);  // validate before any long work
      hair_format_from_path("x." + o->hair_format);
      std::filesystem::create_directories(o->out);
      const auto t0 = std::chrono::steady_clock::now();
      const Head head = Head::load(o->head);
      const groom::Environment env = groom::head_environment(head);
      TexelRoots texels;
      if (!o->codec.empty()) texels = texel_roots(head, o->resolution);
      const size_t total = size_t(last - first + 1);
      size_t done = 0;
      std::map<std::string, int> families;
      for (uint64_t seed = first; seed <= last; ++seed) {
        std::vector<std::pair<std::string, groom::Style>> styles;
        const groom::Style base = pick_style(seed, o->family);
        styles.push_back({std::to_string(seed), base});
        if (o->pairs) {
          styles.push_back({std::to_string(seed) + "_curls", groom::with_other_curls(base, seed + 7919)});
          styles.push_back({std::to_string(seed) + "_haircut", groom::with_other_haircut(base, seed + 104729)});
        }
        for (const auto& [name, style] : styles) {
          const std::string stem = o->out + "/style_" + name;
          write_text(stem + ".json", groom::to_json(style));
          if (!o->codec.empty()) {
            const GeometryTexture t = groom::groom_texture(style, env, texels, codec);
            write_texture(stem + ".safetensors", t,
                          {{"style", groom::to_json(style)}, {"frame", "blender"}, {"units", "m"}});
          }
          if (o->strands > 0) {
            const RootSet roots = head.sample_roots(o->strands, seed);
            std::vector<uint8_t> hair;
            const Strands s = groom::grow(style, env, roots, {}, &hair);
            Strands out;
            for (size_t i = 0; i < s.num_strands(); ++i)
              if (hair[i]) out.add_strand(s.strand(i), s.strand_size(i));
            write_hair(stem + "." + o->hair_format, out);
          }
        }
        ++families[groom::family_name(base.family)];
        ++done;
        const double el = seconds_since(t0);
        std::printf("\r[%zu/%zu] seed %llu (%s)  %.1f s elapsed, ETA %.0f s   ", done, total,
                    (unsigned long long)seed, groom::family_name(base.family), el, el / done * (total - done));
        std::fflush(stdout);
      }
      std::printf("\nwrote %zu styles to %s in %.1f s; families:", total, o->out.c_str(), seconds_since(t0));
      for (const auto& [f, n] : families) std::printf(" %s=%d", f.c_str(), n);
      std::printf("\n");
    });
  }

  {
    struct Opts {
      size_t count = 1000, roots = 1000;
      uint64_t first = 0;
      std::string head = default_head_dir();
    };
    auto o = std::make_shared<Opts>();
    CLI::App* c = groom->add_subcommand("stats", "statistics of the style prior over many random styles");
    c->add_option("--count", o->count, "number of styles")->capture_default_str();
    c->add_option("--first-seed", o->first, "first seed")->capture_default_str();
    c->add_option("--roots", o->roots, "roots per style")->capture_default_str();
    c->add_option("--head", o->head, "head directory")->capture_default_str();
    c->callback([o] {
      if (o->count == 0 || o->roots == 0) throw std::invalid_argument("--count and --roots must be positive");
      const auto t0 = std::chrono::steady_clock::now();
      const Head head = Head::load(o->head);
      const groom::Environment env = groom::head_environment(head);
      const RootSet roots = head.sample_roots(o->roots, 12345);
      std::vector<double> lengths, curvatures, curl_freq, penetration, bald;
      std::map<std::string, int> families, curl_types, partings;
      for (size_t k = 0; k < o->count; ++k) {
        const groom::Style s = groom::sample_style(o->first + k);
        std::vector<uint8_t> hair;
        const Strands st = groom::grow(s, env, roots, {}, &hair);
        const groom::GroomStats g = groom::groom_stats(st, hair, env);
        lengths.push_back(g.length_mean);
        curvatures.push_back(g.curvature_mean);
        penetration.push_back(g.penetration_rate);
        bald.push_back(g.bald_fraction);
        // Curl frequency: turns per metre of strand (curls) or waves per metre (type II).
        const auto& l = s.local;
        curl_freq.push_back(l.curl_radius > 0 ? 1.0 / std::sqrt(std::pow(2 * M_PI * l.curl_radius, 2) +
                                                                l.curl_period * l.curl_period)
                                              : l.wave_amplitude > 0 ? 1.0 / l.wave_period : 0.0);
        ++families[groom::family_name(s.family)];
        static const char* roman[] = {"I", "II", "III", "IV", "V", "VI"};
        ++curl_types[std::string("type ") + roman[l.curl_type - 1]];
        ++partings[groom::parting_name(s.global.parting)];
        if ((k + 1) % 50 == 0 || k + 1 == o->count) {
          std::printf("\r[%zu/%zu] %.1f s", k + 1, o->count, seconds_since(t0));
          std::fflush(stdout);
        }
      }
      std::printf("\n");
      auto summary = [](const char* name, std::vector<double> v, double scale, const char* unit) {
        std::sort(v.begin(), v.end());
        double mean = 0;
        for (double x : v) mean += x;
        mean /= double(v.size());
        auto q = [&](double p) { return v[std::min(v.size() - 1, size_t(p * double(v.size() - 1) + 0.5))] * scale; };
        std::printf("%-22s mean %9.3f  min %9.3f  p10 %9.3f  p50 %9.3f  p90 %9.3f  max %9.3f  %s\n", name,
                    mean * scale, q(0), q(0.1), q(0.5), q(0.9), q(1), unit);
      };
      std::printf("over %zu styles x %zu roots:\n", o->count, o->roots);
      summary("strand length", lengths, 1e3, "mm");
      summary("curvature", curvatures, 1e-3, "1/mm");
      summary("curl frequency", curl_freq, 1e-2, "turns/cm");
      summary("penetration rate", penetration, 100, "% of points > 1 mm inside");
      summary("bald fraction", bald, 100, "% of roots");
      auto table = [&](const char* name, const std::map<std::string, int>& m) {
        std::printf("%-22s", name);
        for (const auto& [k, n] : m) std::printf(" %s %.1f%%", k.c_str(), 100.0 * n / double(o->count));
        std::printf("\n");
      };
      table("families", families);
      table("curl types", curl_types);
      table("partings", partings);
    });
  }

  {
    auto out = std::make_shared<std::string>();
    CLI::App* c = groom->add_subcommand("body", "write the neck/shoulder proxy the hair falls onto (OBJ, for renders)");
    c->add_option("--out,-o", *out, "output .obj")->required();
    c->callback([out] {
      write_mesh_obj(*out, groom::body_proxy_mesh(groom::BodyProxy{}), "Perm Hair body proxy (metres, +Z up)");
      std::printf("wrote %s\n", out->c_str());
    });
  }
}

}  // namespace perm::cli
