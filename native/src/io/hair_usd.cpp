// USD text layers (.usda): the BasisCurves prims' curveVertexCounts, points and widths, with the layer's
// metersPerUnit and upAxis undone (points in metres, +Z up). A small reader of the USD text grammar: prims nest,
// every value we do not need is skipped by its brackets. Crate (binary) files are refused by name.
#include <algorithm>
#include <limits>
#include <map>

#include "io/io_detail.h"

namespace perm::io_detail {
namespace {

bool is_ident_start(char c) { return std::isalpha(static_cast<unsigned char>(c)) || c == '_'; }
bool is_ident_char(char c) {
  return std::isalnum(static_cast<unsigned char>(c)) || c == '_' || c == ':' || c == '.' || c == '-';
}

// One BasisCurves prim as read.
struct Curves {
  std::string path;
  std::vector<int64_t> counts;
  std::vector<float> points;  // #P*3
  std::vector<float> widths;
  std::string widths_interpolation, type = "cubic", basis = "bezier", wrap = "nonperiodic";
  bool has_points = false, has_counts = false;
};

class UsdaParser {
 public:
  UsdaParser(const uint8_t* data, size_t size, const std::string& name)
      : begin_(reinterpret_cast<const char*>(data)), p_(begin_), end_(begin_ + size), name_(name) {}

  double meters_per_unit = 0.01;  // USD's fallbacks
  bool mpu_authored = false;
  std::string up_axis = "Y";
  bool up_authored = false;
  bool saw_xform_ops = false;
  std::vector<Curves> curves;

  void parse() {
    const std::string_view text(begin_, size_t(end_ - begin_));
    if (text.substr(0, 8) == "PXR-USDC")
      fail(name_, "binary USD (crate) file: only text USD is read; save it as .usda (usdcat in.usd -o out.usda)");
    if (text.substr(0, 5) != "#usda") fail(name_, "bad magic (expected \"#usda 1.0\" on the first line); not a USD text file");
    while (p_ < end_ && *p_ != '\n') ++p_;
    ws();
    if (eat('(')) layer_metadata();
    for (ws(); p_ < end_; ws()) statement("");
  }

 private:
  const char* begin_;
  const char* p_;
  const char* end_;
  const std::string& name_;

  [[noreturn]] void error(const std::string& what) const {
    const size_t line = size_t(std::count(begin_, p_, '\n')) + 1;
    fail(name_, "line " + std::to_string(line) + ": " + what);
  }

  // Whitespace and # comments.
  void ws() {
    while (p_ < end_) {
      const char c = *p_;
      if (c == ' ' || c == '\t' || c == '\n' || c == '\r' || c == '\f' || c == '\v') {
        ++p_;
      } else if (c == '#') {
        while (p_ < end_ && *p_ != '\n') ++p_;
      } else {
        break;
      }
    }
  }
  bool at(char c) {
    ws();
    return p_ < end_ && *p_ == c;
  }
  bool eat(char c) {
    if (!at(c)) return false;
    ++p_;
    return true;
  }
  void expect(char c, const char* what) {
    if (!eat(c)) error(std::string("expected '") + c + "' " + what + ", found " + found());
  }
  std::string found() {
    ws();
    if (p_ >= end_) return "the end of the file";
    return quote(std::string_view(p_, size_t(std::min<ptrdiff_t>(end_ - p_, 20))));
  }

