// Hair files, root sets and coordinate frames.
//
// Hair formats (chosen by file extension, or named explicitly for byte buffers):
//   .data  USC-HairSalon / Perm (PERM_REFERENCE §3.1): int32 #C, then per strand int32 n + n*3 float32,
//          little-endian, no header. Ragged counts, 0- and 1-point strands are kept as read.
//   .hair  Cem Yuksel's format: 128-byte header ("HAIR", #C, #P, array flags, default segments / thickness /
//          transparency / colour, 88-byte info), then the segments (uint16 #C, segments = points - 1),
//          points (float32 #P*3), thickness (#P), transparency (#P) and colour (#P*3) arrays, each only if
//          its flag bit is set. Extras come back in HairAttributes.
//   .ply   vertex element with x y z (float or double) plus a strand element. We write
//            element vertex P / property float x, y, z / element strand C / property int vertex_count
//          (binary_little_endian by default, ascii on request). On read we accept ascii,
//          binary_little_endian and binary_big_endian; the strand element may be called strand, strands,
//          curve, curves, hair or polyline and carry a count (vertex_count, num_vertices, count, nverts,
//          num_points, points) or `segments` (= points - 1), or a list of vertex indices (vertex_indices or
//          vertex_index); the count may be of any integer type and is also found as nsegs / num_segments
//          (segments, hairutil / CT2Hair). Without a strand element: an `edge` element of vertex1 vertex2
//          pairs (chained head to tail like .obj segments; vertices on no edge are dropped), else a per-vertex
//          strand_id / curve_id / hair_id grouping consecutive vertices, else ReadOptions::points_per_strand.
//          Other vertex properties (colours, normals, lists) are skipped whatever their type.
//   .obj   polylines: `v x y z` and `l i j ...` (1-based or negative indices). Pair lines (PERM §3.2) and long
//          chains are both accepted; segments are chained head to tail into strands, in the order of each
//          strand's first vertex. We write one `l` chain per strand, or pairs with WriteOptions::obj_pairs.
//          OBJ cannot hold 0-point strands (writing one throws).
//   .bin   CT2Hair: int32 #C, then per strand int32 n + n*7 float32 (x y z and four more values), little-endian.
//          We keep x y z and drop the other four; we write them as zeros.
//   .npy   a float32 (or float64, converted) C-order array of shape (#C, P, 3): #C strands of P points each, or
//          (#P, 3) with ReadOptions::points_per_strand. NPY versions 1-3, either byte order, are read; we write
//          version 1, '<f4' (what numpy.save writes). Ragged or 0-point strands cannot be written (throws).
//   .npz   a ZIP of .npy members: we read "strands.npy", else the only (N, P, 3) member, stored or deflated;
//          we write one stored member "strands.npy".
//   .usda  USD text layer (.usd too, when it is text; crate .usd / .usdc are refused by name): every
//          `def BasisCurves` prim, in file order; its curveVertexCounts and points (the earliest time sample when
//          there is no default), widths when per point. Cubic bezier curves keep their anchors (every 3rd point);
//          bspline / catmullRom control points are the strand's points.
//          The layer's metersPerUnit and upAxis (USD's fallbacks 0.01 and "Y" when not authored) are undone:
//          points come back in metres, +Z up (Y-up (x, y, z) -> (x, -z, y)). Prim transforms are not applied.
//          We write `metersPerUnit = 1`, `upAxis = "Z"`, one linear BasisCurves "hair" prim; every strand
//          needs >= 2 points (USD linear curves), and HairAttributes::thickness becomes per-vertex widths.
// Text formats are written with the shortest round-trip float text, so every writer -> reader pair gives
// bit-equal floats. Text readers reject NaN/inf coordinates; binary readers keep them (see sanitize()).
//
// Every reader checks each count against the bytes that remain before allocating, and throws
// std::runtime_error naming the file and field, e.g.
//   "hair.data: strand 17 claims 4000000 points (48000000 bytes) but only 1200 bytes remain".
//
// Frames (all right-handed; see frame_transform()):
//   blender  ours: metres, +Z up, face toward -Y
//   perm     official Perm: centimetres, +Y up, face toward +Z      blender = (x, -z, y) / 100
//   usc      USC-HairSalon: metres,      +Y up, face toward +Z      blender = (x, -z, y)
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "perm/roots.h"
#include "perm/strands.h"

