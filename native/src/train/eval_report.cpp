// `perm eval`'s report and JSON (perm/train/eval.h: eval_report, eval_json) from a ModelEval; the measurements
// are eval_model.cpp's.
#include <algorithm>
#include <cmath>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>

#include "eval_detail.h"
#include "perm/train/eval.h"

namespace perm::train {

using detail::fmt;

namespace {

// Section 4b's stages as JSON: [{stage, strands, rows: [{measure, model_median, data_median, w1_norm, floor_norm}]}].
nlohmann::json realism_json(const std::vector<RealismStage>& stages) {
  nlohmann::json a = nlohmann::json::array();
  for (const RealismStage& st : stages) {
    nlohmann::json r = nlohmann::json::array();
    for (const RealismRow& row : st.rows)
      r.push_back({{"measure", row.measure}, {"model_median", row.model_median}, {"data_median", row.data_median},
                   {"w1_norm", row.w1_norm}, {"floor_norm", row.floor_norm}});
    a.push_back({{"stage", st.stage}, {"strands", st.strands}, {"rows", r}});
  }
  return a;
}

}  // namespace

// ---- the report --------------------------------------------------------------------------------------------

namespace {

// "PASS (0.05 mm under the target)" / "MISS by 0.05 mm (+10 %)"; values in the printed unit.
std::string verdict(double value, double target, bool at_most, const std::string& unit, const char* f = "%.3g") {
  const bool pass = at_most ? value <= target : value >= target;
  const double gap = std::abs(value - target);
  std::string s = std::string(pass ? "PASS" : "MISS") + (pass ? " (" : " by ") + fmt(f, gap) + unit;
  if (pass) return s + (at_most ? " under)" : " over)");
  if (target != 0) s += " (" + fmt("%+.0f", 100.0 * (value - target) / target) + " %)";
  return s;
}

std::string pct(double v) { return fmt("%.2f", 100 * v) + " %"; }

int codec64_index(const CodecEval& c) {
  for (size_t j = 0; j < c.coeffs.size(); ++j)
    if (c.coeffs[j] == kMaxCoeffs) return int(j);
  return -1;
}

std::string descriptor_line(const char* what, const StyleDescriptor& d) {
  return std::string(what) + fmt(" length %.1f", 100 * d.length_mean) + fmt(" ± %.1f cm", 100 * d.length_spread) +
         fmt(" (root to tip %.1f cm)", 100 * d.chord_mean) +
         fmt(", volume %.2f cm", 100 * d.volume_offset) + fmt(" / extent %.1f cm", 100 * d.volume_extent) +
         fmt(", curvature %.4f 1/mm", 1e-3 * d.curvature_mean) + fmt(", curl %.3f", d.curl_ratio) +
         fmt(", part %+.3f", d.part_asymmetry) + fmt(" / %+.3f", d.part_spread);
}

}  // namespace

// The realism targets of a full-model stage: the largest ratio of normalised W1 to its floor over the measures,
// and the median curvature over the data's.
struct RealismVerdict {
  double worst_ratio = 0;
  std::string worst_measure;
  double curvature_ratio = 0;
};
RealismVerdict realism_verdict(const RealismStage& st) {
  RealismVerdict v;
  for (const RealismRow& r : st.rows) {
    const double ratio = r.floor_norm > 0 ? r.w1_norm / r.floor_norm : INFINITY;
    if (std::isfinite(r.w1_norm) && ratio > v.worst_ratio) v.worst_ratio = ratio, v.worst_measure = r.measure;
    if (r.measure == "curvature" && r.data_median > 0) v.curvature_ratio = r.model_median / r.data_median;
  }
  return v;
}

std::string eval_report(const ModelEval& e, const EvalTargets& t) {
  std::ostringstream o;
  int met = 0, total = 0;
  auto count = [&](double value, double target, bool at_most) {
    ++total;
    met += at_most ? value <= target : value >= target;
  };
  o << "perm eval " << e.model << " (configuration " << e.config << "): " << e.held_out << " held-out styles, "
    << fmt("%.1f s", e.seconds) << "\n";
  o << "   held-out styles grown by groom engine v" << e.groom_engine << "; the model's training pool: "
    << (e.model_groom_engine < 0 ? std::string("not recorded") : "v" + std::to_string(e.model_groom_engine)) << "\n";
  if (e.model_groom_engine < 0)
    o << "   NOTE: the model does not record its pool's engine; if the engines differ, precision / recall compare "
         "it with data it was not trained on\n";
  else if (e.model_groom_engine != e.groom_engine)
    o << "   NOTE: the engines differ, so precision / recall compare the model with data it was not trained on\n";

  o << "\n1. codec on held-out strands (" << e.codec.styles << " styles, " << e.codec.strands << " strands)\n";
  o << "   coeffs  position mm  curvature 1/mm\n";
  for (size_t j = 0; j < e.codec.coeffs.size(); ++j) {
    o << fmt("   %6.0f", e.codec.coeffs[j]) << fmt("  %11.4f", 1e3 * e.codec.position_error[j])
      << fmt("  %14.5f", 1e-3 * e.codec.curvature_error[j]);
    if (e.codec.coeffs[j] == kMaxCoeffs) {
      o << "   target <= " << t.codec64_mm << " mm: " << verdict(1e3 * e.codec.position_error[j], t.codec64_mm, true, " mm");
      count(1e3 * e.codec.position_error[j], t.codec64_mm, true);
    }
    o << "\n";
  }

  o << "\n2. F upsampling (GT guide texture + mask in, low-rank texture out, K = 10 vs GT low-rank; "
    << e.superres.styles << " styles, " << e.superres.strands << " strands)\n";
  o << "   position " << fmt("%.3f mm", 1e3 * e.superres.position) << ", curvature "
    << fmt("%.5f 1/mm", 1e-3 * e.superres.curvature) << "   target <= " << t.superres_mm
    << " mm: " << verdict(1e3 * e.superres.position, t.superres_mm, true, " mm") << "\n";
  count(1e3 * e.superres.position, t.superres_mm, true);

  o << "\n3. VAE reconstruction (E -> D, GT low-rank + predicted residual vs GT, K = 64; " << e.vae.styles
    << " styles, " << e.vae.strands << " strands)\n";
  o << "   position " << fmt("%.3f mm", 1e3 * e.vae.position) << ", curvature " << fmt("%.5f 1/mm", 1e-3 * e.vae.curvature)
    << "   target <= " << t.vae_mm << " mm: " << verdict(1e3 * e.vae.position, t.vae_mm, true, " mm") << "\n";
  count(1e3 * e.vae.position, t.vae_mm, true);
  o << "   beta's effect: consecutive styles' residual textures differ by " << fmt("%.3f", e.beta_spread.data)
    << " std; decoded through E by " << fmt("%.3f", e.beta_spread.encoded) << ", from random beta ("
    << (e.beta_spread.prior_mixture > 1   ? "the model's beta prior, " + std::to_string(e.beta_spread.prior_mixture) + " Gaussians"
        : e.beta_spread.prior_components > 0 ? std::string("the model's beta prior")
                                              : std::string("N(0, I)"))
    << ") by "
    << fmt("%.3f", e.beta_spread.sampled) << " (" << e.beta_spread.pairs << " pairs; 0 = beta ignored)\n";
  {
    const VaeCurls& vc = e.vae_curls;
    o << "   curls kept: curl ratio " << fmt("%.3f", vc.curl_ratio_gt) << " GT, " << fmt("%.3f", vc.curl_ratio_e)
      << " through E; curvature " << fmt("%.4f", 1e-3 * vc.curvature_gt) << " / " << fmt("%.4f", 1e-3 * vc.curvature_e)
      << " 1/mm";
    if (vc.curly > 0)
      o << "; the " << vc.curly << " curly styles (GT curl ratio >= " << fmt("%.1f", VaeCurls::kCurlyThreshold)
        << "): " << fmt("%.3f", vc.curly_gt) << " GT, " << fmt("%.3f", vc.curly_e) << " through E";
    o << "\n";
  }

  const ArtefactOptions& L = e.artefact_limits;
  o << "\n4. sample quality of G (precision/recall, k-NN radii, in " << StyleDescriptor::kSize
    << " hairstyle statistics standardised by the held-out styles)\n";
  o << "   " << descriptor_line("held-out:", e.held_out_mean) << "\n";
  o << "   artefacts: short < " << fmt("%.1f cm", 100 * L.min_length) << " (non-bald), inside the head > "
    << fmt("%.1f mm", 1e3 * L.penetration_depth) << ", flyaway: length > " << fmt("%.1f cm", 100 * L.max_length)
    << " or extent > " << fmt("%.1f cm", 100 * L.max_extent) << " (1.5x held-out max) or a segment > "
    << fmt("%.0fx", L.segment_jump) << " the mean\n";
  o << "   theta: " << e.theta_sampling << "\n";
  o << "   beta: " << e.beta_sampling << "\n";
  const ArtefactCounts& h = e.held_out_artefacts;
  o << "   held-out data itself: " << pct(h.rate()) << " of " << h.strands << " strands (short " << h.short_strands
    << ", inside " << h.penetrating << ", flyaway " << h.flyaway << "); upright " << pct(h.upright_rate()) << "\n";
  for (const SampleQuality& q : e.samples) {
    o << fmt("   psi %.2f", q.psi) << " (" << q.samples << " samples): precision " << fmt("%.3f", q.pr.precision) << " "
      << verdict(q.pr.precision, t.precision, false, "") << ", recall " << fmt("%.3f", q.pr.recall) << " "
      << verdict(q.pr.recall, t.recall, false, "") << "\n";
    if (q.pr_sets.size() > 1)
      o << "      mean of " << q.pr_sets.size() << " sets of " << q.pr_set << " samples; sd over the sets: precision "
        << fmt("%.3f", q.precision_sd()) << ", recall " << fmt("%.3f", q.recall_sd()) << "\n";
    o << "      artefacts " << pct(q.artefacts.rate()) << " of " << q.artefacts.strands << " strands (short "
      << q.artefacts.short_strands << ", inside " << q.artefacts.penetrating << ", flyaway " << q.artefacts.flyaway
      << ")  target <= " << pct(t.artefacts) << ": " << verdict(100 * q.artefacts.rate(), 100 * t.artefacts, true, " %")
      << "; bald roots " << pct(q.roots ? double(q.bald) / double(q.roots) : 0.0) << "\n";
    if (e.theta_rejection)
      o << "      theta draws per sample (rejection): "
        << fmt("%.2f", q.samples ? double(q.theta_draws) / double(q.samples) : 0.0) << "\n";
    if (e.beta_rejection)
      o << "      beta draws per sample (rejection): "
        << fmt("%.2f", q.samples ? double(q.beta_draws) / double(q.samples) : 0.0) << "\n";
    o << "      upright strands (chord > " << fmt("%.0f", L.upright_angle * 180.0 / M_PI) << " deg above horizontal, > "
      << fmt("%.0f cm", 100 * L.upright_min_length) << "; not artefacts, compare the data's) "
      << pct(q.artefacts.upright_rate()) << "\n";
    o << "      " << descriptor_line("samples:", q.mean) << "\n";
    count(q.pr.precision, t.precision, false);
    count(q.pr.recall, t.recall, false);
    count(q.artefacts.rate(), t.artefacts, true);
  }

  o << "\n4b. per-strand realism against the held-out styles (" << e.realism_data_strands
    << " strands; W1 / the data's inter-quartile range; floor: another set of as many held-out styles)\n";
  const auto print_stage = [&](const std::string& title, const RealismStage& st) {
    o << "   " << title << st.stage << " (" << st.strands << " strands)\n";
    o << "      measure        model median   data median   W1/spread   floor\n";
    for (const RealismRow& r : st.rows) {
      const bool angle = r.measure == "root_tilt", per_m = r.measure == "curvature", metres = r.measure == "length" ||
                         r.measure == "wavelength";
      auto show = [&](double v) {
        return angle ? fmt("%9.1f deg", v * 180.0 / M_PI) : per_m ? fmt("%9.1f 1/m", v) : metres ? fmt("%9.1f cm", 100 * v)
                                                                                                : fmt("%13.3f", v);
      };
      o << "      " << r.measure << std::string(size_t(std::max(1, 15 - int(r.measure.size()))), ' ') << show(r.model_median)
        << "  " << show(r.data_median) << fmt("   %9.3f", r.w1_norm) << fmt("  %6.3f", r.floor_norm) << "\n";
    }
  };
  // What the representation itself keeps of the data: the floor under the guides (10 coefficients) and under
  // the full model (all of them).
  for (const RealismStage& st : e.realism_reference) print_stage("reference: ", st);
  for (const SampleQuality& q : e.samples) {
    for (const RealismStage& st : q.realism) print_stage(fmt("psi %.2f, ", q.psi), st);
    if (!q.realism.empty()) {
      const RealismVerdict v = realism_verdict(q.realism.back());
      o << "      full model: worst W1 " << fmt("%.2f", v.worst_ratio) << "x its floor (" << v.worst_measure
        << ")   target <= " << fmt("%.2gx", t.realism_floor_factor) << ": "
        << (v.worst_ratio <= t.realism_floor_factor ? "PASS" : "MISS") << "; median curvature "
        << fmt("%.2f", v.curvature_ratio) << "x the data's   target <= " << fmt("%.2fx", t.realism_curvature_ratio)
        << ": " << (v.curvature_ratio <= t.realism_curvature_ratio ? "PASS" : "MISS") << " (reported, not counted below)\n";
    }
  }

  const Disentanglement& d = e.pairs;
  o << "\n5. disentanglement: beta swapped between " << d.pairs << " pairs of samples"
    << (e.samples.empty() ? "" : fmt(" (psi %.2f)", e.samples[0].psi)) << "\n";
  o << "   guide strands, max distance " << fmt("%.3g mm", 1e3 * d.guide_distance)
    << " (theta only: expected exactly 0): " << (d.guide_distance == 0 ? "PASS" : "MISS") << "\n";
  o << "   haircut statistics (length, volume) change " << fmt("%.3f", d.haircut_change)
    << " of the between-sample difference (expected ~0)\n";
  o << "   curl statistics moved " << fmt("%.3f", d.curl_moved) << " of the way to the beta donor (expected ~1)\n";
  o << "   ... and " << fmt("%.3f", d.curl_moved_beta) << " of the way its beta takes it (donor with its own theta vs "
    << "with the target's beta; 1 = beta's effect does not depend on theta); beta makes "
    << fmt("%.0f %%", 100 * d.beta_curl_share) << " of the donor's difference\n";
  if (d.curly_pairs > 0)
    o << "   curly donors (the transfer sheet's protocol): the " << d.curly_pairs << " curliest samples' beta on the "
      << d.curly_pairs << " straightest long ones moved their curl statistics " << fmt("%.3f", d.curly_moved) << " ± "
      << fmt("%.3f", d.curly_moved_sd) << " of the way (sd over the pairs)\n";
  count(d.guide_distance, 0.0, true);

  o << "\n6. full M at " << e.timing.roots << " roots, every stage recomputed: median "
    << fmt("%.1f ms", e.timing.median_ms) << " of " << e.timing.runs_ms.size() << " runs (";
  bool first = true;
  for (const auto& [k, v] : e.timing.stages_ms) o << (first ? "" : ", ") << k << fmt(" %.1f", v), first = false;
  o << ")   target <= " << t.full_ms << " ms: " << verdict(e.timing.median_ms, t.full_ms, true, " ms", "%.1f") << "\n";
  count(e.timing.median_ms, t.full_ms, true);

  o << "\n" << met << " of " << total << " targets met\n";
  return o.str();
}

std::string eval_json(const ModelEval& e, const EvalTargets& t) {
  using nlohmann::json;
  auto desc = [](const StyleDescriptor& d) {
    json j;
    const auto v = d.values();
    for (int i = 0; i < StyleDescriptor::kSize; ++i) j[StyleDescriptor::names()[size_t(i)]] = v[size_t(i)];
    j["chord_mean"] = d.chord_mean;  // reported, not scored
    return j;
  };
  // Per-style rows: {"names": [...], "rows": [[...], ...]} (SI units), compact enough to keep in the file.
  auto rows = [](const std::vector<StyleDescriptor>& ds) {
    json r = json::array();
    for (const StyleDescriptor& d : ds) {
      const auto v = d.values();
      r.push_back(std::vector<double>(v.begin(), v.end()));
    }
    const auto& n = StyleDescriptor::names();
    return json{{"names", std::vector<std::string>(n.begin(), n.end())}, {"rows", r}};
  };
  auto art = [](const ArtefactCounts& a) {
    return json{{"strands", a.strands},         {"short", a.short_strands}, {"penetrating", a.penetrating},
                {"flyaway", a.flyaway},         {"any", a.any},             {"rate", a.rate()},
                {"upright", a.upright},         {"upright_rate", a.upright_rate()}};
  };
  json j;
  j["model"] = e.model;
  j["config"] = e.config;
  j["held_out_styles"] = e.held_out;
  j["groom_engine"] = e.groom_engine;
  j["model_groom_engine"] = e.model_groom_engine;
  j["seconds"] = e.seconds;
  json codec = json::array();
  for (size_t i = 0; i < e.codec.coeffs.size(); ++i)
    codec.push_back({{"coeffs", e.codec.coeffs[i]},
                     {"position_error_m", e.codec.position_error[i]},
                     {"curvature_error_per_m", e.codec.curvature_error[i]}});
  j["codec"] = {{"styles", e.codec.styles}, {"strands", e.codec.strands}, {"errors", codec}};
  auto errs = [](const StrandErrors& s) {
    return json{{"position_error_m", s.position},
                {"curvature_error_per_m", s.curvature},
                {"strands", s.strands},
                {"styles", s.styles}};
  };
  j["superres"] = errs(e.superres);
  j["vae"] = errs(e.vae);
  j["beta_spread"] = {{"data", e.beta_spread.data},
                      {"encoded", e.beta_spread.encoded},
                      {"sampled", e.beta_spread.sampled},
                      {"pairs", e.beta_spread.pairs},
                      {"prior_components", e.beta_spread.prior_components},
                      {"prior_mixture", e.beta_spread.prior_mixture}};
  j["vae_curls"] = {{"styles", e.vae_curls.styles},
                    {"curly", e.vae_curls.curly},
                    {"curly_threshold", VaeCurls::kCurlyThreshold},
                    {"curl_ratio_gt", e.vae_curls.curl_ratio_gt},
                    {"curl_ratio_e", e.vae_curls.curl_ratio_e},
                    {"curly_curl_ratio_gt", e.vae_curls.curly_gt},
                    {"curly_curl_ratio_e", e.vae_curls.curly_e},
                    {"curvature_gt_per_m", e.vae_curls.curvature_gt},
                    {"curvature_e_per_m", e.vae_curls.curvature_e}};
  const ArtefactOptions& L = e.artefact_limits;
  j["artefact_limits"] = {{"min_length_m", L.min_length}, {"penetration_depth_m", L.penetration_depth},
                          {"max_length_m", L.max_length}, {"max_extent_m", L.max_extent},
                          {"segment_jump", L.segment_jump}, {"min_jump_m", L.min_jump},
                          {"upright_angle_rad", L.upright_angle}, {"upright_min_length_m", L.upright_min_length}};
  j["held_out"] = {{"descriptor_mean", desc(e.held_out_mean)},
                   {"descriptors", rows(e.held_out_descriptors)},
                   {"artefacts", art(e.held_out_artefacts)}};
  json samples = json::array();
  for (const SampleQuality& q : e.samples)
    samples.push_back({{"psi", q.psi},
                       {"samples", q.samples},
                       {"precision", q.pr.precision},
                       {"recall", q.pr.recall},
                       {"pr_set", q.pr_set},
                       {"precision_sd", q.precision_sd()},
                       {"recall_sd", q.recall_sd()},
                       {"pr_sets", [&] {
                          json a = json::array();
                          for (const PrecisionRecall& p : q.pr_sets) a.push_back({p.precision, p.recall});
                          return a;
                        }()},
                       {"artefacts", art(q.artefacts)},
                       {"sample_artefact_rates", q.sample_artefact_rates},
                       {"bald_roots", q.bald},
                       {"theta_draws", q.theta_draws},
                       {"beta_draws", q.beta_draws},
                       {"roots", q.roots},
                       {"descriptor_mean", desc(q.mean)},
                       {"descriptors", rows(q.descriptors)},
                       {"realism", realism_json(q.realism)}});
  j["samples"] = samples;
  j["realism_data_strands"] = e.realism_data_strands;
  j["realism_reference"] = realism_json(e.realism_reference);
  j["theta_sampling"] = e.theta_sampling;
  j["beta_sampling"] = e.beta_sampling;
  j["disentanglement"] = {{"pairs", e.pairs.pairs},
                          {"guide_distance_m", e.pairs.guide_distance},
                          {"haircut_change", e.pairs.haircut_change},
                          {"curl_moved", e.pairs.curl_moved},
                          {"curl_moved_beta", e.pairs.curl_moved_beta},
                          {"beta_curl_share", e.pairs.beta_curl_share},
                          {"curly_pairs", e.pairs.curly_pairs},
                          {"curly_moved", e.pairs.curly_moved},
                          {"curly_moved_sd", e.pairs.curly_moved_sd}};
  j["timing"] = {{"roots", e.timing.roots},
                 {"runs_ms", e.timing.runs_ms},
                 {"median_ms", e.timing.median_ms},
                 {"stages_ms", e.timing.stages_ms}};
  json tg;
  auto target = [&](const std::string& name, double value, double goal, bool at_most) {
    tg[name] = {{"value", value}, {"target", goal}, {"at_most", at_most}, {"pass", at_most ? value <= goal : value >= goal}};
  };
  const int c64 = codec64_index(e.codec);
  if (c64 >= 0) target("codec64_position_mm", 1e3 * e.codec.position_error[size_t(c64)], t.codec64_mm, true);
  target("superres_position_mm", 1e3 * e.superres.position, t.superres_mm, true);
  target("vae_position_mm", 1e3 * e.vae.position, t.vae_mm, true);
  for (const SampleQuality& q : e.samples) {
    const std::string s = fmt("psi_%.2f", q.psi);
    target("precision_" + s, q.pr.precision, t.precision, false);
    target("recall_" + s, q.pr.recall, t.recall, false);
    target("artefact_rate_" + s, q.artefacts.rate(), t.artefacts, true);
    if (!q.realism.empty()) {
      const RealismVerdict v = realism_verdict(q.realism.back());
      target("realism_w1_over_floor_" + s, v.worst_ratio, t.realism_floor_factor, true);
      target("realism_curvature_ratio_" + s, v.curvature_ratio, t.realism_curvature_ratio, true);
    }
  }
  target("guide_distance_m", e.pairs.guide_distance, 0.0, true);
  target("full_m_ms", e.timing.median_ms, t.full_ms, true);
  j["targets"] = tg;
  return j.dump(2);
}

}  // namespace perm::train
