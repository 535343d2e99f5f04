// `perm info FILE` and `perm convert IN OUT`: statistics and format/frame conversion of hair and root files.
#include <cmath>
#include <algorithm>
#include <cctype>
#include <cstdio>
#include <memory>
#include <string>

#include "cli_outputs.h"
#include "cli_roots.h"
#include "commands.h"
#include "perm/hair.h"
#include "perm/io.h"
#include "perm/safetensors.h"
#include "perm/system.h"

namespace perm::cli {
namespace {

std::string lower_extension(const std::string& path) {
  const size_t slash = path.find_last_of("/\\"), dot = path.find_last_of('.');
  if (dot == std::string::npos || (slash != std::string::npos && dot < slash)) return "";
  std::string e = path.substr(dot + 1);
  std::transform(e.begin(), e.end(), e.begin(), [](unsigned char c) { return char(std::tolower(c)); });
  return e;
}

// Metres per unit of --units (m, cm, mm).
double units_scale(const std::string& units) {
  if (units == "m") return 1.0;
  if (units == "cm") return 0.01;
  if (units == "mm") return 0.001;
  throw std::invalid_argument("--units " + units + ": expected m, cm or mm");
}

// What `perm info` and `perm convert` read: the strands, their extras and what the reader found out, with --units
// applied (points then in metres).
struct ReadHair {
  Strands strands;
  HairAttributes attributes;
  ReadInfo info;
  HairFormat format = HairFormat::Data;
  bool metres = false;  // points are in metres (the file said so, or --units)
};

ReadHair read_hair_for_cli(const std::string& path, int points_per_strand, const std::string& units) {
  ReadHair h;
  h.format = hair_format_from_path(path);
  ReadOptions o;
  o.points_per_strand = points_per_strand;
  h.strands = read_hair(path, &h.attributes, o, &h.info);
  h.metres = h.format == HairFormat::Usda;
  if (units.empty()) return h;
  double scale = units_scale(units);
  if (h.format == HairFormat::Usda) {
    if (h.info.meters_per_unit_authored)
    {
      char mpu[32];
      std::snprintf(mpu, sizeof(mpu), "%g", h.info.meters_per_unit);
      throw std::invalid_argument(path + ": the file says its units (metersPerUnit = " + mpu +
                                  "); --units is for files that do not");
    }
    scale /= h.info.meters_per_unit;  // undo the fallback the reader applied
  }
  if (scale != 1.0) {
    for (float& v : h.strands.points) v = float(double(v) * scale);
    for (float& v : h.attributes.thickness) v = float(double(v) * scale);
  }
  h.metres = true;
  return h;
}

// "units: ..." and "up axis: ..." lines: what was assumed.
void print_assumptions(const ReadHair& h, const std::string& units) {
  if (!h.info.dialect.empty()) std::printf("read as: %s\n", h.info.dialect.c_str());
  if (h.format == HairFormat::Usda) {
    if (!units.empty())
      std::printf("units: %s (--units; metersPerUnit not authored), scaled to metres\n", units.c_str());
    else
      std::printf("units: metersPerUnit = %g (%s), scaled to metres\n", h.info.meters_per_unit,
                  h.info.meters_per_unit_authored ? "authored" : "not authored: USD's fallback");
    std::printf("up axis: %s (%s)%s\n", h.info.up_axis.c_str(),
                h.info.up_axis_authored ? "authored" : "not authored: USD's fallback",
                h.info.up_axis == "Y" ? ", rotated to +Z up: (x, y, z) -> (x, -z, y)" : ", kept (+Z up)");
  } else {
    if (!units.empty())
      std::printf("units: %s (--units), scaled to metres\n", units.c_str());
    else
      std::printf("units: as in the file (the .%s format does not say; --units m|cm|mm to state them)\n",
                  hair_format_name(h.format));
    std::printf("up axis: as in the file (the format does not say; perm convert --from-frame/--to-frame turn it)\n");
  }
}

void print_roots_info(const std::string& path, const std::string& head_dir) {
  std::unique_ptr<Mesh> head;
  if (!head_dir.empty()) head = std::make_unique<Mesh>(head_dir_mesh(head_dir));
  size_t bad = 0;
  const RootSet r = read_roots_reporting(path, head.get(), &bad);
  std::printf("%s: Perm root set, %zu roots\n", path.c_str(), r.size());
  if (bad)
    std::printf("%zu roots with a zero or non-finite normal (%s)\n", bad,
                head ? ("recomputed from " + head_dir).c_str() : "left (0, 0, 0); --head DIR recomputes them");
  if (r.size() == 0) return;
  float lo[3] = {r.positions[0], r.positions[1], r.positions[2]}, hi[3] = {lo[0], lo[1], lo[2]};
  for (size_t i = 0; i < r.size(); ++i)
    for (int k = 0; k < 3; ++k) {
      lo[k] = std::min(lo[k], r.positions[3 * i + k]);
      hi[k] = std::max(hi[k], r.positions[3 * i + k]);
    }
  std::printf("bbox min (%g, %g, %g) max (%g, %g, %g)\n", lo[0], lo[1], lo[2], hi[0], hi[1], hi[2]);
}

void print_hair_info(const std::string& path, int points_per_strand, const std::string& units) {
  const ReadHair h = read_hair_for_cli(path, points_per_strand, units);
  const HairAttributes& a = h.attributes;
  const Strands& s = h.strands;
  const HairFormat f = h.format;
  std::printf("%s: hair file, format .%s\n", path.c_str(), hair_format_name(f));
  print_assumptions(h, units);
  // Statistics over NaN / inf read "length min inf, mean nan": measure the finite strands and name the others.
  size_t non_finite = 0, first_bad = 0;
  for (size_t i = 0; i < s.num_strands(); ++i) {
    const float* p = s.strand(i);
    bool ok = true;
    for (size_t j = 0; j < 3 * s.strand_size(i) && ok; ++j) ok = std::isfinite(p[j]);
    if (!ok && non_finite++ == 0) first_bad = i;
  }
  if (non_finite) {
    std::printf("warning: %zu strands have NaN or infinite points (the first: strand %zu); the statistics below "
                "are of the strands perm convert --sanitize keeps\n", non_finite, first_bad);
  }
  const StrandStats st = strand_stats(non_finite ? sanitize(s) : s);
  std::printf("%s\n", st.to_string(h.metres ? "m" : "file units").c_str());
  if (f == HairFormat::Usda && !a.thickness.empty()) std::printf(".usda: widths per point (thickness)\n");
  if (f == HairFormat::Hair) {
    std::printf(".hair: segments array %s, default segments %u, thickness %s (default %g), transparency %s "
                "(default %g), colour %s (default %g %g %g)\n",
                a.has_segments_array ? "yes" : "no", a.default_segments, a.thickness.empty() ? "no" : "per point",
                a.default_thickness, a.transparency.empty() ? "no" : "per point", a.default_transparency,
                a.colors.empty() ? "no" : "per point", a.default_color[0], a.default_color[1], a.default_color[2]);
    if (!a.info.empty()) std::printf(".hair info: %s\n", a.info.c_str());
  }
}

struct ConvertArgs {
  std::string in, out;
  size_t resample = 0;
  std::string from_frame, to_frame, units, head;
  int points_per_strand = 0;
  bool sanitize = false, ascii = false, obj_pairs = false;
  float min_length = 0.0f;
};

void run_convert(const ConvertArgs& c) {
  if (c.from_frame.empty() != c.to_frame.empty())
    throw std::invalid_argument("convert: --from-frame and --to-frame go together");
  const bool reframe = !c.from_frame.empty();
  const Frame src = reframe ? frame_from_name(c.from_frame) : Frame::Blender;
  const Frame dst = reframe ? frame_from_name(c.to_frame) : Frame::Blender;
  const std::string ein = lower_extension(c.in), eout = lower_extension(c.out);

  // Root sets convert only to root sets (frame change).
  if (ein == "txt" || eout == "txt") {
    if (ein != eout) throw std::invalid_argument("convert: root files (.txt) convert only to .txt");
    if (c.resample || c.sanitize) throw std::invalid_argument("convert: --resample/--sanitize apply to hair files");
    if (!c.units.empty() || c.points_per_strand)
      throw std::invalid_argument("convert: --units/--points-per-strand apply to hair files");
    std::unique_ptr<Mesh> head;
    if (!c.head.empty()) head = std::make_unique<Mesh>(head_dir_mesh(c.head));
    RootSet r = read_roots_reporting(c.in, head.get());
    std::printf("read %s: %zu roots\n", c.in.c_str(), r.size());
    if (reframe) {
      convert_frame(r, src, dst);
      std::printf("frame %s -> %s\n", frame_name(src), frame_name(dst));
    }
    for (size_t i = 0; i < r.size(); ++i)
      if (r.normals[3 * i] == 0 && r.normals[3 * i + 1] == 0 && r.normals[3 * i + 2] == 0)
        throw std::invalid_argument("convert: root " + std::to_string(i) + " of " + c.in +
                                    " has no normal and a root file needs one (--head DIR recomputes it)");
    write_roots(c.out, r);
    std::printf("wrote %s: %zu roots\n", c.out.c_str(), r.size());
    return;
  }

  if (!c.head.empty()) throw std::invalid_argument("convert: --head applies to root files (.txt)");
  const HairFormat fout = hair_format_from_path(c.out);  // fail on a bad extension before any work
  check_output("output", c.out);
  const HairFormat fin = hair_format_from_path(c.in);
  if (fin == HairFormat::Usda && reframe && src != Frame::Blender)
    throw std::invalid_argument("convert: " + c.in + " is read in metres, +Z up (USD says its units and up axis); "
                                "--from-frame " + c.from_frame + " does not apply");
  if (!c.units.empty() && reframe && src == Frame::Perm)
    throw std::invalid_argument("convert: --units and --from-frame perm both state the input's units (perm is cm); "
                                "give one");
  ReadHair h = read_hair_for_cli(c.in, c.points_per_strand, c.units);
  HairAttributes& attrs = h.attributes;
  Strands& s = h.strands;
  std::printf("read %s: %zu strands, %zu points\n", c.in.c_str(), s.num_strands(), s.num_points());
  print_assumptions(h, c.units);
  // Per-point extras carry over between the formats that hold them (.hair all of them, .usda widths).
  const bool holds = fout == HairFormat::Hair || fout == HairFormat::Usda;
  bool keep_attributes = holds && (fin == HairFormat::Hair || (fin == HairFormat::Usda && !attrs.thickness.empty()));
  if (c.sanitize) {
    SanitizeReport rep;
    s = sanitize(s, c.min_length, &rep);
    std::printf("sanitize: %s\n", rep.summary().c_str());
    keep_attributes = keep_attributes && rep.dropped() == 0;
  }
  if (c.resample) {
    s = resample(s, c.resample);
    std::printf("resample: %zu points per strand\n", c.resample);
    keep_attributes = false;  // per-point attributes no longer line up
  }
  if (reframe) {
    convert_frame(s, src, dst);
    std::printf("frame %s -> %s\n", frame_name(src), frame_name(dst));
  }
  WriteOptions o;
  o.ascii = c.ascii;
  o.obj_pairs = c.obj_pairs;
  o.comment = "converted by perm from " + c.in;
  if (keep_attributes) o.attributes = &attrs;
  write_hair(c.out, s, o);
  std::printf("wrote %s: %zu strands, %zu points (%s%s)\n", c.out.c_str(), s.num_strands(), s.num_points(),
              hair_format_name(fout), fout == HairFormat::Ply ? (c.ascii ? " ascii" : " binary") : "");
}

// Any safetensors file (codec, geometry texture, model): its format, metadata and tensors.
void print_tensor_file_info(const std::string& path) {
  const TensorFile f = read_safetensors(path);
  auto fmt = f.metadata.find("format");
  std::printf("%s: %s, %zu tensors\n", path.c_str(), fmt == f.metadata.end() ? "safetensors" : fmt->second.c_str(),
              f.tensors.size());
  for (const auto& [k, v] : f.metadata) {
    if (k == "format") continue;
    const std::string shown = v.size() > 120 ? v.substr(0, 117) + "..." : v;
    std::printf("  meta %-20s %s\n", k.c_str(), shown.c_str());
  }
  for (const auto& [name, t] : f.tensors) {
    std::string shape;
    for (size_t i = 0; i < t.shape.size(); ++i) shape += (i ? ", " : "") + std::to_string(t.shape[i]);
    std::printf("  %-32s %-4s [%s]\n", name.c_str(), dtype_name(t.dtype), shape.c_str());
  }
  if (fmt != f.metadata.end() && fmt->second == "perm-codec") std::printf("(see also `perm codec info %s`)\n", path.c_str());
}

}  // namespace

void register_io_commands(CLI::App& app) {
  auto file = std::make_shared<std::string>();
  auto system = std::make_shared<bool>(false);
  auto info_units = std::make_shared<std::string>();
  auto info_head = std::make_shared<std::string>();
  auto info_pps = std::make_shared<int>(0);
  CLI::App* info = app.add_subcommand(
      "info", "Statistics of a hair file (.data .hair .ply .obj .bin .npy .npz .usda) or root set (.txt), and what "
              "was assumed reading it; --system: this build and CPU");
  info->add_option("file", *file, "hair file, root set (.txt) or model file");
  info->add_flag("--system", *system, "print the kernel set in use, the build and the CPU's features instead");
  info->add_option("--points-per-strand", *info_pps,
                   "a .ply with only vertices, or an (M, 3) .npy: every N consecutive points are one strand")
      ->check(CLI::Range(1, 1 << 24));
  info->add_option("--units", *info_units, "the file's length unit (m, cm, mm): statistics in metres")
      ->check(CLI::IsMember({"m", "cm", "mm"}));
  info->add_option("--head", *info_head, "root set: head directory whose surface gives zero / NaN normals");
  info->callback([file, system, info_units, info_head, info_pps] {
    if (*system) {
      if (!file->empty()) throw std::invalid_argument("info: give a file or --system, not both");
      std::fputs(describe_system(system_info()).c_str(), stdout);
      return;
    }
    if (file->empty()) throw std::invalid_argument("info: a file is required (or --system)");
    const std::string ext = lower_extension(*file);
    if (ext == "txt") return print_roots_info(*file, *info_head);
    if (!info_head->empty()) throw std::invalid_argument("info: --head applies to root sets (.txt)");
    if (ext == "safetensors") return print_tensor_file_info(*file);
    print_hair_info(*file, *info_pps, *info_units);
  });

  auto c = std::make_shared<ConvertArgs>();
  CLI::App* conv = app.add_subcommand(
      "convert", "Convert between hair formats (by extension), optionally sanitize, resample and change frame");
  conv->add_option("input", c->in, "input hair file (.data .hair .ply .obj .bin .npy .npz .usda) or root set (.txt)")
      ->required();
  conv->add_option("output", c->out, "output file; format from its extension")->required();
  conv->add_option("--resample", c->resample, "arc-length resample every strand to N points (needs --sanitize "
                                              "if the file has 0/1-point or zero-length strands)")
      ->check(CLI::Range(size_t(2), size_t(1) << 20));
  conv->add_option("--from-frame", c->from_frame, "frame of the input: blender | perm | usc");
  conv->add_option("--to-frame", c->to_frame, "frame of the output: blender | perm | usc");
  conv->add_flag("--sanitize", c->sanitize, "drop strands with < 2 points, NaN/inf or length <= --min-length");
  conv->add_option("--min-length", c->min_length, "with --sanitize: minimum strand length (file units)");
  conv->add_flag("--ascii", c->ascii, ".ply: write ascii instead of binary_little_endian");
  conv->add_flag("--obj-pairs", c->obj_pairs, ".obj: one 'l i j' line per segment (Perm style)");
  conv->add_option("--points-per-strand", c->points_per_strand,
                   "a .ply with only vertices, or an (M, 3) .npy: every N consecutive points are one strand")
      ->check(CLI::Range(1, 1 << 24));
  conv->add_option("--units", c->units, "the input's length unit (m, cm, mm): points are scaled to metres")
      ->check(CLI::IsMember({"m", "cm", "mm"}));
  conv->add_option("--head", c->head, "root sets: head directory whose surface gives zero / NaN normals");
  conv->callback([c] { run_convert(*c); });
}

}  // namespace perm::cli
