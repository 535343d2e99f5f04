// Hair `.ply`: a vertex element (x y z) plus a strand element giving the point or segment count of each strand
// (or a list of vertex indices), else an edge element of vertex pairs, else a per-vertex strand id, else a fixed
// number of points per strand given by the caller. ASCII, binary little- and big-endian on read.
#include <algorithm>
#include <limits>

#include "io/io_detail.h"

namespace perm::io_detail {
namespace {

enum class Type { Int8, UInt8, Int16, UInt16, Int32, UInt32, Float32, Float64 };

bool parse_type(std::string_view t, Type& out) {
  static const struct { const char* name; Type type; } kTypes[] = {
      {"char", Type::Int8},     {"int8", Type::Int8},     {"uchar", Type::UInt8},    {"uint8", Type::UInt8},
      {"short", Type::Int16},   {"int16", Type::Int16},   {"ushort", Type::UInt16},  {"uint16", Type::UInt16},
      {"int", Type::Int32},     {"int32", Type::Int32},   {"uint", Type::UInt32},    {"uint32", Type::UInt32},
      {"float", Type::Float32}, {"float32", Type::Float32}, {"double", Type::Float64}, {"float64", Type::Float64}};
  for (const auto& k : kTypes)
    if (t == k.name) {
      out = k.type;
      return true;
    }
  return false;
}

size_t type_size(Type t) {
  switch (t) {
    case Type::Int8: case Type::UInt8: return 1;
    case Type::Int16: case Type::UInt16: return 2;
    case Type::Int32: case Type::UInt32: case Type::Float32: return 4;
    case Type::Float64: return 8;
  }
  return 1;
}
bool is_integer(Type t) { return t != Type::Float32 && t != Type::Float64; }

// What the reader does with a property.
enum class Role { Skip, X, Y, Z, StrandId, Count, Segments, Indices, EdgeFrom, EdgeTo };

struct Property {
  std::string name;
  Type type = Type::Float32;
  bool is_list = false;
  Type count_type = Type::UInt8;  // lists only
  Role role = Role::Skip;
};

struct Element {
  std::string name;
  uint64_t count = 0;
  std::vector<Property> props;
  bool is_vertex = false, is_strand = false, is_edge = false;
};

bool is_strand_element(std::string_view n) {
  return n == "strand" || n == "strands" || n == "curve" || n == "curves" || n == "hair" || n == "polyline" ||
         n == "polylines";
}
bool is_count_name(std::string_view n) {
  return n == "vertex_count" || n == "num_vertices" || n == "count" || n == "nverts" || n == "num_points" ||
         n == "points" || n == "point_count" || n == "size";
}
bool is_segments_name(std::string_view n) {
  return n == "segments" || n == "segment_count" || n == "nsegs" || n == "num_segments";  // nsegs: hairutil, CT2Hair
}
bool is_strand_id_name(std::string_view n) { return n == "strand_id" || n == "curve_id" || n == "hair_id"; }

enum class Encoding { Ascii, BinaryLE, BinaryBE };

// Reads property values one at a time from the body, in either encoding, checking bounds.
class ValueSource {
 public:
  ValueSource(const uint8_t* data, size_t size, Encoding enc, const std::string& name)
      : p_(data), end_(data + size), enc_(enc), name_(name) {}

  size_t remaining() const { return size_t(end_ - p_); }
  bool binary() const { return enc_ != Encoding::Ascii; }
  bool little_endian() const { return enc_ == Encoding::BinaryLE; }
  // n raw body bytes (binary only); the caller has checked n <= remaining().
  const uint8_t* take_raw(size_t n) {
    const uint8_t* q = p_;
    p_ += n;
    return q;
  }

