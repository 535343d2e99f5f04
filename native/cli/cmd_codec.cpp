// `perm codec fit | eval | info`: fit the freq-PCA strand codec to hair files, measure its reconstruction
// error per coefficient count (the paper's Fig. 15/16), and describe a codec file.
#include <algorithm>
#include <cstdio>
#include <memory>
#include <numeric>
#include <stdexcept>
#include <sstream>
#include <string>
#include <vector>

#include "commands.h"
#include "perm/file.h"
#include "perm/codec.h"
#include "perm/hair.h"
#include "perm/io.h"

namespace perm::cli {
namespace {

const char* frame_units(Frame f) { return f == Frame::Perm ? "cm" : "m"; }

// Millimetres per unit of the codec, so errors print in mm and 1/mm whatever the frame.
double mm_per_unit(const std::string& units) {
  if (units == "m") return 1000.0;
  if (units == "cm") return 10.0;
  if (units == "mm") return 1.0;
  throw std::invalid_argument("codec units '" + units + "' unknown (expected m, cm or mm)");
}

// A hair file, in `dst` frame, cleaned and resampled to the codec's 100 points.
Strands load_for_codec(const std::string& path, Frame src, Frame dst, SanitizeReport* report) {
  Strands s = read_hair(path);
  if (src != dst) convert_frame(s, src, dst);
  s = sanitize(s, 0.0f, report);
  if (s.num_strands() == 0) throw std::invalid_argument(path + ": no usable strands (" + report->summary() + ")");
  return resample(s, kStrandSamples);
}

std::vector<int> parse_counts(const std::string& list, int max_k) {
  std::vector<int> ks;
  std::stringstream ss(list);
  std::string item;
  while (std::getline(ss, item, ',')) {
    size_t used = 0;
    int k = 0;
    try {
      k = std::stoi(item, &used);
    } catch (const std::exception&) {
      used = 0;
    }
    if (used == 0 || used != item.size() || k < 1 || k > max_k)
      throw std::invalid_argument("--coeffs: '" + item + "' is not a coefficient count in [1, " +
                                  std::to_string(max_k) + "]");
    ks.push_back(k);
  }
  if (ks.empty()) throw std::invalid_argument("--coeffs: empty list");
  return ks;
}

struct FitArgs {
  std::vector<std::string> files;
  std::string out, frame = "blender", from_frame;
  int coeffs = kMaxCoeffs;
};

void run_fit(const FitArgs& a) {
  const Frame dst = frame_from_name(a.frame);
  const Frame src = a.from_frame.empty() ? dst : frame_from_name(a.from_frame);
  if (a.coeffs < 1 || a.coeffs > kMaxCoeffs) throw std::invalid_argument("--coeffs must be in [1, 64]");
  check_writable(a.out);  // fail before a long fit, not after it, if the output cannot be written
  CodecFitter fitter;
  for (const std::string& path : a.files) {  // one file in memory at a time
    SanitizeReport rep;
    const Strands s = load_for_codec(path, src, dst, &rep);
    fitter.add(s);
    std::printf("%s: %zu strands%s%s\n", path.c_str(), s.num_strands(), rep.dropped() ? ", " : "",
                rep.dropped() ? rep.summary().c_str() : "");
  }
  CodecInfo info;
  info.frame = frame_name(dst);
  info.units = frame_units(dst);
  const StrandCodec codec = fitter.finish(a.coeffs, info);
  codec.save(a.out);
  const auto& v = codec.variance_ratio();
  const double total = std::accumulate(v.begin(), v.end(), 0.0);
  const int guide = std::min(kGuideCoeffs, codec.num_coeffs());
  const double g = std::accumulate(v.begin(), v.begin() + guide, 0.0);
  std::printf("fitted %d coefficients on %llu strands (frame %s, %s): explained variance %.6f (first %d: %.6f)\n",
              codec.num_coeffs(), static_cast<unsigned long long>(fitter.num_strands()), info.frame.c_str(),
              info.units.c_str(), total, guide, g);
  std::printf("wrote %s\n", a.out.c_str());
}

struct EvalArgs {
  std::string codec;
  std::vector<std::string> files;
  std::string coeffs = "5,10,15,30,64", from_frame;
};

void run_eval(const EvalArgs& a) {
  const StrandCodec codec = StrandCodec::load(a.codec);
  const Frame dst = frame_from_name(codec.info().frame);
  const Frame src = a.from_frame.empty() ? dst : frame_from_name(a.from_frame);
  const double mm = mm_per_unit(codec.info().units);
  const std::vector<int> ks = parse_counts(a.coeffs, codec.num_coeffs());
  // Per-hairstyle means, then the mean over hairstyles (as the paper's evaluation scripts).
  std::vector<double> pos(ks.size(), 0.0), cur(ks.size(), 0.0);
  for (const std::string& path : a.files) {
    SanitizeReport rep;
    const Strands s = load_for_codec(path, src, dst, &rep);
    const RowMatrixXf c = codec.encode(s);
    RowMatrixXf roots(Eigen::Index(s.num_strands()), 3);
    for (size_t i = 0; i < s.num_strands(); ++i)
      for (int j = 0; j < 3; ++j) roots(Eigen::Index(i), j) = s.strand(i)[j];
    std::printf("%s: %zu strands\n", path.c_str(), s.num_strands());
    for (size_t j = 0; j < ks.size(); ++j) {
      const Strands r = codec.decode(c.leftCols(ks[j]), roots);
      pos[j] += position_error(s, r);
      cur[j] += curvature_error(s, r);
    }
  }
  const double n = double(a.files.size());
  std::printf("\n%8s  %18s  %22s\n", "coeffs", "position error mm", "curvature error 1/mm");
  for (size_t j = 0; j < ks.size(); ++j)
    std::printf("%8d  %18.6f  %22.6f\n", ks[j], pos[j] / n * mm, cur[j] / n / mm);
}

void run_info(const std::string& path) {
  const StrandCodec codec = StrandCodec::load(path);
  const auto& v = codec.variance_ratio();
  std::printf("%s: perm strand codec (freq-PCA), %d coefficients\n", path.c_str(), codec.num_coeffs());
  std::printf("frame %s, units %s, fitted on %llu strands\n", codec.info().frame.c_str(), codec.info().units.c_str(),
              static_cast<unsigned long long>(codec.info().num_strands_fitted));
  std::printf("guide coefficients [0, %d), residual [%d, %d)\n", std::min(kGuideCoeffs, codec.num_coeffs()),
              kResidualBegin, kMaxCoeffs);
  double cum = 0;
  std::printf("%6s  %14s  %14s\n", "k", "variance ratio", "cumulative");
  for (int k = 0; k < codec.num_coeffs(); ++k) {
    cum += v[size_t(k)];
    if (k < 10 || k + 1 == codec.num_coeffs() || (k + 1) % 16 == 0)
      std::printf("%6d  %14.8f  %14.8f\n", k, v[size_t(k)], cum);
  }
  // Length of the mean strand, a sanity figure for the frame/unit.
  std::vector<float> rel(3 * kStrandSamples);
  const RowMatrixXf none(1, 0);
  codec.decode_relative(none, rel.data());
  Strands mean_strand;
  mean_strand.add_strand(rel.data(), kStrandSamples);
  std::printf("mean strand length %.6g %s\n", strand_length(mean_strand, 0), codec.info().units.c_str());
}

}  // namespace

void register_codec_commands(CLI::App& app) {
  CLI::App* codec = app.add_subcommand("codec", "freq-PCA strand codec: fit, evaluate, describe");
  codec->require_subcommand(1);

  auto fit = std::make_shared<FitArgs>();
  CLI::App* f = codec->add_subcommand("fit", "fit the PCA strand codec to hair files (streamed one file at a time)");
  f->add_option("files", fit->files, "hair files (.data .hair .ply .obj)")->required()->check(CLI::ExistingFile);
  f->add_option("--out,-o", fit->out, "output codec (.safetensors)")->required();
  f->add_option("--coeffs,-k", fit->coeffs, "number of coefficients K (1..64)")->capture_default_str();
  f->add_option("--frame", fit->frame, "frame the codec lives in: blender (m), perm (cm), usc (m)")
      ->capture_default_str();
  f->add_option("--from-frame", fit->from_frame, "frame of the hair files (default: --frame)");
  f->callback([fit] { run_fit(*fit); });

  auto ev = std::make_shared<EvalArgs>();
  CLI::App* e = codec->add_subcommand("eval", "position and curvature error per coefficient count");
  e->add_option("codec", ev->codec, "codec (.safetensors)")->required()->check(CLI::ExistingFile);
  e->add_option("files", ev->files, "hair files")->required()->check(CLI::ExistingFile);
  e->add_option("--coeffs,-k", ev->coeffs, "comma-separated coefficient counts")->capture_default_str();
  e->add_option("--from-frame", ev->from_frame, "frame of the hair files (default: the codec's)");
  e->callback([ev] { run_eval(*ev); });

  auto info_path = std::make_shared<std::string>();
  CLI::App* i = codec->add_subcommand("info", "describe a codec file");
  i->add_option("codec", *info_path, "codec (.safetensors)")->required()->check(CLI::ExistingFile);
  i->callback([info_path] { run_info(*info_path); });
}

}  // namespace perm::cli
