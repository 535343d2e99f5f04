// `perm eval MODEL` (perm/train/eval.h): descriptors, precision/recall, artefacts and the measurements of the six
// sections (their report and JSON: eval_report.cpp).
#include "perm/train/eval.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <nlohmann/json.hpp>
#include <stdexcept>

#include "perm/groom.h"
#include "perm/hair.h"
#include "perm/model/perm.h"
#include "perm/model/perm_networks.h"
#include "perm/nn/ops.h"
#include "perm/scalp.h"
#include "perm/train/trainers.h"
#include "eval_detail.h"
#include "trainer_detail.h"

namespace perm::train {

using detail::fmt;

namespace {

using Clock = std::chrono::steady_clock;
double seconds_since(Clock::time_point t0) { return std::chrono::duration<double>(Clock::now() - t0).count(); }

double dist3(const float* a, const float* b) {
  const double x = double(a[0]) - b[0], y = double(a[1]) - b[1], z = double(a[2]) - b[2];
  return std::sqrt(x * x + y * y + z * z);
}

double polyline_length(const float* p, size_t m) {
  double len = 0;
  for (size_t q = 1; q < m; ++q) len += dist3(p + 3 * q, p + 3 * (q - 1));
  return len;
}

// The hair guides of an output (guide mask >= 0.5): the guide strands a haircut is made of.
Strands hair_guides(const model::PermOutput& o) {
  Strands out;
  const float* mask = o.mask.data();
  for (size_t i = 0; i < o.guide_strands.num_strands(); ++i)
    if (mask[i] >= 0.5f) out.add_strand(o.guide_strands.strand(i), o.guide_strands.strand_size(i));
  return out;
}

// The last output's kept strands decoded from their first 10 coefficients only (F's upsampled guides, no
// residual): where the full model's shape comes from before D adds its curls.
Strands without_residual(const model::PermModel& model, const RootSet& roots) {
  const model::PermOutput& o = model.last_output();
  const int R = model.config().texture_resolution();
  const int64_t RR = int64_t(R) * R;
  const size_t m = o.kept.size();
  std::vector<float> coeffs(m * kGuideCoeffs), croots(3 * m);
  for (size_t j = 0; j < m; ++j) {
    const int32_t t = model.root_texels()[size_t(o.kept[j])];
    for (int c = 0; c < kGuideCoeffs; ++c) coeffs[j * kGuideCoeffs + size_t(c)] = o.texture.data()[c * RR + t];
    for (int d = 0; d < 3; ++d) croots[3 * j + size_t(d)] = roots.positions[3 * size_t(o.kept[j]) + size_t(d)];
  }
  Strands s = Strands::uniform(m, kStrandSamples);
  model.codec().decode_into(coeffs.data(), kGuideCoeffs, m, kGuideCoeffs, croots.data(), s.points.data());
  return s;
}

}  // namespace

// ---- descriptors -------------------------------------------------------------------------------------------

std::array<double, StyleDescriptor::kSize> StyleDescriptor::values() const {
  return {length_mean, length_spread, volume_offset, volume_extent, curvature_mean, curl_ratio, part_asymmetry,
          part_spread};
}

const std::array<const char*, StyleDescriptor::kSize>& StyleDescriptor::names() {
  static const std::array<const char*, kSize> n = {"length_mean",    "length_spread", "volume_offset",
                                                   "volume_extent",  "curvature_mean", "curl_ratio",
                                                   "part_asymmetry", "part_spread"};
  return n;
}

const std::vector<int>& haircut_descriptor_indices() {
  static const std::vector<int> i = {0, 1, 2, 3};
  return i;
}
const std::vector<int>& curl_descriptor_indices() {
  static const std::vector<int> i = {4, 5};
  return i;
}

StyleDescriptor style_descriptor(const Strands& s, const float c[3]) {
  StyleDescriptor d;
  const size_t n = s.num_strands();
  if (n == 0) return d;
  // Serial double sums: the same bits whatever the thread count.
  double len_sum = 0, len_sq = 0, vol_sum = 0, curv_sum = 0, chord_ratio_sum = 0, chord_sum = 0, asym = 0, spread = 0;
  size_t vol_n = 0, curv_n = 0, chord_n = 0, crown_n = 0;
  float lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
  const double crown_sin = std::sin(M_PI / 4);  // root elevation >= 45° above the centre
  for (size_t i = 0; i < n; ++i) {
    const size_t m = s.strand_size(i);
    const float* p = s.strand(i);
    if (m == 0) continue;
    const double len = polyline_length(p, m);
    len_sum += len;
    len_sq += len * len;
    chord_sum += dist3(p + 3 * (m - 1), p);
    const double r0 = dist3(p, c);
    for (size_t q = 0; q < m; ++q) {
      vol_sum += dist3(p + 3 * q, c) - r0;
      for (int k = 0; k < 3; ++k) lo[k] = std::min(lo[k], p[3 * q + k]), hi[k] = std::max(hi[k], p[3 * q + k]);
    }
    vol_n += m;
    for (size_t q = 1; q + 1 < m; ++q) curv_sum += curvature(p + 3 * (q - 1), p + 3 * q, p + 3 * (q + 1));
    if (m >= 3) curv_n += m - 2;
    if (len > 0) {
      chord_ratio_sum += dist3(p + 3 * (m - 1), p) / len;
      ++chord_n;
    }
    const double vx = double(p[0]) - c[0], vy = double(p[1]) - c[1], vz = double(p[2]) - c[2];
    const double vr = std::sqrt(vx * vx + vy * vy + vz * vz);
    if (m >= 2 && vr > 0 && vz >= crown_sin * vr) {
      const size_t q = std::max<size_t>(1, m / 10);
      const double dx = double(p[3 * q]) - p[0], dn = dist3(p + 3 * q, p);
      if (dn > 0) {
        asym += dx / dn;
        spread += dx / dn * double((vx > 0) - (vx < 0));
        ++crown_n;
      }
    }
  }
  const double nn = double(n);
  d.length_mean = len_sum / nn;
  d.length_spread = std::sqrt(std::max(0.0, len_sq / nn - d.length_mean * d.length_mean));
  d.chord_mean = chord_sum / nn;
  d.volume_offset = vol_n ? vol_sum / double(vol_n) : 0.0;
  if (vol_n) {
    const double ex = double(hi[0]) - lo[0], ey = double(hi[1]) - lo[1], ez = double(hi[2]) - lo[2];
    d.volume_extent = std::sqrt(ex * ex + ey * ey + ez * ez);
  }
  d.curvature_mean = curv_n ? curv_sum / double(curv_n) : 0.0;
  d.curl_ratio = chord_n ? 1.0 - chord_ratio_sum / double(chord_n) : 0.0;
  if (crown_n) d.part_asymmetry = asym / double(crown_n), d.part_spread = spread / double(crown_n);
  return d;
}

Eigen::MatrixXd descriptor_matrix(const std::vector<StyleDescriptor>& d) {
  Eigen::MatrixXd m(Eigen::Index(d.size()), StyleDescriptor::kSize);
  for (size_t i = 0; i < d.size(); ++i) {
    const auto v = d[i].values();
    for (int j = 0; j < StyleDescriptor::kSize; ++j) m(Eigen::Index(i), j) = v[size_t(j)];
  }
  return m;
}

// ---- curl transfer -------------------------------------------------------------------------------------------

std::vector<std::pair<size_t, size_t>> curly_transfer_pairs(const std::vector<StyleDescriptor>& d, size_t pairs,
                                                            double min_length) {
  std::vector<size_t> by_curl(d.size());
  for (size_t i = 0; i < d.size(); ++i) by_curl[i] = i;
  // Most curly first; ties by index, so the choice is deterministic.
  std::stable_sort(by_curl.begin(), by_curl.end(), [&](size_t a, size_t b) { return d[a].curl_ratio > d[b].curl_ratio; });
  const size_t nd = std::min(pairs, d.size());
  std::vector<size_t> rest(by_curl.begin() + nd, by_curl.end()), longs;
  for (size_t i : rest)
    if (d[i].length_mean >= min_length) longs.push_back(i);
  if (longs.empty()) longs = rest;
  std::stable_sort(longs.begin(), longs.end(), [&](size_t a, size_t b) { return d[a].curl_ratio < d[b].curl_ratio; });
  std::vector<std::pair<size_t, size_t>> out;
  for (size_t k = 0; k < nd && k < longs.size(); ++k) out.push_back({by_curl[k], longs[k]});
  return out;
}

double moved_toward(const std::vector<double>& c_t, const std::vector<double>& c_d, const std::vector<double>& c_td) {
  if (c_t.size() != c_d.size() || c_t.size() != c_td.size())
    throw std::invalid_argument("moved_toward: the curl statistics have different sizes");
  double num = 0, den = 0;
  for (size_t j = 0; j < c_t.size(); ++j) {
    num += (c_td[j] - c_t[j]) * (c_d[j] - c_t[j]);
    den += (c_d[j] - c_t[j]) * (c_d[j] - c_t[j]);
  }
  return den > 0 ? num / den : 0.0;
}

// ---- precision / recall ------------------------------------------------------------------------------------

namespace {

void check_finite_rows(const Eigen::MatrixXd& x, const char* what) {
  if (!x.allFinite()) throw std::invalid_argument(std::string("precision_recall: ") + what + " has non-finite values");
}

// Distance from every row of x to its k-th nearest other row of x.
std::vector<double> knn_radii(const Eigen::MatrixXd& x, int k) {
  const Eigen::Index n = x.rows();
  std::vector<double> r(static_cast<size_t>(n));
  std::vector<double> d;
  for (Eigen::Index i = 0; i < n; ++i) {
    d.clear();
    for (Eigen::Index j = 0; j < n; ++j)
      if (j != i) d.push_back((x.row(i) - x.row(j)).norm());
    std::nth_element(d.begin(), d.begin() + (k - 1), d.end());
    r[size_t(i)] = d[size_t(k - 1)];
  }
  return r;
}

// Fraction of rows of q inside at least one ball (centre row of x, radius r).
double coverage(const Eigen::MatrixXd& q, const Eigen::MatrixXd& x, const std::vector<double>& r) {
  size_t inside = 0;
  for (Eigen::Index i = 0; i < q.rows(); ++i)
    for (Eigen::Index j = 0; j < x.rows(); ++j)
      if ((q.row(i) - x.row(j)).norm() <= r[size_t(j)]) {
        ++inside;
        break;
      }
  return q.rows() ? double(inside) / double(q.rows()) : 0.0;
}

double sd_of(const std::vector<PrecisionRecall>& sets, double PrecisionRecall::*field) {
  if (sets.size() < 2) return 0.0;
  double m = 0, v = 0;
  for (const PrecisionRecall& p : sets) m += p.*field / double(sets.size());
  for (const PrecisionRecall& p : sets) v += (p.*field - m) * (p.*field - m);
  return std::sqrt(v / double(sets.size() - 1));
}

}  // namespace

double SampleQuality::precision_sd() const { return sd_of(pr_sets, &PrecisionRecall::precision); }
double SampleQuality::recall_sd() const { return sd_of(pr_sets, &PrecisionRecall::recall); }

PrecisionRecall precision_recall(const Eigen::MatrixXd& real, const Eigen::MatrixXd& fake, int k) {
  if (k < 1) throw std::invalid_argument("precision_recall: k = " + std::to_string(k) + ", expected >= 1");
  if (real.cols() != fake.cols())
    throw std::invalid_argument("precision_recall: real has " + std::to_string(real.cols()) + " columns, fake " +
                                std::to_string(fake.cols()));
  if (real.rows() <= k || fake.rows() <= k)
    throw std::invalid_argument("precision_recall: k = " + std::to_string(k) + " needs more than k rows in each set (real " +
                                std::to_string(real.rows()) + ", fake " + std::to_string(fake.rows()) + ")");
  check_finite_rows(real, "real");
  check_finite_rows(fake, "fake");
  PrecisionRecall pr;
  pr.precision = coverage(fake, real, knn_radii(real, k));
  pr.recall = coverage(real, fake, knn_radii(fake, k));
  return pr;
}

Eigen::MatrixXd standardise(const Eigen::MatrixXd& x, const Eigen::MatrixXd& reference) {
  if (reference.rows() < 1) throw std::invalid_argument("standardise: empty reference");
  if (x.cols() != reference.cols())
    throw std::invalid_argument("standardise: " + std::to_string(x.cols()) + " columns, reference has " +
                                std::to_string(reference.cols()));
  const Eigen::RowVectorXd mean = reference.colwise().mean();
  Eigen::RowVectorXd sd = ((reference.rowwise() - mean).array().square().colwise().sum() / double(reference.rows()))
                              .sqrt()
                              .matrix();
  for (Eigen::Index j = 0; j < sd.size(); ++j)
    if (!(sd[j] > 0)) sd[j] = 1;
  return ((x.rowwise() - mean).array().rowwise() / sd.array()).matrix();
}

// ---- artefacts -----------------------------------------------------------------------------------------------

ArtefactCounts& ArtefactCounts::operator+=(const ArtefactCounts& o) {
  strands += o.strands, short_strands += o.short_strands, penetrating += o.penetrating, flyaway += o.flyaway;
  any += o.any, upright += o.upright;
  return *this;
}

ArtefactCounts count_artefacts(const Strands& s, const std::function<float(const float*)>& sdf,
                               const ArtefactOptions& o) {
  const long long n = (long long)s.num_strands();
  size_t n_short = 0, n_pen = 0, n_fly = 0, n_any = 0, n_up = 0;
  const double up_sin = std::sin(double(o.upright_angle));
#pragma omp parallel for schedule(dynamic, 64) reduction(+ : n_short, n_pen, n_fly, n_any, n_up)
  for (long long i = 0; i < n; ++i) {
    const size_t m = s.strand_size(size_t(i));
    const float* p = s.strand(size_t(i));
    const StrandFaults f = strand_faults(p, m, o, sdf);
    n_short += f.too_short, n_pen += f.inside, n_fly += f.flung, n_any += f.any();
    if (!f.nonfinite && m > 1 && polyline_length(p, m) > o.upright_min_length) {
      const float* tip = p + 3 * (m - 1);
      const double chord = dist3(tip, p);
      n_up += chord > 0 && double(tip[2] - p[2]) > up_sin * chord;
    }
  }
  ArtefactCounts c;
  c.strands = size_t(n), c.short_strands = n_short, c.penetrating = n_pen, c.flyaway = n_fly, c.any = n_any;
  c.upright = n_up;
  return c;
}

// ---- the evaluation ----------------------------------------------------------------------------------------

void check_eval_options(const EvalOptions& o) {
  if (o.k < 1) throw std::invalid_argument("--k: " + std::to_string(o.k) + ", expected >= 1");
  const size_t need = size_t(o.k) + 1;
  if (o.held_out < 1) throw std::invalid_argument("--held-out: 0 styles, expected >= 1");
  if (o.held_out < need)
    throw std::invalid_argument("--held-out: " + std::to_string(o.held_out) + " styles; precision/recall with k = " +
                                std::to_string(o.k) + " needs at least " + std::to_string(need));
  if (o.samples < need)
    throw std::invalid_argument("--samples: " + std::to_string(o.samples) + "; precision/recall with k = " +
                                std::to_string(o.k) + " needs at least " + std::to_string(need));
  if (o.pr_set != 0 && o.pr_set < need)
    throw std::invalid_argument("--pr-set: " + std::to_string(o.pr_set) + " samples; precision/recall with k = " +
                                std::to_string(o.k) + " needs at least " + std::to_string(need));
  if (o.held_out > 100000 || o.samples > 100000)
    throw std::invalid_argument("--held-out / --samples: at most 100000");
  if (o.roots < 1 || o.roots > 1000000) throw std::invalid_argument("--roots: " + std::to_string(o.roots) + ", expected 1 .. 1e6");
  if (o.codec_strands < 1 || o.codec_strands > 1000000)
    throw std::invalid_argument("--codec-strands: " + std::to_string(o.codec_strands) + ", expected 1 .. 1e6");
  if (o.timing_roots < 1 || o.timing_roots > 1000000)
    throw std::invalid_argument("--timing-roots: " + std::to_string(o.timing_roots) + ", expected 1 .. 1e6");
  if (o.timing_runs < 1 || o.timing_runs > 1000)
    throw std::invalid_argument("--timing-runs: " + std::to_string(o.timing_runs) + ", expected 1 .. 1000");
  if (o.codec_coeffs.empty()) throw std::invalid_argument("--coeffs: empty list");
  for (int k : o.codec_coeffs)
    if (k < 1 || k > kMaxCoeffs)
      throw std::invalid_argument("--coeffs: " + std::to_string(k) + " outside [1, " + std::to_string(kMaxCoeffs) + "]");
  if (o.psis.empty()) throw std::invalid_argument("--psi: empty list");
  for (float p : o.psis)
    if (!std::isfinite(p) || p < 0.f || p > 2.f)
      throw std::invalid_argument("--psi: " + std::to_string(p) + " outside [0, 2]");
  const ArtefactOptions& a = o.artefacts;
  if (!(a.min_length >= 0) || !(a.penetration_depth >= 0) || !(a.max_length > 0) || !(a.max_extent > 0) ||
      !(a.segment_jump > 1) || !(a.min_jump >= 0) || !(a.upright_angle >= 0 && a.upright_angle < 1.5708f) ||
      !(a.upright_min_length >= 0))
    throw std::invalid_argument(
        "artefact options: expected min_length >= 0, penetration_depth >= 0, max_length > 0, max_extent > 0, "
        "segment_jump > 1, min_jump >= 0, upright_angle in [0, pi/2), upright_min_length >= 0");
}

namespace {

// The groom engine of the model's training pool (the "training" metadata's "groom_engine"), -1 if absent.
int model_groom_engine(const model::PermModel& model) {
  auto it = model.metadata().find("training");
  if (it == model.metadata().end()) return -1;
  try {
    const nlohmann::json t = nlohmann::json::parse(it->second);
    if (t.is_object() && t.contains("groom_engine") && t["groom_engine"].is_number_integer())
      return t["groom_engine"].get<int>();
  } catch (const std::exception&) {
  }
  return -1;
}

// Hair texels of a single-item batch.
std::vector<int32_t> hair_texels(const GeometryTexture& t) {
  std::vector<int32_t> out;
  for (size_t i = 0; i < t.mask.size(); ++i)
    if (t.mask[i]) out.push_back(int32_t(i));
  return out;
}

// Strands decoded (zero roots: both errors ignore a common translation) from k channels of a [1,C,R,R]
// tensor at the texels.
Strands decode_at(const StrandCodec& codec, int k, const nn::Tensor& t, const std::vector<int32_t>& texels) {
  const int64_t RR = int64_t(t.shape()[2]) * t.shape()[3];
  std::vector<float> coeffs(texels.size() * size_t(k));
  for (size_t j = 0; j < texels.size(); ++j)
    for (int c = 0; c < k; ++c) coeffs[j * size_t(k) + size_t(c)] = t.data()[c * RR + texels[j]];
  Strands s = Strands::uniform(texels.size(), kStrandSamples);
  codec.decode_into(coeffs.data(), size_t(k), texels.size(), k, nullptr, s.points.data());
  return s;
}

void add_errors(StrandErrors& e, const Strands& pred, const Strands& gt) {
  const size_t n = pred.num_strands();
  if (n == 0) return;
  const double w = double(n), tot = double(e.strands) + w;
  e.position = (e.position * double(e.strands) + position_error(pred, gt) * w) / tot;
  e.curvature = (e.curvature * double(e.strands) + curvature_error(pred, gt) * w) / tot;
  e.strands += n;
  ++e.styles;
}

// s through the codec, from one encode: with every coefficient (K = 64, what the model can produce at best: the
// held-out reference for descriptors and for section 4b) and with only the first `keep` (the rest zero: what G
// and F make).
struct RoundTrips {
  Strands all, first;
};
RoundTrips codec_round_trips(const StrandCodec& codec, const Strands& s, int keep) {
  if (s.num_strands() == 0) return {s, s};
  RowMatrixXf c = codec.encode(s);
  RowMatrixXf roots(Eigen::Index(s.num_strands()), 3);
  for (size_t j = 0; j < s.num_strands(); ++j)
    for (int d = 0; d < 3; ++d) roots(Eigen::Index(j), d) = s.strand(j)[d];
  RoundTrips r;
  r.all = codec.decode(c, roots);
  if (keep < c.cols()) c.rightCols(c.cols() - keep).setZero();
  r.first = codec.decode(c, roots);
  return r;
}

double max_guide_distance(const Strands& a, const Strands& b) {
  if (a.points.size() != b.points.size()) return INFINITY;
  double m = 0;
  for (size_t q = 0; q < a.num_points(); ++q) m = std::max(m, dist3(a.points.data() + 3 * q, b.points.data() + 3 * q));
  return m;
}

void strand_extent(const Strands& s, double* max_len, double* max_ext) {
  for (size_t i = 0; i < s.num_strands(); ++i) {
    const float* p = s.strand(i);
    double len = 0;
    for (size_t q = 1; q < s.strand_size(i); ++q) {
      len += dist3(p + 3 * q, p + 3 * (q - 1));
      *max_ext = std::max(*max_ext, dist3(p + 3 * q, p));
    }
    *max_len = std::max(*max_len, len);
  }
}

StyleDescriptor mean_descriptor(const std::vector<StyleDescriptor>& d) {
  StyleDescriptor m;
  if (d.empty()) return m;
  const Eigen::RowVectorXd v = descriptor_matrix(d).colwise().mean();
  m.length_mean = v[0], m.length_spread = v[1], m.volume_offset = v[2], m.volume_extent = v[3];
  m.curvature_mean = v[4], m.curl_ratio = v[5], m.part_asymmetry = v[6], m.part_spread = v[7];
  for (const StyleDescriptor& x : d) m.chord_mean += x.chord_mean / double(d.size());
  return m;
}

// sample_theta's source of θ and rule, in words (the report's section 4 header).
std::string theta_sampling_text(const model::PermModel& m) {
  std::string s;
  const char* space = m.priors().theta_prior_in_z() ? "Z" : m.priors().theta_prior_in_wplus() ? "W+" : "W";
  if (m.priors().has_theta_prior_centres())
    s = "theta prior, " + std::to_string(m.priors().theta_prior_kernels()) + " kernels in " + space + " (bandwidth " +
        fmt("%.2f", m.priors().theta_prior_bandwidth()) + ", " + std::to_string(m.priors().theta_prior_components()) + " axes)";
  else if (m.priors().has_theta_prior())
    s = std::string("theta prior, a Gaussian in ") + space + " (" + std::to_string(m.priors().theta_prior_components()) + " axes)";
  else
    s = "the mapping network (as published)";
  if (m.priors().has_theta_rejection()) {
    const auto& r = m.priors().theta_rejection();
    s += "; redrawn while > " + fmt("%.1f", 100 * r.max_share) + " % of hair guides are " +
         fmt("%.1f", 1000 * r.margin) + " mm inside the head (at most " + std::to_string(r.max_tries) + " draws";
    if (r.centre_tries > 1)
      s += ", " + std::to_string(r.centre_tries) + " around one centre, bandwidth x " + fmt("%.2f", r.shrink) +
           " per redraw";
    s += ")";
  }
  return s;
}

// sample_beta's source of β and rule, in words (the report's section 4 header).
std::string beta_sampling_text(const model::PermModel& m) {
  std::string s;
  if (m.priors().beta_prior_mixture_size() > 1)
    s = "beta prior, a mixture of " + std::to_string(m.priors().beta_prior_mixture_size()) + " Gaussians (" +
        std::to_string(m.priors().beta_prior_components()) + " axes each)";
  else if (m.priors().has_beta_prior())
    s = "beta prior, a Gaussian (" + std::to_string(m.priors().beta_prior_components()) + " axes)";
  else
    s = "N(0, I) (as published)";
  if (m.priors().has_beta_centres())
    s += "; near the beta of the haircut's nearest theta centre (bandwidth " + fmt("%.2f", m.priors().beta_centre_bandwidth()) + ")";
  if (m.priors().has_beta_rejection()) {
    const auto& r = m.priors().beta_rejection();
    s += "; redrawn while > " + fmt("%.1f", 100 * r.max_share) + " % of the hair at the guide roots is " +
         r.describe_spoilt() + " (at most " + std::to_string(r.max_tries) + " draws)";
  }
  return s;
}
}  // namespace

ModelEval evaluate_model(model::PermModel& model, const Head& head, const EvalOptions& o) {
  check_eval_options(o);
  check_training_codec(model.codec(), kMaxCoeffs, "model codec");
  const auto t_start = Clock::now();
  ModelEval e;
  e.config = model.config().name;
  e.held_out = o.held_out;
  e.groom_engine = groom::kEngineVersion;
  e.model_groom_engine = model_groom_engine(model);
  const size_t sections = 6;
  size_t done = 0;
  auto section_done = [&](const char* name) {
    if (o.progress) o.progress(++done, sections, name);
  };
  model.set_head(head);
  const float* centre = head.centroid();
  e.theta_sampling = theta_sampling_text(model);
  e.theta_rejection = model.priors().has_theta_rejection();
  e.beta_sampling = beta_sampling_text(model);
  e.beta_rejection = model.priors().has_beta_rejection();

  // 1. The codec on held-out strands.
  e.codec = eval_codec(model.codec(), head, o.codec_coeffs, o.held_out, o.codec_strands);
  section_done("codec");

  // 2, 3. F and the VAE on held-out textures at the model's resolution (one at a time: paper textures are
  // 16 MB each).
  {
    const int R = model.config().texture_resolution(), g = model.config().guide_resolution();
    GroomTextureSource src(head, model.codec(), R, /*held_out=*/true);
    model::PermNetworks::superres(model).set_training(false);
    model::PermNetworks::encoder(model).set_training(false);
    model::ResidualDecoder& D = model::PermNetworks::residual(model);
    // Previous style's residual textures (GT, through E, from a random β) and mask, for the β spread.
    nn::Tensor prev_gt, prev_enc, prev_smp, prev_mask;
    double sd = 0, se = 0, ss = 0;
    int64_t nspread = 0;
    for (size_t i = 0; i < o.held_out; ++i) {
      const TrainingPool pool = TrainingPool::from_textures({src.texture(i)});
      const TextureBatch b = make_batch(pool, {0}, g);
      const std::vector<int32_t> texels = hair_texels(b.items[0]);
      if (texels.empty()) continue;
      const nn::Tensor low = model::PermNetworks::superres(model).forward(b.guide, b.guide_mask);
      add_errors(e.superres, decode_at(model.guide_codec(), kGuideCoeffs, low, texels),
                 decode_at(model.guide_codec(), kGuideCoeffs, b.low, texels));
      const model::EncoderOutput enc = model::PermNetworks::encoder(model).forward(model::encoder_input(b.residual, b.mask, D.mean, D.std_dev));
      const model::TextureOutput out = D.synthesize(detail::broadcast_ws(enc.mu, model.config().beta_ws()));
      const nn::Tensor pred = nn::concat_channels(b.low, out.image), gt = nn::concat_channels(b.low, b.residual);
      const Strands vae_pred = decode_at(model.codec(), kMaxCoeffs, pred, texels),
                    vae_gt = decode_at(model.codec(), kMaxCoeffs, gt, texels);
      add_errors(e.vae, vae_pred, vae_gt);
      {
        // Zero roots: the curl statistics do not depend on where a strand grows.
        const StyleDescriptor dg = style_descriptor(vae_gt, centre), dp = style_descriptor(vae_pred, centre);
        VaeCurls& vc = e.vae_curls;
        ++vc.styles;
        vc.curl_ratio_gt += dg.curl_ratio, vc.curl_ratio_e += dp.curl_ratio;
        vc.curvature_gt += dg.curvature_mean, vc.curvature_e += dp.curvature_mean;
        if (dg.curl_ratio >= VaeCurls::kCurlyThreshold) ++vc.curly, vc.curly_gt += dg.curl_ratio, vc.curly_e += dp.curl_ratio;
      }
      const model::TextureOutput smp = D.synthesize(model.sample_beta(o.seed + i).reshape(
          {1, model.config().beta_ws(), model.config().residual.w_dim}));
      if (prev_mask.numel() > 0) {  // every held-out texture has the model's resolution
        const int64_t RR = b.mask.numel();
        for (int c = 0; c < kResidualCoeffs; ++c) {
          const double inv = 1.0 / D.std_dev[c];
          for (int64_t t = 0; t < RR; ++t) {
            if (b.mask[t] < 0.5f || prev_mask[t] < 0.5f) continue;
            const int64_t k = int64_t(c) * RR + t;
            sd += std::fabs(b.residual[k] - prev_gt[k]) * inv;
            se += std::fabs(out.image[k] - prev_enc[k]) * inv;
            ss += std::fabs(smp.image[k] - prev_smp[k]) * inv;
            ++nspread;
          }
        }
        ++e.beta_spread.pairs;
      }
      prev_gt = b.residual.clone();
      prev_enc = out.image.clone();
      prev_smp = smp.image.clone();
      prev_mask = b.mask.clone();
    }
    if (VaeCurls& vc = e.vae_curls; vc.styles > 0) {
      const double n = double(vc.styles);
      vc.curl_ratio_gt /= n, vc.curl_ratio_e /= n, vc.curvature_gt /= n, vc.curvature_e /= n;
      if (vc.curly > 0) vc.curly_gt /= double(vc.curly), vc.curly_e /= double(vc.curly);
    }
    if (nspread > 0) {
      e.beta_spread.data = sd / double(nspread);
      e.beta_spread.encoded = se / double(nspread);
      e.beta_spread.sampled = ss / double(nspread);
      e.beta_spread.prior_components = model.priors().beta_prior_components();
      e.beta_spread.prior_mixture = model.priors().beta_prior_mixture_size();
    }
    model.invalidate();
  }
  section_done("superres");
  section_done("vae");

  // 4. Held-out styles: descriptors (through the codec, as the model's output is), limits, the data's own
  // artefact rate.
  const SdfGrid& grid = head.sdf_grid();
  const std::function<float(const float*)> sdf = [&grid](const float* p) { return grid.sample(p); };
  std::vector<StyleDescriptor> real;
  StrandMeasures data_strands, data_other_strands;  // the realism rows' data and the second set for their floor
  StrandMeasures data_codec, data_low;               // the held-out strands through the codec: all / 10 coefficients
  {
    const groom::Environment env = groom::head_environment(head);
    double max_len = 0, max_ext = 0;
    ArtefactOptions data_limits = o.artefacts;
    data_limits.max_length = data_limits.max_extent = INFINITY;  // the data's own maxima: never beyond 1.5x
    for (size_t i = 0; i < o.held_out; ++i) {
      const Strands s = groom_strands(head, env, groom::sample_style(held_out_seed(i)), o.roots);
      strand_extent(s, &max_len, &max_ext);
      e.held_out_artefacts += count_artefacts(s, sdf, data_limits);
      const RoundTrips coded = codec_round_trips(model.codec(), s, kGuideCoeffs);
      real.push_back(style_descriptor(coded.all, centre));
      data_strands.add(s, &grid);
      data_codec.add(coded.all, &grid);
      data_low.add(coded.first, &grid);
      data_other_strands.add(groom_strands(head, env, groom::sample_style(held_out_seed(o.held_out + i)), o.roots),
                             &grid);
    }
    e.realism_data_strands = data_strands.size();
    e.realism_reference = {
        compare_strands("held-out through the codec", data_codec, data_strands, data_other_strands),
        compare_strands("held-out, first " + std::to_string(kGuideCoeffs) + " coefficients", data_low, data_strands,
                        data_other_strands)};
    e.artefact_limits = o.artefacts;
    if (std::isinf(e.artefact_limits.max_length)) e.artefact_limits.max_length = float(1.5 * max_len);
    if (std::isinf(e.artefact_limits.max_extent)) e.artefact_limits.max_extent = float(1.5 * max_ext);
    e.held_out_mean = mean_descriptor(real);
    e.held_out_descriptors = real;
  }
  const Eigen::MatrixXd real_m = descriptor_matrix(real);
  const Eigen::MatrixXd real_std = standardise(real_m, real_m);

  // 4, 5. Samples of G per ψ; pairs (2j, 2j+1) of the first ψ for the β swap.
  const RootSet roots = head.sample_roots(o.roots, 0);
  model::FilterOptions bald_only;  // artefacts: every non-bald strand, short ones included
  bald_only.min_length = 0.f;
  const model::FilterOptions user;  // descriptors: what a user gets (bald and short strands filtered)
  // Sums over the pairs of the disentanglement ratios' numerators and denominators (see Disentanglement).
  double hair_num = 0, hair_den = 0, curl_num = 0, curl_den = 0, beta_num = 0, beta_den = 0;
  size_t pairs = 0;
  double guide_max = 0;
  for (size_t pi = 0; pi < o.psis.size(); ++pi) {
    SampleQuality q;
    q.psi = o.psis[pi];
    std::vector<StyleDescriptor> fake;
    StrandMeasures guide_strands, low_strands, full_strands;  // realism by stage
    nn::Tensor theta_prev, beta_prev;
    std::vector<nn::Tensor> thetas0, betas0;  // the first ψ's latents, for the curly-donor transfer
    Strands guides_prev;
    StyleDescriptor desc_prev;
    for (size_t i = 0; i < o.samples; ++i) {
      const nn::Tensor theta = model.sample_theta(o.seed + i, q.psi);
      q.theta_draws += size_t(model.last_theta_draws());
      const nn::Tensor beta = model.sample_beta(o.seed + i, theta);
      q.beta_draws += size_t(model.last_beta_draws());
      const model::PermOutput& a = model.generate(theta, beta, roots.positions.data(), roots.size(), bald_only);
      const ArtefactCounts sample_artefacts = count_artefacts(a.strands, sdf, e.artefact_limits);
      q.artefacts += sample_artefacts;
      q.sample_artefact_rates.push_back(sample_artefacts.rate());
      q.bald += a.report.bald;
      q.roots += a.report.roots;
      const model::PermOutput& u = model.generate(theta, beta, roots.positions.data(), roots.size(), user);
      fake.push_back(style_descriptor(u.strands, centre));
      full_strands.add(u.strands, &grid);
      guide_strands.add(hair_guides(u), &grid);
      low_strands.add(without_residual(model, roots), &grid);
      if (pi != 0) continue;
      thetas0.push_back(theta);
      betas0.push_back(beta);
      if (i % 2 == 0) {
        theta_prev = theta;
        beta_prev = beta;
        guides_prev = u.guide_strands;
        desc_prev = fake.back();
        continue;
      }
      // AA = sample i-1, BB = sample i, AB = (θ of i-1, β of i), every stage recomputed.
      model.invalidate();
      const model::PermOutput& ab = model.generate(theta_prev, beta, roots.positions.data(), roots.size(), user);
      guide_max = std::max(guide_max, max_guide_distance(guides_prev, ab.guide_strands));
      const StyleDescriptor desc_ab = style_descriptor(ab.strands, centre);
      // BA = (θ of i, β of i-1): what B's haircut looks like with A's curls.
      const StyleDescriptor desc_ba =
          style_descriptor(model.generate(theta, beta_prev, roots.positions.data(), roots.size(), user).strands, centre);
      const Eigen::MatrixXd rows =
          standardise(descriptor_matrix({desc_prev, desc_ab, fake.back(), desc_ba}), real_m);  // AA, AB, BB, BA
      double hn = 0, hd = 0, cn = 0, cd = 0, bn = 0, bd = 0;
      for (int j : haircut_descriptor_indices()) {
        hn += (rows(1, j) - rows(0, j)) * (rows(1, j) - rows(0, j));
        hd += (rows(2, j) - rows(0, j)) * (rows(2, j) - rows(0, j));
      }
      for (int j : curl_descriptor_indices()) {
        cn += (rows(1, j) - rows(0, j)) * (rows(2, j) - rows(0, j));
        cd += (rows(2, j) - rows(0, j)) * (rows(2, j) - rows(0, j));
        bn += (rows(1, j) - rows(0, j)) * (rows(2, j) - rows(3, j));
        bd += (rows(2, j) - rows(3, j)) * (rows(2, j) - rows(3, j));
      }
      hair_num += std::sqrt(hn);
      hair_den += std::sqrt(hd);
      curl_num += cn;
      curl_den += cd;
      beta_num += bn;
      beta_den += bd;
      ++pairs;
    }
    q.samples = o.samples;
    {
      const Eigen::MatrixXd fake_std = standardise(descriptor_matrix(fake), real_m);
      const Eigen::Index per = o.pr_set == 0 || o.pr_set >= o.samples ? fake_std.rows() : Eigen::Index(o.pr_set);
      q.pr_set = size_t(per);
      for (Eigen::Index s = 0; s + per <= fake_std.rows(); s += per)
        q.pr_sets.push_back(precision_recall(real_std, fake_std.middleRows(s, per), o.k));
      for (const PrecisionRecall& p : q.pr_sets) {
        q.pr.precision += p.precision / double(q.pr_sets.size());
        q.pr.recall += p.recall / double(q.pr_sets.size());
      }
    }
    if (pi == 0) {
      // Curly donors (Disentanglement::curly_moved): one pair per 8 samples, 1 to 32.
      const size_t k = std::clamp<size_t>(o.samples / 8, 1, 32);
      std::vector<double> moved;
      for (const auto& [dn, tg] : curly_transfer_pairs(fake, k)) {
        const StyleDescriptor td =
            style_descriptor(model.generate(thetas0[tg], betas0[dn], roots.positions.data(), roots.size(), user).strands,
                             centre);
        const Eigen::MatrixXd rows = standardise(descriptor_matrix({fake[tg], fake[dn], td}), real_m);  // T, D, TD
        std::vector<double> ct, cd, ctd;
        for (int j : curl_descriptor_indices()) ct.push_back(rows(0, j)), cd.push_back(rows(1, j)), ctd.push_back(rows(2, j));
        moved.push_back(moved_toward(ct, cd, ctd));
      }
      Disentanglement& d = e.pairs;
      d.curly_pairs = moved.size();
      for (double m : moved) d.curly_moved += m / double(moved.size());
      for (double m : moved) d.curly_moved_sd += (m - d.curly_moved) * (m - d.curly_moved);
      d.curly_moved_sd = moved.size() > 1 ? std::sqrt(d.curly_moved_sd / double(moved.size() - 1)) : 0.0;
    }
    q.mean = mean_descriptor(fake);
    q.descriptors = std::move(fake);
    q.realism = {compare_strands("guides", guide_strands, data_strands, data_other_strands),
                 compare_strands("guides upsampled (no residual)", low_strands, data_strands, data_other_strands),
                 compare_strands("full model", full_strands, data_strands, data_other_strands)};
    e.samples.push_back(q);
  }
  {
    Disentanglement& d = e.pairs;
    d.pairs = pairs;
    d.guide_distance = guide_max;
    d.haircut_change = hair_den > 0 ? hair_num / hair_den : 0.0;
    d.curl_moved = curl_den > 0 ? curl_num / curl_den : 0.0;
    d.curl_moved_beta = beta_den > 0 ? beta_num / beta_den : 0.0;
    d.beta_curl_share = curl_den > 0 ? beta_den / curl_den : 0.0;
  }
  section_done("samples");
  section_done("pairs");

  // 6. Full M at timing_roots: every stage recomputed each run.
  {
    const RootSet troots = head.sample_roots(o.timing_roots, 0);
    const nn::Tensor theta = model.sample_theta(o.seed, 1.f), beta = model.sample_beta(o.seed);
    std::vector<std::pair<double, std::map<std::string, double>>> runs;
    for (int r = 0; r < o.timing_runs; ++r) {
      model.invalidate();
      const auto t0 = Clock::now();
      const model::PermOutput& out = model.generate(theta, beta, troots.positions.data(), troots.size(), user);
      runs.push_back({1e3 * seconds_since(t0), out.timings_ms});
    }
    e.timing.roots = troots.size();
    for (const auto& r : runs) e.timing.runs_ms.push_back(r.first);
    std::vector<size_t> order(runs.size());
    for (size_t i = 0; i < order.size(); ++i) order[i] = i;
    std::sort(order.begin(), order.end(), [&](size_t a, size_t b) { return runs[a].first < runs[b].first; });
    const size_t mid = order[(order.size() - 1) / 2];
    e.timing.median_ms = runs[mid].first;
    e.timing.stages_ms = runs[mid].second;
    model.invalidate();
  }
  section_done("timing");
  e.seconds = seconds_since(t_start);
  return e;
}

}  // namespace perm::train
