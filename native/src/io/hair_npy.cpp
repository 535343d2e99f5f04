// NumPy `.npy` arrays of strands, shape (#C, P, 3) float32/float64 C-order, and `.npz` archives of them (a ZIP of
// .npy members, stored or deflated). See the NPY format description in numpy.lib.format.
#include <algorithm>
#include <limits>

#include <zlib.h>

#include "io/io_detail.h"

namespace perm::io_detail {
namespace {

const char kNpyMagic[] = "\x93NUMPY";

// The parts of an NPY header dictionary we use.
struct NpyHeader {
  char byte_order = '<';  // '<', '>', '=' (native) or '|'
  size_t item_size = 0;   // 4 or 8 (float32 / float64)
  bool fortran_order = false;
  std::vector<uint64_t> shape;
  size_t data_offset = 0;  // where the array bytes start
};

// A tiny reader for the Python literal numpy writes, e.g.
//   {'descr': '<f4', 'fortran_order': False, 'shape': (2, 100, 3), }
class DictReader {
 public:
  DictReader(std::string_view t, const std::string& name) : t_(t), name_(name) {}
  void space() {
    while (p_ < t_.size() && (t_[p_] == ' ' || t_[p_] == '\t' || t_[p_] == '\n' || t_[p_] == '\r')) ++p_;
  }
  bool eat(char c) {
    space();
    if (p_ < t_.size() && t_[p_] == c) {
      ++p_;
      return true;
    }
    return false;
  }
  void expect(char c, const char* what) {
    if (!eat(c)) fail(name_, std::string("NPY header: expected '") + c + "' " + what + " in " + quote(t_));
  }
  std::string string() {
    space();
    if (p_ >= t_.size() || (t_[p_] != '\'' && t_[p_] != '"')) fail(name_, "NPY header: expected a quoted string");
    const char q = t_[p_++];
    const size_t b = p_;
    while (p_ < t_.size() && t_[p_] != q) ++p_;
    if (p_ >= t_.size()) fail(name_, "NPY header: unterminated string");
    return std::string(t_.substr(b, p_++ - b));
  }
  std::string_view word() {
    space();
    const size_t b = p_;
    while (p_ < t_.size() && (std::isalnum(static_cast<unsigned char>(t_[p_])) || t_[p_] == '_')) ++p_;
    return t_.substr(b, p_ - b);
  }
  bool at(char c) {
    space();
    return p_ < t_.size() && t_[p_] == c;
  }