  std::string_view ident() {
    ws();
    if (p_ >= end_ || !is_ident_start(*p_)) error("expected a name, found " + found());
    const char* b = p_;
    while (p_ < end_ && is_ident_char(*p_)) ++p_;
    return std::string_view(b, size_t(p_ - b));
  }
  bool at_string() { return at('"') || at('\''); }
  std::string string() {
    ws();
    if (p_ >= end_ || (*p_ != '"' && *p_ != '\'')) error("expected a string, found " + found());
    const char q = *p_;
    const bool triple = end_ - p_ >= 3 && p_[1] == q && p_[2] == q;
    p_ += triple ? 3 : 1;
    std::string out;
    while (true) {
      if (p_ >= end_) error("unterminated string");
      if (*p_ == '\\' && p_ + 1 < end_) {
        out += p_[1];
        p_ += 2;
        continue;
      }
      if (*p_ == q && (!triple || (end_ - p_ >= 3 && p_[1] == q && p_[2] == q))) {
        p_ += triple ? 3 : 1;
        return out;
      }
      if (!triple && *p_ == '\n') error("newline in a string");
      out += *p_++;
    }
  }
  template <typename T>
  T number(const char* what) {
    ws();
    const char* b = p_;
    while (p_ < end_ && (std::isalnum(static_cast<unsigned char>(*p_)) || *p_ == '-' || *p_ == '+' || *p_ == '.'))
      ++p_;
    std::string_view tok(b, size_t(p_ - b));
    if constexpr (std::is_integral_v<T>) {
      long long v;
      if (!parse_int(tok, v)) error(std::string(what) + ": expected an integer, got " + quote(tok));
      return T(v);
    } else {
      T v;
      bool ok;
      if constexpr (std::is_same_v<T, float>) ok = parse_float(tok, v);
      else ok = parse_double(tok, v);
      if (!ok || !std::isfinite(v)) error(std::string(what) + ": expected a finite number, got " + quote(tok));
      return v;
    }
  }

  // Any value: a bracketed group, a string, a <path>, an @asset@ or one token.
  void skip_value() {
    ws();
    if (p_ >= end_) error("expected a value, found the end of the file");
    const char c = *p_;
    if (c == '"' || c == '\'') {
      string();
    } else if (c == '<') {
      while (p_ < end_ && *p_ != '>') ++p_;
      if (p_ >= end_) error("unterminated <path>");
      ++p_;
    } else if (c == '@') {
      const bool triple = end_ - p_ >= 3 && p_[1] == '@' && p_[2] == '@';
      p_ += triple ? 3 : 1;
      while (p_ < end_ && !(*p_ == '@' && (!triple || (end_ - p_ >= 3 && p_[1] == '@' && p_[2] == '@')))) ++p_;
      if (p_ >= end_) error("unterminated @asset path@");
      p_ += triple ? 3 : 1;
    } else if (c == '[' || c == '(' || c == '{') {
      const char close = c == '[' ? ']' : c == '(' ? ')' : '}';
      ++p_;
      while (!at(close)) {
        if (p_ >= end_) error(std::string("unclosed '") + c + "'");
        if (*p_ == ',' || *p_ == ':' || *p_ == '=') {
          ++p_;
          continue;
        }
        skip_value();
      }
      ++p_;
    } else {
      const char* b = p_;
      while (p_ < end_ && (is_ident_char(*p_) || *p_ == '+' || *p_ == '[' || *p_ == ']')) ++p_;
      if (p_ == b) error("unexpected " + found());
    }
  }

  // ( key = value ... ) after the #usda line: metersPerUnit and upAxis.
  void layer_metadata() {
    while (!eat(')')) {
      if (p_ >= end_) error("unclosed layer metadata '('");
      if (at_string()) {  // the layer's doc string
        string();
        continue;
      }
      std::string_view key = ident();
      if (is_list_op(key)) key = ident();
      expect('=', "after a layer metadata key");
      if (key == "metersPerUnit") {
        meters_per_unit = number<double>("metersPerUnit");
        if (!(meters_per_unit > 0)) error("metersPerUnit must be positive");
        mpu_authored = true;
      } else if (key == "upAxis") {
        up_axis = string();
        if (up_axis != "Y" && up_axis != "Z") error("upAxis " + quote(up_axis) + " (USD allows \"Y\" or \"Z\")");
        up_authored = true;
      } else {
        skip_value();
      }
    }
  }

  static bool is_list_op(std::string_view w) {
    return w == "prepend" || w == "append" || w == "add" || w == "delete" || w == "reorder";
  }

  // Prim metadata or attribute metadata: ( key = value ... ); returns interpolation if given.
  std::string metadata() {
    std::string interpolation;
    while (!eat(')')) {
      if (p_ >= end_) error("unclosed metadata '('");
      if (at_string()) {
        string();
        continue;
      }
      std::string_view key = ident();
      if (is_list_op(key)) key = ident();
      expect('=', "after a metadata key");
      if (key == "interpolation") interpolation = string();
      else skip_value();
    }
    return interpolation;
  }