  // One value of `type` as double (exact for every PLY type); float32 text is parsed as float so that the
  // shortest round-trip text gives back the same bits.
  // `label()` names the field; it is only called to build an error message.
  template <typename Label>
  double value(Type type, const Label& label) {
    if (enc_ == Encoding::Ascii) return ascii_value(type, label);
    const size_t n = type_size(type);
    if (n > remaining())
      fail(name_, label() + " needs " + std::to_string(n) + " bytes but the file ends (" +
                      std::to_string(remaining()) + " bytes remain)");
    const bool le = enc_ == Encoding::BinaryLE;
    const uint8_t* q = p_;
    p_ += n;
    switch (type) {
      case Type::Int8: return double(int8_t(*q));
      case Type::UInt8: return double(*q);
      case Type::Int16: return double(load<int16_t>(q, le));
      case Type::UInt16: return double(load<uint16_t>(q, le));
      case Type::Int32: return double(load<int32_t>(q, le));
      case Type::UInt32: return double(load<uint32_t>(q, le));
      case Type::Float32: return double(load<float>(q, le));
      case Type::Float64: return load<double>(q, le);
    }
    return 0;
  }

  bool at_end_ignoring_space() {
    if (enc_ != Encoding::Ascii) return p_ == end_;
    while (p_ < end_ && (is_space(char(*p_)) || *p_ == '\n' || *p_ == '\r')) ++p_;
    return p_ == end_;
  }

 private:
  template <typename Label>
  double ascii_value(Type type, const Label& label) {
    while (p_ < end_ && (is_space(char(*p_)) || *p_ == '\n' || *p_ == '\r')) ++p_;
    const uint8_t* b = p_;
    while (p_ < end_ && !(is_space(char(*p_)) || *p_ == '\n' || *p_ == '\r')) ++p_;
    std::string_view tok(reinterpret_cast<const char*>(b), size_t(p_ - b));
    if (tok.empty()) fail(name_, label() + ": expected a number but the file ends");
    if (type == Type::Float32) {
      float f;
      if (!parse_float(tok, f) || !std::isfinite(f))
        fail(name_, label() + ": expected a finite float, got " + quote(tok));
      return double(f);
    }
    double d;
    if (!parse_double(tok, d) || !std::isfinite(d))
      fail(name_, label() + ": expected a finite number, got " + quote(tok));
    if (is_integer(type) && d != std::floor(d)) fail(name_, label() + ": expected an integer, got " + quote(tok));
    return d;
  }