 private:
  std::string_view t_;
  size_t p_ = 0;
  const std::string& name_;
};

NpyHeader parse_npy_header(const uint8_t* data, size_t size, const std::string& name) {
  if (size < 10 || std::memcmp(data, kNpyMagic, 6) != 0)
    fail(name, "bad magic (expected \\x93NUMPY); not a .npy file");
  const int major = data[6];
  size_t header_len = 0, pre = 0;
  if (major == 1) {
    header_len = load<uint16_t>(data + 8);
    pre = 10;
  } else if (major == 2 || major == 3) {
    if (size < 12) fail(name, "NPY header length needs 4 bytes but the file ends");
    header_len = load<uint32_t>(data + 8);
    pre = 12;
  } else {
    fail(name, "NPY version " + std::to_string(major) + "." + std::to_string(data[7]) + " is not read (1 to 3 are)");
  }
  if (header_len > size - pre)
    fail(name, "NPY header claims " + std::to_string(header_len) + " bytes but only " + std::to_string(size - pre) +
                   " remain");
  NpyHeader h;
  h.data_offset = pre + header_len;
  DictReader d(std::string_view(reinterpret_cast<const char*>(data + pre), header_len), name);
  d.expect('{', "at the start of the header dictionary");
  bool have_descr = false, have_shape = false;
  while (!d.eat('}')) {
    const std::string key = d.string();
    d.expect(':', "after a key");
    if (key == "descr") {
      if (d.at('[')) fail(name, "structured dtype (a list in 'descr'); expected float32 or float64 (N, P, 3)");
      const std::string descr = d.string();
      if (descr.size() != 3 || std::string("<>=|").find(descr[0]) == std::string::npos || descr[1] != 'f' ||
          (descr[2] != '4' && descr[2] != '8'))
        fail(name, "dtype " + quote(descr) + " is not read; expected float32 ('<f4') or float64 ('<f8')");
      h.byte_order = descr[0];
      h.item_size = size_t(descr[2] - '0');
      have_descr = true;
    } else if (key == "fortran_order") {
      const std::string_view w = d.word();
      if (w != "True" && w != "False") fail(name, "NPY header: fortran_order is " + quote(w));
      h.fortran_order = w == "True";
    } else if (key == "shape") {
      d.expect('(', "to open the shape");
      while (!d.eat(')')) {
        const std::string_view w = d.word();
        long long v = -1;
        if (!parse_int(w, v) || v < 0) fail(name, "NPY header: shape entry " + quote(w) + " is not a size");
        h.shape.push_back(uint64_t(v));
        if (!d.eat(',') && !d.at(')')) fail(name, "NPY header: expected ',' or ')' in the shape");
      }
      have_shape = true;
    } else {
      fail(name, "NPY header: unexpected key " + quote(key));
    }
    if (!d.eat(',') && !d.at('}')) fail(name, "NPY header: expected ',' or '}' after " + quote(key));
  }
  if (!have_descr || !have_shape) fail(name, "NPY header lacks 'descr' or 'shape'");
  if (h.fortran_order)
    fail(name, "a Fortran-order array is not read; save it with numpy.ascontiguousarray first");
  return h;
}

// Shape as strands: (#C, P, 3), or (#P, 3) cut into strands of points_per_strand.
void npy_strand_shape(const NpyHeader& h, const std::string& name, const ReadOptions& options, uint64_t& strands,
                      uint64_t& points) {
  std::string shape;
  for (size_t i = 0; i < h.shape.size(); ++i) shape += (i ? ", " : "") + std::to_string(h.shape[i]);
  if (h.shape.size() == 3 && h.shape[2] == 3) {
    strands = h.shape[0];
    points = h.shape[1];
  } else if (h.shape.size() == 2 && h.shape[1] == 3) {
    if (options.points_per_strand <= 0)
      fail(name, "array of shape (" + shape + ") holds points, not strands: give the points per strand "
                 "(--points-per-strand N) or save it as (N, P, 3)");
    if (h.shape[0] % uint64_t(options.points_per_strand) != 0)
      fail(name, std::to_string(h.shape[0]) + " points are not a whole number of strands of " +
                     std::to_string(options.points_per_strand) + " points (points_per_strand)");
    points = uint64_t(options.points_per_strand);
    strands = h.shape[0] / points;
  } else {
    fail(name, "array of shape (" + shape + "); expected (N, P, 3): N strands of P points");
  }
  // Strands of no points take no bytes: nothing would bound their count by the file's size.
  if (points == 0 && strands > 0)
    fail(name, "array of shape (" + shape + ") holds " + std::to_string(strands) + " strands of no points");
  if (points != 0 && strands > uint64_t(std::numeric_limits<int32_t>::max()) / points)
    fail(name, "array of shape (" + shape + "): more than 2^31-1 points");
  if (strands > uint64_t(std::numeric_limits<int32_t>::max()) - 1)
    fail(name, "array of shape (" + shape + "): more than 2^31-2 strands");
}

}  // namespace

Strands parse_npy(const uint8_t* data, size_t size, const std::string& name, const ReadOptions& options,
                  ReadInfo* info) {
  const NpyHeader h = parse_npy_header(data, size, name);
  uint64_t strands = 0, points = 0;
  npy_strand_shape(h, name, options, strands, points);
  if (info) {
    std::string shape;
    for (size_t i = 0; i < h.shape.size(); ++i) shape += (i ? ", " : "") + std::to_string(h.shape[i]);
    info->dialect += std::string(h.item_size == 4 ? "float32" : "float64 (converted to float32)") + " (" + shape +
                     ")" + (h.shape.size() == 2 ? ", " + std::to_string(points) + " points per strand" : "") +
                     (h.byte_order == '>' ? ", big-endian" : "");
  }
  const size_t values = size_t(strands * points * 3);  // < 2^33: no overflow on 64-bit size_t
  const size_t body = size - h.data_offset;
  if (values > body / h.item_size || values * h.item_size != body)
    fail(name, "array of " + std::to_string(strands) + " x " + std::to_string(points) + " x 3 values needs " +
                   std::to_string(values) + " x " + std::to_string(h.item_size) + " bytes but the file holds " +
                   std::to_string(body) + " after the header");
  Strands s;
  s.offsets.resize(size_t(strands) + 1);
  for (size_t i = 0; i <= size_t(strands); ++i) s.offsets[i] = int32_t(i * points);
  reserve_huge(s.points, values);
  s.points.resize(values);
  const uint8_t* src = data + h.data_offset;
  const bool little = h.byte_order == '<' || (h.byte_order != '>' && kHostLittleEndian);
  if (h.item_size == 4) {
    if (little) {
      load_floats_le(s.points.data(), src, values);
    } else {
      for (size_t k = 0; k < values; ++k) s.points[k] = load<float>(src + 4 * k, false);
    }
  } else {
    for (size_t k = 0; k < values; ++k) s.points[k] = float(load<double>(src + 8 * k, little));
  }
  return s;
}

std::vector<uint8_t> encode_npy(const Strands& s) {
  const size_t c = s.num_strands();
  const size_t p = c ? s.strand_size(0) : 0;
  if (c && p == 0)
    throw std::invalid_argument(".npy writer: strands of 0 points cannot be an (N, P, 3) array (sanitize first)");
  for (size_t i = 1; i < c; ++i)
    if (s.strand_size(i) != p)
      throw std::invalid_argument(".npy writer: strand " + std::to_string(i) + " has " +
                                  std::to_string(s.strand_size(i)) + " points but strand 0 has " + std::to_string(p) +
                                  "; an (N, P, 3) array needs the same P for every strand (resample first, e.g. "
                                  "perm convert --resample P)");
  std::string header = "{'descr': '<f4', 'fortran_order': False, 'shape': (" + std::to_string(c) + ", " +
                       std::to_string(p) + ", 3), }";
  // Pad with spaces so that the data starts on a 64-byte boundary; the header ends with '\n'.
  const size_t total = (10 + header.size() + 1 + 63) / 64 * 64;
  header.append(total - 10 - header.size() - 1, ' ');
  header += '\n';
  std::vector<uint8_t> out;
  reserve_huge(out, total + 4 * s.points.size());
  out.insert(out.end(), kNpyMagic, kNpyMagic + 6);
  out.push_back(1);
  out.push_back(0);
  append_le(out, uint16_t(header.size()));
  out.insert(out.end(), header.begin(), header.end());
  append_floats_le(out, s.points.data(), s.points.size());
  return out;
}

// ---- .npz: a ZIP archive --------------------------------------------------------------------------------------
namespace {

struct ZipMember {
  std::string name;
  uint16_t method = 0;  // 0 stored, 8 deflated
  uint16_t flags = 0;
  uint32_t crc = 0;
  uint64_t compressed = 0, uncompressed = 0, local_offset = 0;
};

// Central directory entries, via the end-of-central-directory record (and its ZIP64 form).
std::vector<ZipMember> zip_members(const uint8_t* data, size_t size, const std::string& name) {
  if (size < 22 || (load<uint32_t>(data) != 0x04034b50u && load<uint32_t>(data) != 0x06054b50u))
    fail(name, "bad magic (expected PK\\3\\4); not a .npz (zip) file");
  size_t eocd = std::string::npos;
  const size_t lowest = size > 22 + 65535 ? size - 22 - 65535 : 0;
  for (size_t i = size - 22 + 1; i-- > lowest;)
    if (load<uint32_t>(data + i) == 0x06054b50u) {
      eocd = i;
      break;
    }
  if (eocd == std::string::npos) fail(name, "zip: no end-of-central-directory record (truncated file?)");
  uint64_t entries = load<uint16_t>(data + eocd + 10);
  uint64_t cd_size = load<uint32_t>(data + eocd + 12), cd_offset = load<uint32_t>(data + eocd + 16);
  if ((entries == 0xFFFF || cd_size == 0xFFFFFFFFu || cd_offset == 0xFFFFFFFFu) && eocd >= 20 &&
      load<uint32_t>(data + eocd - 20) == 0x07064b50u) {
    const uint64_t z = load<uint64_t>(data + eocd - 20 + 8);
    if (size < 56 || z > size - 56 || load<uint32_t>(data + z) != 0x06064b50u) fail(name, "zip: bad ZIP64 end record");
    entries = load<uint64_t>(data + z + 32);
    cd_size = load<uint64_t>(data + z + 40);
    cd_offset = load<uint64_t>(data + z + 48);
  }
  if (cd_offset > size || cd_size > size - cd_offset)
    fail(name, "zip: central directory (" + std::to_string(cd_size) + " bytes at " + std::to_string(cd_offset) +
                   ") lies outside the " + std::to_string(size) + "-byte file");
  if (entries > cd_size / 46)
    fail(name, "zip: " + std::to_string(entries) + " entries cannot fit the central directory");
  std::vector<ZipMember> out;
  ByteReader r(data + cd_offset, size_t(cd_size), name);
  for (uint64_t e = 0; e < entries; ++e) {
    const uint8_t* h = r.take(46, "zip central directory entry");
    if (load<uint32_t>(h) != 0x02014b50u) fail(name, "zip: bad central directory entry " + std::to_string(e));
    ZipMember m;
    m.flags = load<uint16_t>(h + 8);
    m.method = load<uint16_t>(h + 10);
    m.crc = load<uint32_t>(h + 16);
    m.compressed = load<uint32_t>(h + 20);
    m.uncompressed = load<uint32_t>(h + 24);
    const size_t name_len = load<uint16_t>(h + 28), extra_len = load<uint16_t>(h + 30),
                 comment_len = load<uint16_t>(h + 32);
    m.local_offset = load<uint32_t>(h + 42);
    const uint8_t* nm = r.take(name_len, "zip member name");
    m.name.assign(reinterpret_cast<const char*>(nm), name_len);
    ByteReader x(r.take(extra_len, "zip extra field"), extra_len, name);
    while (x.remaining() >= 4) {
      const uint16_t id = x.read<uint16_t>("zip extra id"), len = x.read<uint16_t>("zip extra length");
      ByteReader f(x.take(len, "zip extra data"), len, name);
      if (id != 0x0001) continue;  // ZIP64 sizes, present for the fields set to 0xFFFFFFFF
      if (m.uncompressed == 0xFFFFFFFFu) m.uncompressed = f.read<uint64_t>("zip64 size");
      if (m.compressed == 0xFFFFFFFFu) m.compressed = f.read<uint64_t>("zip64 compressed size");
      if (m.local_offset == 0xFFFFFFFFu) m.local_offset = f.read<uint64_t>("zip64 offset");
    }
    r.take(comment_len, "zip member comment");
    out.push_back(std::move(m));
  }
  return out;
}

// CRC-32 of n bytes, in parallel chunks joined with crc32_combine (one thread reads ~1 GB/s).
uint32_t crc32_of(const uint8_t* p, size_t n) {
  constexpr size_t kChunk = size_t(8) << 20;
  const size_t chunks = (n + kChunk - 1) / kChunk;
  std::vector<uLong> part(chunks);
  #pragma omp parallel for schedule(static) if (chunks > 1)
  for (long long c = 0; c < (long long)chunks; ++c) {
    const size_t b = size_t(c) * kChunk;
    part[size_t(c)] = crc32(crc32(0L, Z_NULL, 0), p + b, uInt(std::min(kChunk, n - b)));
  }
  uLong crc = crc32(0L, Z_NULL, 0);
  for (size_t c = 0; c < chunks; ++c)
    crc = crc32_combine(crc, part[c], z_off_t(std::min(kChunk, n - c * kChunk)));
  return uint32_t(crc);
}

// A member's bytes: in the archive itself when stored, else inflated into `owned`.
struct MemberBytes {
  const uint8_t* data = nullptr;
  size_t size = 0;
  std::vector<uint8_t> owned;
};

// The first `limit` bytes (all when limit is 0) of a member, inflated and, when whole, CRC-checked.
MemberBytes zip_extract(const uint8_t* data, size_t size, const ZipMember& m, const std::string& name,
                        size_t limit = 0) {
  const std::string who = name + " member " + quote(m.name);
  if (m.flags & 1) fail(who, "is encrypted");
  if (size < 30 || m.local_offset > size - 30 || load<uint32_t>(data + m.local_offset) != 0x04034b50u)
    fail(who, "bad local header offset " + std::to_string(m.local_offset));
  const uint8_t* lh = data + m.local_offset;
  const uint64_t start = m.local_offset + 30 + load<uint16_t>(lh + 26) + load<uint16_t>(lh + 28);
  if (start > size || m.compressed > size - start)
    fail(who, "claims " + std::to_string(m.compressed) + " bytes but the file ends first");
  const uint8_t* src = data + start;
  const bool whole = limit == 0 || limit >= m.uncompressed;
  const size_t want = whole ? size_t(m.uncompressed) : limit;
  MemberBytes r;
  std::vector<uint8_t>& out = r.owned;
  if (m.method == 0) {
    if (m.compressed != m.uncompressed) fail(who, "is stored but its two sizes differ");
    r.data = src;
    r.size = want;
  } else if (m.method == 8) {
    // Deflate expands at most ~1032:1: a larger claim is a lie, caught before we allocate.
    if (m.uncompressed > 1032 * m.compressed + 1024)
      fail(who, "claims " + std::to_string(m.uncompressed) + " bytes inflated from " + std::to_string(m.compressed) +
                    " (more than deflate can expand)");
    reserve_huge(out, want);
    out.resize(want);
    z_stream z{};
    if (inflateInit2(&z, -MAX_WBITS) != Z_OK) fail(who, "zlib inflateInit failed");
    uint64_t in_left = m.compressed;
    const uint8_t* in = src;
    size_t produced = 0;
    int rc = Z_OK;
    while (produced < want && rc == Z_OK) {
      const uInt chunk_in = uInt(std::min<uint64_t>(in_left, 1u << 30));
      const uInt chunk_out = uInt(std::min<size_t>(want - produced, 1u << 30));
      z.next_in = const_cast<Bytef*>(in);
      z.avail_in = chunk_in;
      z.next_out = out.data() + produced;
      z.avail_out = chunk_out;
      rc = inflate(&z, Z_NO_FLUSH);
      in += chunk_in - z.avail_in;
      in_left -= chunk_in - z.avail_in;
      produced += chunk_out - z.avail_out;
      if (rc == Z_BUF_ERROR && in_left > 0 && produced < want) rc = Z_OK;
    }
    const std::string msg = z.msg ? z.msg : "error";
    inflateEnd(&z);
    if (rc != Z_OK && rc != Z_STREAM_END) fail(who, "corrupt deflate data (zlib: " + msg + ")");
    if (produced != want || (whole && rc != Z_STREAM_END))
      fail(who, "inflates to " + std::to_string(produced) + " bytes, not the " + std::to_string(want) + " it claims");
    r.data = out.data();
    r.size = out.size();
  } else {
    fail(who, "uses compression method " + std::to_string(m.method) + "; only stored (0) and deflated (8) are read");
  }
  if (whole && crc32_of(r.data, r.size) != m.crc) fail(who, "CRC mismatch (corrupt archive)");
  return r;
}

void put16(std::vector<uint8_t>& o, uint32_t v) { append_le(o, uint16_t(v)); }
void put32(std::vector<uint8_t>& o, uint32_t v) { append_le(o, v); }

}  // namespace

Strands parse_npz(const uint8_t* data, size_t size, const std::string& name, const ReadOptions& options,
                  ReadInfo* info) {
  const std::vector<ZipMember> members = zip_members(data, size, name);
  const ZipMember* pick = nullptr;
  for (const ZipMember& m : members)
    if (m.name == "strands.npy") pick = &m;
  if (!pick) {
    // Else the only member whose header says (N, P, 3) (or (M, 3) with points_per_strand).
    std::vector<const ZipMember*> fits;
    for (const ZipMember& m : members) {
      if (m.name.size() < 4 || m.name.compare(m.name.size() - 4, 4, ".npy") != 0) continue;
      const MemberBytes head = zip_extract(data, size, m, name, 4096);
      try {
        const NpyHeader h = parse_npy_header(head.data, head.size, name);
        uint64_t c = 0, p = 0;
        npy_strand_shape(h, name, options, c, p);
        fits.push_back(&m);
      } catch (const std::runtime_error&) {
      }
    }
    std::string all;
    for (const ZipMember& m : members) all += (all.empty() ? "" : ", ") + m.name;
    if (fits.size() != 1)
      fail(name, std::to_string(fits.size()) + " members hold an (N, P, 3) float array (members: " +
                     (all.empty() ? "none" : all) + "); name the strands member strands.npy");
    pick = fits[0];
  }
  const MemberBytes bytes = zip_extract(data, size, *pick, name);
  if (info) info->dialect = "member " + pick->name + (pick->method == 8 ? " (deflated), " : " (stored), ");
  return parse_npy(bytes.data, bytes.size, name + ":" + pick->name, options, info);
}

std::vector<uint8_t> encode_npz(const Strands& s) {
  const std::vector<uint8_t> npy = encode_npy(s);
  if (npy.size() >= 0xFFFFFFFFu) throw std::invalid_argument(".npz writer: more than 4 GiB; write .npy instead");
  const std::string member = "strands.npy";
  const uint32_t crc = crc32_of(npy.data(), npy.size());
  std::vector<uint8_t> o;
  reserve_huge(o, npy.size() + 200);
  // Local header (version 2.0, no flags, stored, 1980-01-01 00:00 so the bytes do not depend on the clock).
  auto common = [&] {
    put16(o, 20);
    put16(o, 0);
    put16(o, 0);
    put16(o, 0);
    put16(o, 0x21);
    put32(o, crc);
    put32(o, uint32_t(npy.size()));
    put32(o, uint32_t(npy.size()));
    put16(o, uint32_t(member.size()));
    put16(o, 0);
  };
  put32(o, 0x04034b50u);
  common();
  o.insert(o.end(), member.begin(), member.end());
  o.insert(o.end(), npy.begin(), npy.end());
  const size_t cd = o.size();
  put32(o, 0x02014b50u);
  put16(o, 20);  // made by
  common();
  put16(o, 0);  // comment
  put16(o, 0);  // disk
  put16(o, 0);  // internal attributes
  put32(o, 0);  // external attributes
  put32(o, 0);  // local header offset
  o.insert(o.end(), member.begin(), member.end());
  const size_t cd_size = o.size() - cd;
  if (cd >= 0xFFFFFFFFu) throw std::invalid_argument(".npz writer: more than 4 GiB; write .npy instead");
  put32(o, 0x06054b50u);
  put16(o, 0);
  put16(o, 0);
  put16(o, 1);
  put16(o, 1);
  put32(o, uint32_t(cd_size));
  put32(o, uint32_t(cd));
  put16(o, 0);
  return o;
}

}  // namespace perm::io_detail
