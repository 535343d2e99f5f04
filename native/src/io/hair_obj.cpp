// Polyline `.obj`: `v x y z` vertices and `l i j ...` lines (pairs as PERM_REFERENCE §3.2 writes them, or
// long chains). Segments are chained head to tail into strands.
#include <algorithm>
#include <limits>

#include "io/io_detail.h"

namespace perm::io_detail {

Strands chain_segments(const float* xyz, size_t nv, const std::vector<std::pair<int32_t, int32_t>>& edges,
                       const std::vector<int32_t>& singles, const std::string& name, int base) {
  std::vector<int32_t> next(nv, -1), prev(nv, -1);
  for (const auto& [a, b] : edges) {
    if (next[size_t(a)] >= 0 && next[size_t(a)] != b)
      fail(name, "vertex " + std::to_string(a + base) + " has two outgoing segments (to " +
                     std::to_string(next[size_t(a)] + base) + " and " + std::to_string(b + base) +
                     "); strands cannot branch");
    if (prev[size_t(b)] >= 0 && prev[size_t(b)] != a)
      fail(name, "vertex " + std::to_string(b + base) + " has two incoming segments (from " +
                     std::to_string(prev[size_t(b)] + base) + " and " + std::to_string(a + base) +
                     "); strands cannot merge");
    next[size_t(a)] = b;
    prev[size_t(b)] = a;
  }
  for (int32_t v : singles)
    if (next[size_t(v)] >= 0 || prev[size_t(v)] >= 0)
      fail(name, "vertex " + std::to_string(v + base) + " is a single-point line but also part of a segment");

  // Strand roots in vertex order: vertices with an outgoing segment and no incoming one, or single lines.
  std::vector<char> is_single(nv, 0);
  for (int32_t v : singles) is_single[size_t(v)] = 1;
  Strands s;
  reserve_huge(s.points, 3 * (edges.size() + singles.size() + 1));
  std::vector<char> visited(nv, 0);
  for (size_t v = 0; v < nv; ++v) {
    if (is_single[v]) {
      is_single[v] = 0;  // a repeated single line gives one strand
      s.add_strand(xyz + 3 * v, 1);
      continue;
    }
    if (prev[v] >= 0 || next[v] < 0) continue;
    for (int32_t u = int32_t(v); u >= 0; u = next[size_t(u)]) {
      s.points.insert(s.points.end(), xyz + 3 * size_t(u), xyz + 3 * size_t(u) + 3);
      visited[size_t(u)] = 1;
    }
    s.offsets.push_back(int32_t(s.points.size() / 3));
  }
  // A vertex on a segment that no root reached lies on a closed loop.
  for (size_t v = 0; v < nv; ++v)
    if (next[v] >= 0 && !visited[v])
      fail(name, "segments through vertex " + std::to_string(v + base) +
                     " form a closed loop; strands must be open polylines");
  return s;
}

Strands parse_obj_polylines(const uint8_t* data, size_t size, const std::string& name) {
  std::string_view text(reinterpret_cast<const char*>(data), size);
  LineReader lines(text);
  std::string_view line;
  std::vector<float> xyz;
  // At most one vertex per line and per 8 bytes ("v 0 0 0\n"): reserving that bound (virtual memory until
  // touched) avoids regrowth copies.
  const size_t max_lines = size_t(std::count(text.begin(), text.end(), '\n')) + 1;
  reserve_huge(xyz, 3 * std::min(max_lines, size / 8 + 1));
  // Directed segments a -> b (0-based), in file order; single-index lines give 1-point strands.
  std::vector<std::pair<int32_t, int32_t>> edges;
  std::vector<int32_t> singles;
  while (lines.next(line)) {
    size_t pos = 0;
    const std::string_view key = next_token(line, pos);
    if (key.empty() || key.front() == '#') continue;
    auto where = [&] { return "line " + std::to_string(lines.line_no()); };
    if (key == "v") {
      for (int k = 0; k < 3; ++k) {
        const std::string_view tok = next_token(line, pos);
        float f;
        if (!parse_float(tok, f) || !std::isfinite(f))
          fail(name, where() + ": vertex " + std::to_string(xyz.size() / 3 + 1) + " coordinate " + "xyz"[k] +
                         ": expected a finite number, got " + (tok.empty() ? "nothing" : quote(tok)));
        xyz.push_back(f);
      }
      if (xyz.size() / 3 > size_t(std::numeric_limits<int32_t>::max()))
        fail(name, where() + ": more than 2^31-1 vertices");
      // Extra values (w, or r g b colours) are ignored.
    } else if (key == "l") {
      const int64_t nv = int64_t(xyz.size() / 3);
      int32_t prev = -1;
      size_t count = 0;
      for (std::string_view tok = next_token(line, pos); !tok.empty(); tok = next_token(line, pos)) {
        // `l v/vt` is legal OBJ: the texture index after the slash is ignored.
        const std::string_view vtok = tok.substr(0, tok.find('/'));
        long long idx = 0;
        if (!parse_int(vtok, idx) || idx == 0)
          fail(name, where() + ": line index " + quote(tok) + " is not a non-zero integer");
        const long long resolved = idx > 0 ? idx - 1 : nv + idx;  // negative: relative to the vertices so far
        if (resolved < 0 || resolved >= nv)
          fail(name, where() + ": line index " + std::to_string(idx) + " is out of range (" + std::to_string(nv) +
                         " vertices defined so far)");
        const int32_t cur = int32_t(resolved);
        if (prev >= 0) {
          if (cur == prev) fail(name, where() + ": segment from vertex " + std::to_string(cur + 1) + " to itself");
          edges.emplace_back(prev, cur);
        }
        prev = cur;
        ++count;
      }
      if (count == 0) fail(name, where() + ": 'l' line without indices");
      if (count == 1) singles.push_back(prev);
    } else if (key == "f") {
      fail(name, where() + ": face ('f') found; a hair .obj holds only polylines (v and l)");
    }
    // vn, vt, o, g, s, usemtl, mtllib, ...: ignored.
  }

  return chain_segments(xyz.data(), xyz.size() / 3, edges, singles, name, 1);
}

std::vector<uint8_t> encode_obj_polylines(const Strands& s, const WriteOptions& options) {
  require_finite_points(s, ".obj writer");
  for (size_t i = 0; i < s.num_strands(); ++i)
    if (s.strand_size(i) == 0)
      throw std::invalid_argument(".obj writer: strand " + std::to_string(i) +
                                  " has 0 points; an OBJ polyline cannot hold it (sanitize first)");
  std::string head = "# perm hair strands: one 'l' polyline per strand, root first\n";
  if (!options.comment.empty()) {
    std::string c = options.comment;
    std::replace(c.begin(), c.end(), '\n', ' ');
    std::replace(c.begin(), c.end(), '\r', ' ');
    head += "# " + c + "\n";
  }
  std::vector<uint8_t> out(head.begin(), head.end());
  std::string t;
  t.reserve(s.num_points() * 9 + s.num_strands() * 4);
  for (size_t i = 0; i < s.num_strands(); ++i) {
    const long long b = s.offsets[i] + 1, e = s.offsets[i + 1] + 1;  // 1-based, [b, e)
    if (e - b == 1 || !options.obj_pairs) {
      t += 'l';
      for (long long k = b; k < e; ++k) {
        t += ' ';
        append_int(t, k);
      }
      t += '\n';
    } else {
      for (long long k = b; k + 1 < e; ++k) {
        t += "l ";
        append_int(t, k);
        t += ' ';
        append_int(t, k + 1);
        t += '\n';
      }
    }
  }
  append_point_lines(out, s.points.data(), s.num_points(), "v ", t.size());
  out.insert(out.end(), t.begin(), t.end());
  return out;
}

}  // namespace perm::io_detail