  const uint8_t* p_;
  const uint8_t* end_;
  Encoding enc_;
  const std::string& name_;
};

// Smallest number of body bytes one row of `e` can occupy (lists may be empty).
size_t min_row_bytes(const Element& e, Encoding enc) {
  size_t n = 0;
  for (const Property& p : e.props)
    n += enc == Encoding::Ascii ? 1 : type_size(p.is_list ? p.count_type : p.type);
  return n;
}

// Integral, in [lo, hi]; names the field otherwise.
template <typename Label>
int64_t as_count(double v, double lo, double hi, const std::string& name, const Label& label) {
  if (!(v >= lo && v <= hi) || v != std::floor(v))
    fail(name, label() + " = " + std::to_string(v) + " is not an integer in [" + std::to_string(int64_t(lo)) + ", " +
                   std::to_string(int64_t(hi)) + "]");
  return int64_t(v);
}

}  // namespace

Strands parse_ply(const uint8_t* data, size_t size, const std::string& name, const ReadOptions& options,
                  ReadInfo* info) {
  std::string_view text(reinterpret_cast<const char*>(data), size);
  if (text.substr(0, 3) != "ply" || (size > 3 && data[3] != '\n' && data[3] != '\r'))
    fail(name, "bad magic (expected \"ply\" on the first line); not a PLY file");
  // Header: up to the line "end_header".
  LineReader lines(text);
  std::string_view line;
  lines.next(line);
  Encoding enc = Encoding::Ascii;
  bool have_format = false, have_end = false;
  std::vector<Element> elements;
  while (lines.next(line)) {
    const std::string where = "header line " + std::to_string(lines.line_no());
    size_t pos = 0;
    const std::string_view key = next_token(line, pos);
    if (key.empty() || key == "comment" || key == "obj_info") continue;
    if (key == "end_header") {
      have_end = true;
      break;
    }
    if (key == "format") {
      const std::string_view f = next_token(line, pos), ver = next_token(line, pos);
      if (f == "ascii") enc = Encoding::Ascii;
      else if (f == "binary_little_endian") enc = Encoding::BinaryLE;
      else if (f == "binary_big_endian") enc = Encoding::BinaryBE;
      else fail(name, where + ": unknown format " + quote(f) + " (expected ascii, binary_little_endian or "
                                                               "binary_big_endian)");
      if (ver != "1.0") fail(name, where + ": unsupported PLY version " + quote(ver) + " (expected 1.0)");
      have_format = true;
    } else if (key == "element") {
      Element e;
      e.name = std::string(next_token(line, pos));
      long long c = -1;
      const std::string_view ctok = next_token(line, pos);
      if (e.name.empty() || !parse_int(ctok, c) || c < 0)
        fail(name, where + ": element " + quote(e.name) + " needs a non-negative count, got " + quote(ctok));
      e.count = uint64_t(c);
      e.is_vertex = e.name == "vertex" || e.name == "vertices";
      e.is_strand = is_strand_element(e.name);
      e.is_edge = e.name == "edge" || e.name == "edges";
      elements.push_back(std::move(e));
    } else if (key == "property") {
      if (elements.empty()) fail(name, where + ": property before any element");
      Property p;
      std::string_view t = next_token(line, pos);
      if (t == "list") {
        p.is_list = true;
        const std::string_view ct = next_token(line, pos);
        if (!parse_type(ct, p.count_type) || !is_integer(p.count_type))
          fail(name, where + ": list count type " + quote(ct) + " is not an integer type");
        t = next_token(line, pos);
      }
      if (!parse_type(t, p.type)) fail(name, where + ": unknown property type " + quote(t));
      p.name = std::string(next_token(line, pos));
      if (p.name.empty()) fail(name, where + ": property without a name");
      elements.back().props.push_back(std::move(p));
    } else {
      fail(name, where + ": unexpected keyword " + quote(key));
    }
  }
  if (!have_end) fail(name, "header has no end_header line");
  if (!have_format) fail(name, "header has no format line");

  // Roles: which properties we read.
  const Element* vertex = nullptr;
  const Element* strand = nullptr;
  const Element* edge = nullptr;
  for (Element& e : elements) {
    if (e.count > 0 && e.props.empty())
      fail(name, "element " + quote(e.name) + " has " + std::to_string(e.count) + " rows but no properties");
    if (e.is_vertex) {
      if (vertex) fail(name, "two vertex elements");
      vertex = &e;
      for (Property& p : e.props) {
        if (p.is_list) continue;
        if (p.name == "x") p.role = Role::X;
        else if (p.name == "y") p.role = Role::Y;
        else if (p.name == "z") p.role = Role::Z;
        else if (is_strand_id_name(p.name)) p.role = Role::StrandId;
      }
    } else if (e.is_strand) {
      if (strand) fail(name, "two strand elements (" + strand->name + ", " + e.name + ")");
      strand = &e;
      for (Property& p : e.props) {
        if (p.is_list && (p.name == "vertex_indices" || p.name == "vertex_index")) p.role = Role::Indices;
        else if (!p.is_list && is_count_name(p.name)) p.role = Role::Count;
        else if (!p.is_list && is_segments_name(p.name)) p.role = Role::Segments;
      }
      int roles = 0;
      for (const Property& p : e.props) roles += p.role != Role::Skip;
      if (roles != 1)
        fail(name, "element " + quote(e.name) + " must have exactly one of a point count (vertex_count...), "
                   "segments (nsegs...), or a vertex_indices list; found " + std::to_string(roles));
    } else if (e.is_edge) {
      if (edge) fail(name, "two edge elements");
      edge = &e;
      for (Property& p : e.props) {
        if (p.is_list) continue;
        if (p.name == "vertex1" || p.name == "v1") p.role = Role::EdgeFrom;
        else if (p.name == "vertex2" || p.name == "v2") p.role = Role::EdgeTo;
      }
      for (const Role want : {Role::EdgeFrom, Role::EdgeTo})
        if (std::count_if(e.props.begin(), e.props.end(), [&](const Property& p) { return p.role == want; }) != 1)
          fail(name, "element " + quote(e.name) + " must have one scalar vertex1 and one scalar vertex2 property");
    }
  }
  if (!vertex) fail(name, "no vertex element");
  for (const char axis : {'x', 'y', 'z'}) {
    const Role want = axis == 'x' ? Role::X : axis == 'y' ? Role::Y : Role::Z;
    if (std::none_of(vertex->props.begin(), vertex->props.end(), [&](const Property& p) { return p.role == want; }))
      fail(name, std::string("vertex element has no scalar property ") + axis);
  }
  const bool has_id =
      std::any_of(vertex->props.begin(), vertex->props.end(), [](const Property& p) { return p.role == Role::StrandId; });
  if (vertex->count > uint64_t(std::numeric_limits<int32_t>::max()))
    fail(name, "vertex count " + std::to_string(vertex->count) + " exceeds 2^31-1");
  // A strand element without rows says nothing when there are vertices: look for the other ways.
  if (strand && strand->count == 0 && vertex->count > 0) strand = nullptr;
  // Where strands start, in order of preference: the strand element, edges, per-vertex ids, the caller's count.
  const bool use_edges = !strand && edge;
  const bool use_ids = !strand && !edge && has_id;
  const bool use_fixed = !strand && !edge && !has_id;
  if (use_fixed) {
    if (options.points_per_strand <= 0)
      fail(name, "no strand element (strand/curve with vertex_count, nsegs or vertex_indices), no edge element and "
                 "no per-vertex strand_id: cannot tell where strands start (give the points per strand, "
                 "--points-per-strand N)");
    if (vertex->count % uint64_t(options.points_per_strand) != 0)
      fail(name, std::to_string(vertex->count) + " vertices are not a whole number of strands of " +
                     std::to_string(options.points_per_strand) + " points (points_per_strand)");
  }

  // Body.
  const size_t body = lines.offset();
  ValueSource src(data + body, size - body, enc, name);
  std::vector<float> xyz;
  std::vector<double> ids;
  std::vector<int64_t> counts;                     // per strand, points
  std::vector<int32_t> index_starts{0}, indices;   // per-strand vertex lists
  std::vector<std::pair<int32_t, int32_t>> edges;  // edge element: vertex1 -> vertex2
  for (const Element& e : elements) {
    const size_t row = min_row_bytes(e, enc);
    if (e.count > 0 && e.count > src.remaining() / row)
      fail(name, "element " + quote(e.name) + " claims " + std::to_string(e.count) + " rows (at least " +
                     std::to_string(row) + " bytes each) but only " + std::to_string(src.remaining()) +
                     " bytes remain");
    const size_t n = size_t(e.count);
    if (&e == vertex) {
      reserve_huge(xyz, 3 * n);
      xyz.resize(3 * n);
      if (use_ids) ids.resize(n);
    } else if (&e == strand) {
      bool lists = false;
      for (const Property& p : e.props) lists |= p.role == Role::Indices;
      if (lists) index_starts.reserve(n + 1);
      else counts.resize(n);
    } else if (&e == edge && use_edges) {
      edges.resize(n);
    }
    // Fast path: binary vertices that are exactly float x, y, z (what we write).
    if (&e == vertex && src.binary() && e.props.size() == 3 && !has_id &&
        std::all_of(e.props.begin(), e.props.end(), [&](const Property& p) {
          return !p.is_list && p.type == Type::Float32 && p.role == (&p == &e.props[0]   ? Role::X
                                                                     : &p == &e.props[1] ? Role::Y
                                                                                         : Role::Z);
        })) {
      const uint8_t* raw = src.take_raw(12 * n);
      if (src.little_endian()) {
        load_floats_le(xyz.data(), raw, 3 * n);
      } else {
        for (size_t k = 0; k < 3 * n; ++k) xyz[k] = load<float>(raw + 4 * k, false);
      }
      continue;
    }
    for (size_t i = 0; i < n; ++i) {
      for (const Property& p : e.props) {
        if (p.is_list) {
          auto field = [&] { return e.name + " " + std::to_string(i) + " " + p.name + " count"; };
          const double lc = src.value(p.count_type, field);
          const int64_t len = as_count(lc, 0, double(std::numeric_limits<int32_t>::max()), name, field);
          const size_t min_bytes = enc == Encoding::Ascii ? 1 : type_size(p.type);
          if (size_t(len) > src.remaining() / min_bytes)
            fail(name, field() + " claims " + std::to_string(len) + " items but only " +
                           std::to_string(src.remaining()) + " bytes remain");
          auto item = [&] { return e.name + " " + std::to_string(i) + " " + p.name; };
          for (int64_t k = 0; k < len; ++k) {
            const double v = src.value(p.type, item);
            if (p.role == Role::Indices) {
              const int64_t idx = as_count(v, 0, double(vertex->count) - 1, name, item);
              indices.push_back(int32_t(idx));
              if (indices.size() > size_t(std::numeric_limits<int32_t>::max()))
                fail(name, item() + ": more than 2^31-1 indices in total");
            }
          }
          if (p.role == Role::Indices) index_starts.push_back(int32_t(indices.size()));
          continue;
        }
        auto field_name = [&] { return e.name + " " + std::to_string(i) + " " + p.name; };
        const double v = src.value(p.type, field_name);
        switch (p.role) {
          case Role::X: case Role::Y: case Role::Z: {
            // A double beyond the float range becomes +-inf (binary keeps it, text rejects it).
            const float f = std::abs(v) <= double(std::numeric_limits<float>::max()) || std::isnan(v)
                                ? float(v)
                                : std::copysign(std::numeric_limits<float>::infinity(), float(v > 0 ? 1 : -1));
            if (enc == Encoding::Ascii && !std::isfinite(f))
              fail(name, field_name() + ": " + std::to_string(v) + " is outside the float32 range");
            xyz[3 * i + size_t(p.role == Role::X ? 0 : p.role == Role::Y ? 1 : 2)] = f;
            break;
          }
          case Role::StrandId:
            if (use_ids) ids[i] = v;
            break;
          case Role::EdgeFrom: case Role::EdgeTo:
            if (use_edges) {
              const int32_t idx = int32_t(as_count(v, 0, double(vertex->count) - 1, name, field_name));
              (p.role == Role::EdgeFrom ? edges[i].first : edges[i].second) = idx;
            }
            break;
          case Role::Count:
            counts[i] = as_count(v, 0, double(vertex->count), name, field_name);
            break;
          case Role::Segments:
            counts[i] = as_count(v, 0, double(vertex->count) - 1, name, field_name) + 1;
            break;
          default: break;
        }
      }
    }
  }
  if (!src.at_end_ignoring_space())
    fail(name, std::to_string(src.remaining()) + " unexpected bytes after the last element");

  Strands s;
  const size_t nv = size_t(vertex->count);
  auto say = [&](const std::string& how) {
    if (info)
      info->dialect = std::string(enc == Encoding::Ascii ? "ascii" : enc == Encoding::BinaryLE ? "binary_little_endian"
                                                                                                 : "binary_big_endian") +
                      ", " + how;
  };
  if (strand) {
    const Property* role = nullptr;
    for (const Property& p : strand->props)
      if (p.role != Role::Skip) role = &p;
    say(strand->name + " element with " +
        (role->role == Role::Indices ? "vertex index lists" : role->role == Role::Count ? "point counts"
                                                                                         : "segment counts") +
        " (" + role->name + ")" + (edge ? ", edge element not used" : ""));
  }
  if (strand && !counts.empty()) {
    int64_t total = 0;
    s.offsets.assign(counts.size() + 1, 0);
    for (size_t i = 0; i < counts.size(); ++i) {
      total += counts[i];
      if (total > int64_t(nv))
        fail(name, strand->name + " " + std::to_string(i) + ": point counts run past the " + std::to_string(nv) +
                       " vertices");
      s.offsets[i + 1] = int32_t(total);
    }
    if (total != int64_t(nv))
      fail(name, strand->name + " point counts sum to " + std::to_string(total) + " but there are " +
                     std::to_string(nv) + " vertices");
    s.points = std::move(xyz);
  } else if (strand && index_starts.size() > 1) {
    s.offsets = std::move(index_starts);
    s.points.resize(3 * indices.size());
    for (size_t k = 0; k < indices.size(); ++k)
      std::copy_n(xyz.data() + 3 * size_t(indices[k]), 3, s.points.data() + 3 * k);
  } else if (strand) {
    // A strand element with zero rows and no vertices: no strands.
  } else if (use_edges) {
    say(edge->name + " element (vertex1 -> vertex2, chained into strands)");
    for (size_t i = 0; i < edges.size(); ++i)
      if (edges[i].first == edges[i].second)
        fail(name, edge->name + " " + std::to_string(i) + " joins vertex " + std::to_string(edges[i].first) +
                       " to itself");
    s = chain_segments(xyz.data(), nv, edges, {}, name, 0);
    if (s.num_points() < nv && info)
      info->dialect += "; " + std::to_string(nv - s.num_points()) + " vertices on no edge dropped";
  } else if (use_ids) {
    say("per-vertex strand id (runs of equal ids)");
    // Per-vertex ids: runs of equal consecutive ids are strands.
    s.points = std::move(xyz);
    s.offsets.assign(1, 0);
    for (size_t i = 1; i < nv; ++i)
      if (ids[i] != ids[i - 1]) s.offsets.push_back(int32_t(i));
    if (nv > 0) s.offsets.push_back(int32_t(nv));
  } else {
    say("vertices only, " + std::to_string(options.points_per_strand) + " points per strand (points_per_strand)");
    const size_t pps = size_t(options.points_per_strand);
    s.points = std::move(xyz);
    s.offsets.resize(nv / pps + 1);
    for (size_t i = 0; i < s.offsets.size(); ++i) s.offsets[i] = int32_t(i * pps);
  }
  return s;
}

std::vector<uint8_t> encode_ply(const Strands& s, const WriteOptions& options) {
  if (options.ascii) require_finite_points(s, ".ply ascii writer");
  std::string h = "ply\n";
  h += options.ascii ? "format ascii 1.0\n" : "format binary_little_endian 1.0\n";
  h += "comment perm hair strands: element strand gives the point count of each strand, in vertex order\n";
  if (!options.comment.empty()) {
    std::string c = options.comment;
    std::replace(c.begin(), c.end(), '\n', ' ');
    std::replace(c.begin(), c.end(), '\r', ' ');
    h += "comment " + c + "\n";
  }
  h += "element vertex " + std::to_string(s.num_points()) + "\nproperty float x\nproperty float y\nproperty float z\n";
  h += "element strand " + std::to_string(s.num_strands()) + "\nproperty int vertex_count\nend_header\n";
  std::vector<uint8_t> out(h.begin(), h.end());
  if (!options.ascii) {
    reserve_huge(out, out.size() + 4 * s.points.size() + 4 * s.num_strands());
    append_floats_le(out, s.points.data(), s.points.size());
    for (size_t i = 0; i < s.num_strands(); ++i) append_le(out, int32_t(s.strand_size(i)));
    return out;
  }
  std::string t;
  t.reserve(s.num_strands() * 5);
  for (size_t i = 0; i < s.num_strands(); ++i) {
    append_int(t, (long long)s.strand_size(i));
    t += '\n';
  }
  append_point_lines(out, s.points.data(), s.num_points(), "", t.size());
  out.insert(out.end(), t.begin(), t.end());
  return out;
}

}  // namespace perm::io_detail
