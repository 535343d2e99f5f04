// The codec trainer (closed-form PCA over groom-engine strands) and its held-out evaluation.
#include "perm/train/codec_train.h"

#include <stdexcept>
#include <string>

#include "perm/hair.h"
#include "perm/scalp.h"
#include "perm/train/augment.h"

namespace perm::train {

Strands groom_strands(const Head& head, const groom::Environment& env, const groom::Style& style, size_t count) {
  const RootSet roots = head.sample_roots(count, style.seed);
  std::vector<uint8_t> hair;
  groom::GrowOptions opt;
  opt.points = kStrandSamples;
  const Strands grown = groom::grow(style, env, roots, opt, &hair);
  Strands out;
  out.points.reserve(grown.points.size());
  out.offsets.reserve(grown.offsets.size());
  for (size_t i = 0; i < grown.num_strands(); ++i)
    if (hair[i]) out.add_strand(grown.strand(i), grown.strand_size(i));
  return out;
}

StrandCodec train_codec(const Head& head, const CodecTrainOptions& o, const ItemCallback& callback) {
  if (o.styles == 0) throw std::invalid_argument("train_codec: styles must be >= 1");
  if (o.strands_per_style < 1 || o.strands_per_style > 1000000)
    throw std::invalid_argument("train_codec: strands_per_style must be in [1, 1e6]");
  if (o.coeffs < 1 || o.coeffs > kMaxCoeffs) throw std::invalid_argument("train_codec: coeffs must be in [1, 64]");
  training_seed(o.first_index + o.styles - 1);  // throws if the range reaches the held-out seeds
  const groom::Environment env = groom::head_environment(head);
  CodecFitter fitter;
  for (size_t i = 0; i < o.styles; ++i) {
    const groom::Style style = groom::sample_style(training_seed(o.first_index + i));
    const Strands s = groom_strands(head, env, style, o.strands_per_style);
    if (s.num_strands() == 0) continue;  // an all-bald draw (rare) adds nothing
    fitter.add(s);
    if (o.mirror) fitter.add(mirror_strands(s));
    if (callback) callback(i + 1, o.styles, groom::family_name(style.family));
  }
  if (fitter.num_strands() < 2) throw std::runtime_error("train_codec: the styles gave fewer than 2 strands");
  CodecInfo info;
  info.frame = "blender";
  info.units = "m";
  return fitter.finish(o.coeffs, info);
}

CodecEval eval_codec(const StrandCodec& codec, const Head& head, const std::vector<int>& ks, size_t styles,
                     size_t strands_per_style, const ItemCallback& callback) {
  check_training_codec(codec, 1, "eval_codec");
  if (ks.empty()) throw std::invalid_argument("eval_codec: no coefficient counts");
  for (int k : ks)
    if (k < 1 || k > codec.num_coeffs())
      throw std::invalid_argument("eval_codec: coefficient count " + std::to_string(k) + " outside [1, " +
                                  std::to_string(codec.num_coeffs()) + "]");
  if (styles == 0 || strands_per_style == 0) throw std::invalid_argument("eval_codec: styles and strands must be >= 1");
  const groom::Environment env = groom::head_environment(head);
  CodecEval ev;
  ev.coeffs = ks;
  ev.position_error.assign(ks.size(), 0.0);
  ev.curvature_error.assign(ks.size(), 0.0);
  for (size_t i = 0; i < styles; ++i) {
    const groom::Style style = groom::sample_style(held_out_seed(i));
    const Strands s = groom_strands(head, env, style, strands_per_style);
    if (s.num_strands() == 0) continue;
    const RowMatrixXf c = codec.encode(s);
    RowMatrixXf roots(Eigen::Index(s.num_strands()), 3);
    for (size_t j = 0; j < s.num_strands(); ++j)
      for (int d = 0; d < 3; ++d) roots(Eigen::Index(j), d) = s.strand(j)[d];
    for (size_t j = 0; j < ks.size(); ++j) {
      const Strands r = codec.decode(c.leftCols(ks[j]), roots);
      ev.position_error[j] += position_error(s, r);
      ev.curvature_error[j] += curvature_error(s, r);
    }
    ++ev.styles;
    ev.strands += s.num_strands();
    if (callback) callback(i + 1, styles, groom::family_name(style.family));
  }
  if (ev.styles == 0) throw std::runtime_error("eval_codec: every held-out style was bald");
  for (size_t j = 0; j < ks.size(); ++j) ev.position_error[j] /= double(ev.styles), ev.curvature_error[j] /= double(ev.styles);
  return ev;
}

}  // namespace perm::train