  // def / over / class, an attribute, a relationship, a variantSet... at the top level or in a prim body.
  void statement(const std::string& parent) {
    std::string_view w = ident();
    if (w == "def" || w == "over" || w == "class") return prim(parent);
    if (w == "variantSet") {  // variantSet "name" = { "variant" { ... } ... }: not read
      string();
      expect('=', "after variantSet");
      skip_value();
      return;
    }
    if (parent.empty()) error("unexpected " + quote(w) + " outside a prim");
    if (is_list_op(w)) w = ident();
    if (w == "reorder" || w == "nameChildren" || w == "properties") {
      expect('=', "after reorder");
      skip_value();
      return;
    }
    while (w == "custom" || w == "uniform" || w == "varying" || w == "config") w = ident();
    std::string_view type, attr;
    if (w == "rel") {
      attr = ident();
    } else {
      type = w;
      if (at('[')) {
        ++p_;
        expect(']', "after '[' in an array type");
      }
      attr = ident();
    }
    if (attr.compare(0, 8, "xformOp:") == 0) saw_xform_ops = true;
    std::string value_of;  // which Curves field the value goes to
    Curves* c = current_ == nullptr ? nullptr : current_;
    std::string_view base = attr;
    bool samples = false;
    if (base.size() > 12 && base.substr(base.size() - 12) == ".timeSamples") {
      base = base.substr(0, base.size() - 12);
      samples = true;
    }
    if (c && (base == "points" || base == "curveVertexCounts" || base == "widths" || base == "primvars:widths" ||
              base == "type" || base == "basis" || base == "wrap"))
      value_of = std::string(base == "primvars:widths" ? "widths" : base);
    if (eat('=')) {
      if (value_of.empty()) {
        skip_value();
      } else if (samples) {
        time_samples(*c, value_of, type);
      } else {
        field_value(*c, value_of, type);
      }
    }
    if (eat('(')) {
      const std::string interp = metadata();
      if (c && value_of == "widths" && !interp.empty()) c->widths_interpolation = interp;
    }
  }

  // { time: value, ... }: the value at the earliest time.
  void time_samples(Curves& c, const std::string& field, std::string_view type) {
    expect('{', "to open timeSamples");
    double best = std::numeric_limits<double>::infinity();
    while (!eat('}')) {
      if (p_ >= end_) error("unclosed timeSamples");
      const double t = number<double>("time sample");
      expect(':', "after a time sample's time");
      ws();
      if (end_ - p_ >= 4 && std::string_view(p_, 4) == "None") {
        p_ += 4;
      } else if (t < best) {
        best = t;
        field_value(c, field, type);
      } else {
        skip_value();
      }
      eat(',');
    }
  }

  void field_value(Curves& c, const std::string& field, std::string_view type) {
    ws();
    if (end_ - p_ >= 4 && std::string_view(p_, 4) == "None") {
      p_ += 4;
      return;
    }
    if (field == "type" || field == "basis" || field == "wrap") {
      (field == "type" ? c.type : field == "basis" ? c.basis : c.wrap) = string();
    } else if (field == "curveVertexCounts") {
      c.counts.clear();
      expect('[', "to open curveVertexCounts");
      while (!eat(']')) {
        c.counts.push_back(number<int64_t>("curveVertexCounts"));
        if (!eat(',') && !at(']')) error("expected ',' or ']' in curveVertexCounts, found " + found());
      }
      c.has_counts = true;
    } else if (field == "points") {
      c.points.clear();
      const bool dbl = type.find('d') != std::string_view::npos;  // point3d / double3
      // Bound the reservation by the text left: a point takes at least "(0,0,0)".
      reserve_huge(c.points, std::min<size_t>(size_t(end_ - p_) / 7 * 3, 3u << 20));
      expect('[', "to open points");
      while (!eat(']')) {
        expect('(', "to open a point");
        for (int k = 0; k < 3; ++k) {
          c.points.push_back(dbl ? float(number<double>("points")) : number<float>("points"));
          if (k < 2) expect(',', "between a point's coordinates");
        }
        expect(')', "to close a point");
        if (!eat(',') && !at(']')) error("expected ',' or ']' in points, found " + found());
      }
      c.has_points = true;
    } else if (field == "widths") {
      c.widths.clear();
      if (!eat('[')) {  // a single width (not an array): constant
        c.widths.push_back(number<float>("widths"));
        return;
      }
      while (!eat(']')) {
        c.widths.push_back(number<float>("widths"));
        if (!eat(',') && !at(']')) error("expected ',' or ']' in widths, found " + found());
      }
    }
  }