namespace perm {

enum class HairFormat { Data, Hair, Ply, Obj, Bin, Npy, Npz, Usda };

// Format from the (case-insensitive) extension of `path`; throws std::invalid_argument for any other.
HairFormat hair_format_from_path(const std::string& path);
const char* hair_format_name(HairFormat f);  // "data", "hair", "ply", "obj", "bin", "npy", "npz", "usda"

// Extras of a Cem Yuksel .hair file: defaults and optional per-point arrays (thickness, transparency, colors
// RGB in [0, 1]), empty when the file does not carry them.
// C++: #P, #P and #P*3 floats.
// Python: float32 (P,), (P,) and (P, 3); assigning an array copies it; sizes are checked when writing.
struct HairAttributes {
  uint32_t default_segments = 0;                 // segments per strand when there is no segments array
  float default_thickness = 1.0f;                // when there is no thickness array
  float default_transparency = 0.0f;             // when there is no transparency array
  // RGB in [0, 1] when there is no colour array.
  // Python: (r, g, b) floats.
  float default_color[3] = {1.0f, 1.0f, 1.0f};
  // Free text, at most 88 bytes in the file (NULs stripped on read).
  std::string info;
  bool has_segments_array = false;               // read: the file had a segments array (write ignores it)
  // Per-point thickness, or empty.
  // C++: #P floats.
  // Python: float32 (P,).
  std::vector<float> thickness;
  // Per-point transparency, or empty.
  // C++: #P floats.
  // Python: float32 (P,).
  std::vector<float> transparency;
  // Per-point RGB, or empty.
  // C++: #P*3 floats.
  // Python: float32 (P, 3).
  std::vector<float> colors;
};

struct ReadOptions {
  // .ply with only a vertex element (no strand, edge or strand_id), or an (#P, 3) .npy: every run of this many
  // consecutive points is one strand. 0: such a file is refused (`perm convert/info --points-per-strand N`).
  // Ignored when the file says where its strands start.
  int points_per_strand = 0;
};

// What a reader learnt about the file besides the strands (for `perm info`).
struct ReadInfo {
  std::string dialect;            // how the file said where strands start, e.g. "binary_little_endian, strand
                                  // element with segment counts (nsegs)"; the .npz member read; "" if nothing to say
  double meters_per_unit = 1.0;   // .usda: the layer's metersPerUnit; points were multiplied by it
  bool meters_per_unit_authored = false;
  std::string up_axis = "Z";      // .usda: the layer's upAxis ("Y": points were rotated to +Z up)
  bool up_axis_authored = false;
};

struct WriteOptions {
  bool ascii = false;       // .ply: ascii instead of binary_little_endian
  bool obj_pairs = false;   // .obj: one `l i j` line per segment (PERM §3.2) instead of one chain per strand
  const HairAttributes* attributes = nullptr;  // .hair: defaults and per-point arrays to write (sizes checked);
                                               // .usda: thickness (#P) becomes per-vertex widths
  std::string comment;      // .ply / .obj / .usda comment line; .hair info when attributes is null
};

// Reads a hair file; the format comes from the extension (.data .hair .ply .obj .bin .npy .npz .usda, see
// docs/FORMATS.md). Points keep the file's units and frame (see convert_frame), except .usda: metres, +Z up.
// `attributes` receives the .hair extras (.usda: widths as thickness; for other formats it is reset to defaults);
// `info` what else the reader found out: dialect (how the file said where strands start), meters_per_unit,
// meters_per_unit_authored, up_axis ('Y' or 'Z'), up_axis_authored. points_per_strand: a .ply with only vertices,
// or an (M, 3) .npy, is cut into strands of that many points. A corrupt file is an error naming the file and field.
// C++: `attributes` and `info` are optional pointers (null: not wanted).
// Python: returns Strands; with ``attributes=True`` also HairAttributes; with ``info=True`` also a dict (dialect
// str, meters_per_unit float, the *_authored bool, up_axis str). Order: (strands, attributes, info). A corrupt file
// raises RuntimeError.
Strands read_hair(const std::string& path, HairAttributes* attributes = nullptr, const ReadOptions& options = {},
                  ReadInfo* info = nullptr);
// The same from the bytes of a hair file in memory (fuzzers, network), of `format` ('data', 'hair', 'ply', 'obj',
// 'bin', 'npy', 'npz', 'usda'); `name` is used in error messages.
Strands parse_hair(const uint8_t* data, size_t size, HairFormat format, const std::string& name = "<memory>",
                   HairAttributes* attributes = nullptr, const ReadOptions& options = {}, ReadInfo* info = nullptr);

// Writes `strands` (validated first) in the format of the extension. ascii: .ply as text; obj_pairs: .obj with
// one ``l i j`` per segment (official Perm style); attributes: HairAttributes for .hair. Floats round-trip exactly
// in every format. Written to a temporary file beside `path` and renamed, so a failed write never leaves a half
// file in place of the user's (the old file stays intact).
void write_hair(const std::string& path, const Strands& strands, const WriteOptions& options = {});
// The bytes write_hair would write, as bytes.
std::vector<uint8_t> encode_hair(const Strands& strands, HairFormat format, const WriteOptions& options = {});

// Reads a Perm root file (PERM_REFERENCE §3.3): line 1 N, then 2N lines "x y z" alternating position and normal,
// in the file's frame (official files: perm, cm). Normals are normalised on read. A zero or non-finite normal (0 0
// 0, nan, inf) does not refuse the file: it is left (0, 0, 0) and its root index listed in bad_normals. Non-finite
// positions are errors.
// C++: bad_normals (optional) receives the indices.
// Python: returns (positions float32 (N, 3), normals float32 (N, 3) unit length); with ``bad_normals=True`` a
// third item, int64 (B,), lists those roots.
RootSet read_roots(const std::string& path, std::vector<size_t>* bad_normals = nullptr);
RootSet parse_roots(const std::string& text, const std::string& name = "<memory>",
                    std::vector<size_t>* bad_normals = nullptr);
// Give the roots `bad` (from read_roots) a normal: fallback(position xyz, normal xyz out), e.g. the scalp's
// normal at that point; the result is normalised (a zero result stays zero). io knows no head: the caller does.
void fill_root_normals(RootSet& roots, const std::vector<size_t>& bad,
                       const std::function<void(const float* position, float* normal)>& fallback);
// Writes a Perm root file from positions (N, 3) and normals (N, 3): one normal per root (unit or not, non-zero).
// Full float precision (round-trips bit-exactly).
void write_roots(const std::string& path, const RootSet& roots);
std::string format_roots(const RootSet& roots);

// ---- frames -------------------------------------------------------------------------------------------
enum class Frame { Blender, Perm, Usc };
Frame frame_from_name(const std::string& name);  // "blender", "perm", "usc" (case-insensitive); throws
const char* frame_name(Frame f);

// p_dst = scale * R * p_src (R a signed axis permutation, row-major 3x3).
struct FrameTransform {
  float rotation[9];
  double scale;
};
// (R float32 (3, 3), scale) with p_dst = scale * R @ p_src. Frames: 'blender' (ours: m, +Z up, face -Y), 'perm'
// (official: cm, +Y up, face +Z), 'usc' (m, +Y up, face +Z).
FrameTransform frame_transform(Frame src, Frame dst);

// Converts from frame `src` to `dst` ('blender', 'perm', 'usc'): points are rotated and scaled; directions
// (normals, tangents: directions = true, and a RootSet's normals) only rotated.
// C++: in place; xyz is #count*3 floats.
// Python: a converted copy of Strands or of a float array (..., 3); the input is not modified.
void convert_frame(float* xyz, size_t count, Frame src, Frame dst, bool directions = false);  // count points
void convert_frame(Strands& strands, Frame src, Frame dst);
void convert_frame(RootSet& roots, Frame src, Frame dst);


// Bound in Python only (native/python/src), documented here:
// Python perm.read_hair_info: Summary of a hair file: dict with format, strands, points, min_points, max_points,
// attributes, and what the reader found out (dialect, meters_per_unit(_authored), up_axis(_authored); see read_hair).

}  // namespace perm