  void prim(const std::string& parent) {
    std::string type;
    if (!at_string()) type = std::string(ident());
    const std::string path = parent + "/" + string();
    if (eat('(')) metadata();
    expect('{', "to open the prim's body");
    Curves* outer = current_;
    size_t index = 0;
    if (type == "BasisCurves") {
      curves.emplace_back();
      curves.back().path = path;
      index = curves.size() - 1;
    }
    while (!eat('}')) {
      if (p_ >= end_) error("prim " + quote(path) + " is not closed");
      current_ = type == "BasisCurves" ? &curves[index] : nullptr;
      statement(path);
    }
    current_ = outer;
  }

  Curves* current_ = nullptr;
};

}  // namespace

Strands parse_usda(const uint8_t* data, size_t size, const std::string& name, HairAttributes* attributes,
                   ReadInfo* info) {
  UsdaParser u(data, size, name);
  u.parse();
  Strands s;
  std::vector<float> widths;
  bool all_widths = !u.curves.empty();
  std::string notes;
  for (const Curves& c : u.curves) {
    const std::string where = "BasisCurves " + quote(c.path);
    if (!c.has_points || !c.has_counts) {
      notes += "; " + where + " without points or curveVertexCounts skipped";
      continue;
    }
    const size_t np = c.points.size() / 3;
    uint64_t total = 0;
    for (size_t i = 0; i < c.counts.size(); ++i) {
      if (c.counts[i] < 2 || c.counts[i] > int64_t(np))
        fail(name, where + " curve " + std::to_string(i) + " has " + std::to_string(c.counts[i]) +
                       " vertices (USD curves need 2 or more, and there are " + std::to_string(np) + " points)");
      total += uint64_t(c.counts[i]);
    }
    if (total != np)
      fail(name, where + ": curveVertexCounts sum to " + std::to_string(total) + " but there are " +
                     std::to_string(np) + " points");
    if (s.num_points() + np > size_t(std::numeric_limits<int32_t>::max()))
      fail(name, "more than 2^31-1 points in total");
    // Cubic Bezier curves hold 3 points per segment (anchor, two handles): keep the anchors.
    const bool bezier = c.type == "cubic" && c.basis == "bezier";
    const bool per_point_widths = c.widths.size() == np;
    all_widths = all_widths && per_point_widths;
    const float* p = c.points.data();
    for (size_t i = 0; i < c.counts.size(); ++i) {
      const size_t n = size_t(c.counts[i]);
      const size_t step = bezier ? 3 : 1;
      if (bezier && (n - 1) % 3 != 0)
        fail(name, where + " curve " + std::to_string(i) + ": a cubic bezier curve of " + std::to_string(n) +
                       " points is not 3k+1 points");
      const size_t first = size_t(p - c.points.data()) / 3;
      for (size_t k = 0; k < n; k += step) {
        s.points.insert(s.points.end(), p + 3 * k, p + 3 * k + 3);
        if (per_point_widths) widths.push_back(c.widths[first + k]);
      }
      s.offsets.push_back(int32_t(s.num_points()));
      p += 3 * n;
    }
    notes += "; " + where + ": " + std::to_string(c.counts.size()) + " " + c.type + " curves" +
             (c.type == "cubic" ? " " + c.basis + (bezier ? " (anchors kept)" : " (control points as points)") : "") +
             (c.wrap == "periodic" ? ", periodic read as open" : "") +
             (per_point_widths ? ", widths per point" : c.widths.empty() ? "" : ", widths not per point (dropped)");
  }
  const double mpu = u.meters_per_unit;
  if (mpu != 1.0)
    for (size_t i = 0; i < s.points.size(); ++i) {
      s.points[i] = float(double(s.points[i]) * mpu);
      if (!std::isfinite(s.points[i]))
        fail(name, "point " + std::to_string(i / 3) + " times metersPerUnit " + std::to_string(mpu) +
                       " is outside the float32 range");
    }
  if (u.up_axis == "Y")  // Y up -> Z up: (x, y, z) -> (x, -z, y)
    for (size_t i = 0; i < s.num_points(); ++i) {
      const float y = s.points[3 * i + 1], z = s.points[3 * i + 2];
      s.points[3 * i + 1] = -z;
      s.points[3 * i + 2] = y;
    }
  if (attributes && all_widths) {
    if (mpu != 1.0)
      for (float& w : widths) {
        w = float(double(w) * mpu);
        if (!std::isfinite(w)) fail(name, "a width times metersPerUnit is outside the float32 range");
      }
    attributes->thickness = std::move(widths);
  }
  if (info) {
    info->dialect = std::to_string(u.curves.size()) + " BasisCurves prim" + (u.curves.size() == 1 ? "" : "s") + notes +
                    (u.saw_xform_ops ? "; prim transforms (xformOp) not applied" : "");
    info->meters_per_unit = mpu;
    info->meters_per_unit_authored = u.mpu_authored;
    info->up_axis = u.up_axis;
    info->up_axis_authored = u.up_authored;
  }
  return s;
}

namespace {

// "(x, y, z)" per point, joined by ", " (format_points).
void append_tuples(std::string& out, const float* xyz, size_t count) {
  const std::vector<std::string> text = format_points(xyz, count, {"(", ", (", ", ", ")"});
  size_t total = out.size();
  for (const std::string& t : text) total += t.size();
  out.reserve(total + 64);
  for (const std::string& t : text) out += t;
}

std::string usd_string(const std::string& s) {
  std::string o = "\"";
  for (char c : s) {
    if (c == '"' || c == '\\') o += '\\';
    o += (c == '\n' || c == '\r') ? ' ' : c;
  }
  return o + "\"";
}

}  // namespace

std::vector<uint8_t> encode_usda(const Strands& s, const WriteOptions& options) {
  require_finite_points(s, ".usda writer");
  for (size_t i = 0; i < s.num_strands(); ++i)
    if (s.strand_size(i) < 2)
      throw std::invalid_argument(".usda writer: strand " + std::to_string(i) + " has " +
                                  std::to_string(s.strand_size(i)) +
                                  " points; a USD linear curve needs 2 or more (sanitize first)");
  const std::vector<float>* widths = nullptr;
  if (options.attributes && !options.attributes->thickness.empty()) {
    widths = &options.attributes->thickness;
    if (widths->size() != s.num_points())
      throw std::invalid_argument(".usda writer: thickness has " + std::to_string(widths->size()) +
                                  " values for " + std::to_string(s.num_points()) + " points");
    for (float w : *widths)
      if (!std::isfinite(w)) throw std::invalid_argument(".usda writer: a thickness (width) is not finite");
  }
  std::string t = "#usda 1.0\n(\n    doc = " +
                  usd_string("perm hair strands: one linear BasisCurves prim, metres, +Z up" +
                             (options.comment.empty() ? std::string() : "; " + options.comment)) +
                  "\n    metersPerUnit = 1\n    upAxis = \"Z\"\n    defaultPrim = \"hair\"\n)\n\n"
                  "def BasisCurves \"hair\"\n{\n    uniform token type = \"linear\"\n"
                  "    uniform token wrap = \"nonperiodic\"\n    int[] curveVertexCounts = [";
  for (size_t i = 0; i < s.num_strands(); ++i) {
    if (i) t += ", ";
    append_int(t, (long long)s.strand_size(i));
  }
  t += "]\n    point3f[] points = [";
  append_tuples(t, s.points.data(), s.num_points());
  t += "]\n";
  if (widths) {
    t += "    float[] widths = [";
    for (size_t i = 0; i < widths->size(); ++i) {
      if (i) t += ", ";
      append_float(t, (*widths)[i]);
    }
    t += "] (\n        interpolation = \"vertex\"\n    )\n";
  }
  t += "}\n";
  std::vector<uint8_t> out;
  reserve_huge(out, t.size());
  out.assign(t.begin(), t.end());
  return out;
}

}  // namespace perm::io_detail
