// Train: texture fitting, mirror augmentation, seeds, pairs, datasets' input checks, the codec trainer,
// checkpoints and the progress line. Small styles, few strands, low resolutions.
#include <gtest/gtest.h>
#include <omp.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <memory>
#include <random>

#include "test_util.h"
#include "perm/codec.h"
#include "perm/groom.h"
#include "perm/hair.h"
#include "perm/io.h"
#include "perm/scalp.h"
#include "perm/train/augment.h"
#include "perm/train/codec_train.h"
#include "perm/train/dataset.h"
#include "perm/train/progress.h"
#include "perm/texture_fit.h"

namespace fs = std::filesystem;
using namespace perm;

namespace {

class Train : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    head_ = std::make_unique<Head>(Head::load(std::string(PERM_ASSETS_DIR) + "/head"));
    train::CodecTrainOptions o;
    o.styles = 6, o.strands_per_style = 600;
    codec_ = std::make_unique<StrandCodec>(train::train_codec(*head_, o));
  }
  static void TearDownTestSuite() { head_.reset(), codec_.reset(); }
  static std::unique_ptr<Head> head_;
  static std::unique_ptr<StrandCodec> codec_;

  fs::path temp_dir(const std::string& name) {
    const fs::path p = fs::temp_directory_path() / ("perm_test_train_" + name + "_" + std::to_string(::getpid()));
    fs::remove_all(p);
    fs::create_directories(p);
    return p;
  }
};
std::unique_ptr<Head> Train::head_;
std::unique_ptr<StrandCodec> Train::codec_;

using perm_test::error_of;

}  // namespace

TEST_F(Train, NearestRootPerTexelMatchesBruteForce) {
  std::mt19937 rng(5);
  std::uniform_real_distribution<float> U(0.0f, 1.0f);
  std::vector<float> uv(2 * 300);
  for (float& x : uv) x = U(rng);
  const int R = 40;
  const float radius = 0.03f;
  const std::vector<int32_t> got = nearest_root_per_texel(uv.data(), 300, R, radius);
  for (int p = 0; p < R * R; ++p) {
    const float u = texel_to_uv(p % R, R), v = texel_to_uv(p / R, R);
    float best = radius * radius;
    int arg = -1;
    for (int i = 0; i < 300; ++i) {
      const float d = (uv[2 * i] - u) * (uv[2 * i] - u) + (uv[2 * i + 1] - v) * (uv[2 * i + 1] - v);
      if (d <= best && (arg < 0 || d < best)) best = d, arg = i;
    }
    ASSERT_EQ(got[size_t(p)], arg) << "texel " << p;
  }
}

TEST_F(Train, TextureFitLowersThePositionError) {
  const groom::Environment env = groom::head_environment(*head_);
  const Strands s = train::groom_strands(*head_, env, groom::sample_style(train::held_out_seed(3)), 1500);
  TextureFitOptions o;
  o.resolution = 32;  // coarse: many strands share a texel, so the initial codes are a poor compromise
  o.iterations = 40;
  int calls = 0;
  const TextureFit f = fit_texture(s, *head_, *codec_, o, [&](int, const GeoLoss&) { return ++calls > 0; });
  EXPECT_EQ(calls, 40);
  EXPECT_LT(f.loss_final.total(), f.loss_initial.total());
  EXPECT_LT(f.position_error_final, f.position_error_initial)
      << "position error " << f.position_error_initial << " -> " << f.position_error_final;
  EXPECT_GT(f.refined_texels, 100u);
  EXPECT_LT(f.refined_texels, s.num_strands());  // collisions exist
}

TEST_F(Train, TextureFitRecoversAKnownTexture) {
  // Strands decoded from a known texture at its own texel roots: the fit must map every root back to its
  // texel, rebuild the mask and keep the codes (the refinement starts at the optimum and stays there).
  const int R = 32;
  const train::GroomTextureSource src(*head_, *codec_, R);
  const GeometryTexture known = src.texture(7);
  const TexelRoots texels = texel_roots(*head_, R);
  const int K = codec_->num_coeffs();
  std::vector<int32_t> used;
  for (int32_t p = 0; p < R * R; ++p)
    if (known.mask[size_t(p)]) used.push_back(p);
  ASSERT_GT(used.size(), 300u);
  RowMatrixXf codes(Eigen::Index(used.size()), K), pos(Eigen::Index(used.size()), 3);
  for (size_t j = 0; j < used.size(); ++j) {
    for (int k = 0; k < K; ++k) codes(Eigen::Index(j), k) = known.at(k, used[j] / R, used[j] % R);
    for (int d = 0; d < 3; ++d) pos(Eigen::Index(j), d) = texels.roots.positions[3 * size_t(used[j]) + d];
  }
  const Strands strands = codec_->decode(codes, pos);
  TextureFitOptions o;
  o.resolution = R;
  o.iterations = 50;
  const TextureFit f = fit_texture(strands, *head_, *codec_, o);
  EXPECT_LT(f.position_error_final, 1e-4) << "metres";
  EXPECT_EQ(f.texture.mask, known.mask);
  EXPECT_EQ(f.refined_texels, used.size());
  for (size_t j = 0; j < used.size(); ++j) ASSERT_EQ(f.root_texels[j], used[j]) << "root " << j;
  float worst = 0;
  for (size_t i = 0; i < known.coeffs.size(); ++i) worst = std::max(worst, std::fabs(f.texture.coeffs[i] - known.coeffs[i]));
  EXPECT_LT(worst, 1e-3f) << "largest coefficient difference (metres)";
}

TEST_F(Train, TextureFitRejectsBadInput) {
  Strands s;
  EXPECT_NE(error_of([&] { fit_texture(s, *head_, *codec_); }).find("no strands"), std::string::npos);
  const float pts[9] = {0, 0, 0.1f, 0, 0, 0.2f, 0, 0, 0.3f};
  s.add_strand(pts, 3);
  EXPECT_NE(error_of([&] { fit_texture(s, *head_, *codec_); }).find("100 points"), std::string::npos);
  TextureFitOptions o;
  o.resolution = 1;
  EXPECT_NE(error_of([&] { fit_texture(s, *head_, *codec_, o); }).find("resolution"), std::string::npos);
}

TEST_F(Train, MirrorTwiceIsTheIdentity) {
  const groom::Environment env = groom::head_environment(*head_);
  const Strands s = train::groom_strands(*head_, env, groom::sample_style(2), 200);
  EXPECT_TRUE(train::mirror_strands(train::mirror_strands(s)) == s);
  const Strands m = train::mirror_strands(s);
  EXPECT_EQ(m.points[0], -s.points[0]);
  EXPECT_EQ(m.points[1], s.points[1]);

  const int R = 32;
  const train::GroomTextureSource src(*head_, *codec_, R);
  const GeometryTexture t = src.texture(4);
  const ScalpBounds& b = head_->scalp_bounds();
  EXPECT_NEAR(b.u_min + b.u_max, 1.0f, 1e-5f) << "our head's scalp bounds are symmetric";
  const GeometryTexture once = train::mirror_texture(t, *codec_, b);
  const GeometryTexture twice = train::mirror_texture(once, *codec_, b);
  ASSERT_EQ(twice.mask, t.mask);
  float scale = 0, worst = 0;
  for (size_t i = 0; i < t.coeffs.size(); ++i)
    scale = std::max(scale, std::fabs(t.coeffs[i])), worst = std::max(worst, std::fabs(twice.coeffs[i] - t.coeffs[i]));
  EXPECT_LT(worst, 1e-4f * scale) << "codec fitted with mirrors: the mirror map is an involution";
  // Once: the column flips and the strand at each texel is the mirrored strand.
  for (int row = 0; row < R; ++row)
    for (int col = 0; col < R; ++col) ASSERT_EQ(once.mask[size_t(row) * R + col], t.mask[size_t(row) * R + (R - 1 - col)]);
  RowMatrixXf a(1, codec_->num_coeffs()), bb(1, codec_->num_coeffs()), zero = RowMatrixXf::Zero(1, 3);
  for (int row = 8; row < R; row += 5)
    for (int col = 3; col < R; col += 7) {
      if (!t.mask[size_t(row) * R + col]) continue;
      for (int k = 0; k < codec_->num_coeffs(); ++k) a(0, k) = t.at(k, row, col), bb(0, k) = once.at(k, row, R - 1 - col);
      Strands sa = codec_->decode(a, zero), sb = codec_->decode(bb, zero);
      EXPECT_LT(position_error(train::mirror_strands(sa), sb), 2e-4) << "texel " << row << "," << col;
    }
}

TEST_F(Train, MirrorTextureHandlesAsymmetricBounds) {
  // The official bounds (u_min + u_max = 0.9888): output columns whose source leaves the box are bald.
  const int R = 64;
  GeometryTexture t;
  t.channels = 1, t.height = 2, t.width = R;
  t.coeffs.assign(2 * R, 0.0f);
  t.mask.assign(2 * R, 1);
  const ScalpBounds official;
  const GeometryTexture m = train::mirror_texture(t, codec_->truncate(1), official);
  // u(j) = 0.187 + 0.6148 j/63; source 1 - u(j) > u_max only for small j; the shift is ~1.15 texels at R = 64.
  EXPECT_EQ(m.mask[0], 0);
  EXPECT_EQ(m.mask[size_t(R - 1)], 1);
}

TEST_F(Train, HeldOutSeedsAreDisjointFromTraining) {
  for (uint64_t i : {uint64_t(0), uint64_t(1), uint64_t(999), uint64_t(123456789), train::kHeldOutSeedBase - 1}) {
    EXPECT_FALSE(train::is_held_out_seed(train::training_seed(i)));
    EXPECT_TRUE(train::is_held_out_seed(train::held_out_seed(i)));
    EXPECT_NE(train::training_seed(i), train::held_out_seed(0));
  }
  EXPECT_THROW(train::training_seed(train::kHeldOutSeedBase), std::out_of_range);
  train::CodecTrainOptions o;
  o.styles = 2, o.first_index = train::kHeldOutSeedBase - 1;
  EXPECT_THROW(train::train_codec(*head_, o), std::out_of_range);
  const train::GroomTextureSource held(*head_, *codec_, 8, true), tr(*head_, *codec_, 8, false);
  EXPECT_TRUE(train::is_held_out_seed(held.seed(0)));
  EXPECT_FALSE(train::is_held_out_seed(tr.seed(5)));
}

TEST_F(Train, PairsShareWhatTheyMust) {
  for (uint64_t seed : {3u, 17u, 40u}) {
    const train::GroomPair p = train::groom_pair(seed);
    EXPECT_EQ(std::memcmp(&p.base.global, &p.other_curls.global, sizeof(groom::GlobalParams)), 0) << "seed " << seed;
    EXPECT_EQ(p.base.seed, p.other_curls.seed);
    EXPECT_EQ(std::memcmp(&p.base.local, &p.other_haircut.local, sizeof(groom::LocalParams)), 0) << "seed " << seed;
    EXPECT_NE(std::memcmp(&p.base.local, &p.other_curls.local, sizeof(groom::LocalParams)), 0);
    EXPECT_NE(std::memcmp(&p.base.global, &p.other_haircut.global, sizeof(groom::GlobalParams)), 0);
  }
}

TEST_F(Train, BadInputsFailFastWithClearMessages) {
  const fs::path empty = temp_dir("empty");
  EXPECT_NE(error_of([&] { train::list_hair_files(empty.string()); }).find("holds no hair file"), std::string::npos);
  EXPECT_NE(error_of([&] { train::list_hair_files((empty / "nope").string()); }).find("no such directory"),
            std::string::npos);
  // A folder with one good and one unreadable file: fails naming the bad file, before any cache is written.
  const fs::path dir = temp_dir("bad");
  const groom::Environment env = groom::head_environment(*head_);
  write_hair((dir / "a_good.data").string(), train::groom_strands(*head_, env, groom::sample_style(1), 50));
  { std::ofstream((dir / "b_bad.data").string(), std::ios::binary) << "garbage!"; }
  const fs::path cache = dir / "cache";
  const std::string e = error_of([&] { train::fit_hair_folder(dir.string(), cache.string(), *head_, *codec_); });
  EXPECT_NE(e.find("b_bad.data"), std::string::npos) << e;
  EXPECT_FALSE(fs::exists(cache)) << "nothing may be written before every file has been checked";
  // Codecs that do not match.
  EXPECT_NE(error_of([&] { train::check_training_codec(codec_->truncate(10), 64); }).find("at least 64"), std::string::npos);
  CodecInfo cm;
  cm.frame = "perm", cm.units = "cm";
  const StrandCodec foreign(codec_->mean_shape(), codec_->blend_shapes(), codec_->variance_ratio(), cm);
  EXPECT_NE(error_of([&] { train::check_training_codec(foreign, 1); }).find("frame 'perm'"), std::string::npos);
  EXPECT_NE(error_of([&] { train::GroomTextureSource(*head_, foreign, 8); }).find("frame"), std::string::npos);
  fs::remove_all(empty), fs::remove_all(dir);
}

TEST_F(Train, HairFolderFitsAndCaches) {
  const fs::path dir = temp_dir("folder");
  const groom::Environment env = groom::head_environment(*head_);
  write_hair((dir / "one.ply").string(), train::groom_strands(*head_, env, groom::sample_style(9), 300));
  train::HairFolderOptions o;
  o.mirror = true;
  o.fit.resolution = 16, o.fit.iterations = 5;
  const fs::path cache = dir / "cache";
  EXPECT_EQ(train::fit_hair_folder(dir.string(), cache.string(), *head_, *codec_, o), 2u);
  EXPECT_EQ(train::fit_hair_folder(dir.string(), cache.string(), *head_, *codec_, o), 0u) << "cached";
  EXPECT_EQ(train::list_texture_files(cache.string()).size(), 2u);
  fs::remove_all(dir);
}

TEST_F(Train, TexturePoolIsResumable) {
  const fs::path dir = temp_dir("pool");
  const train::GroomTextureSource src(*head_, *codec_, 12);
  EXPECT_EQ(train::build_texture_pool(dir.string(), src, 0, 3), 3u);
  EXPECT_EQ(train::build_texture_pool(dir.string(), src, 0, 3), 0u);
  fs::remove(dir / "texture_1.safetensors");
  EXPECT_EQ(train::build_texture_pool(dir.string(), src, 0, 3), 1u);
  std::map<std::string, std::string> meta;
  read_texture((dir / "texture_2.safetensors").string(), &meta);
  EXPECT_EQ(meta["seed"], "2");
  EXPECT_EQ(meta["groom_engine"], std::to_string(groom::kEngineVersion));
  // A texture grown by another version of the groom engine (or one that does not say) is rebuilt.
  const std::string p0 = (dir / "texture_0.safetensors").string();
  meta.clear();
  const GeometryTexture t0 = read_texture(p0, &meta);
  meta["groom_engine"] = std::to_string(groom::kEngineVersion - 1);
  write_texture(p0, t0, meta);
  meta.erase("groom_engine");
  write_texture((dir / "texture_2.safetensors").string(), t0, meta);
  EXPECT_EQ(train::build_texture_pool(dir.string(), src, 0, 3), 2u);
  meta.clear();
  read_texture(p0, &meta);
  EXPECT_EQ(meta["groom_engine"], std::to_string(groom::kEngineVersion));
  fs::remove_all(dir);
}

TEST_F(Train, CodecTrainerIsDeterministic) {
  train::CodecTrainOptions o;
  o.styles = 3, o.strands_per_style = 300, o.first_index = 20, o.coeffs = 16;
  const int threads = omp_get_max_threads();
  omp_set_num_threads(1);
  const StrandCodec a = train::train_codec(*head_, o);
  omp_set_num_threads(std::max(2, threads));
  const StrandCodec b = train::train_codec(*head_, o);
  omp_set_num_threads(threads);
  EXPECT_EQ(a.blend_shapes(), b.blend_shapes());
  EXPECT_EQ(a.mean_shape(), b.mean_shape());
  o.first_index = 30;
  EXPECT_NE(train::train_codec(*head_, o).blend_shapes(), a.blend_shapes());
  // The evaluation runs on held-out styles and more coefficients help.
  const train::CodecEval ev = train::eval_codec(a, *head_, {4, 16}, 2, 300);
  EXPECT_EQ(ev.styles, 2u);
  EXPECT_LT(ev.position_error[1], ev.position_error[0]);
}

TEST_F(Train, CheckpointsRoundTripAndResumeFromTheNewest) {
  const fs::path dir = temp_dir("ckpt");
  for (uint64_t step : {10u, 200u, 30u}) {
    train::Checkpoint c;
    c.step = step;
    c.tensors["w"] = Tensor::from(std::vector<float>{1.0f, float(step)}, {2});
    c.state_json = "{\"lr\": 0.002}";
    train::write_checkpoint(train::checkpoint_path(dir.string(), "g", step), c);
  }
  const std::string latest = train::latest_checkpoint(dir.string(), "g");
  EXPECT_EQ(fs::path(latest).filename().string(), "g_00000200.safetensors");
  const train::Checkpoint r = train::read_checkpoint(latest);
  EXPECT_EQ(r.step, 200u);
  EXPECT_EQ(r.state_json, "{\"lr\": 0.002}");
  EXPECT_EQ(r.tensors.at("w").as<float>()[1], 200.0f);
  train::prune_checkpoints(dir.string(), "g", 1);
  EXPECT_FALSE(fs::exists(train::checkpoint_path(dir.string(), "g", 10)));
  EXPECT_TRUE(fs::exists(latest));
  EXPECT_EQ(train::latest_checkpoint(dir.string(), "d"), "");
  write_texture((dir / "t.safetensors").string(), train::GroomTextureSource(*head_, *codec_, 4).texture(0));
  EXPECT_NE(error_of([&] { train::read_checkpoint((dir / "t.safetensors").string()); }).find("not a Perm checkpoint"),
            std::string::npos);
  fs::remove_all(dir);
}

TEST_F(Train, ProgressLineAndContactSheet) {
  train::ProgressLine line(10, "img");
  const std::string s = line.format(5, {{"loss", 0.25}}, 20.0);
  EXPECT_NE(s.find("step 5/10"), std::string::npos) << s;
  EXPECT_NE(s.find("loss 0.25"), std::string::npos) << s;
  EXPECT_NE(s.find("img/s"), std::string::npos) << s;
  EXPECT_NE(s.find("ETA"), std::string::npos) << s;
  EXPECT_EQ(train::ProgressLine::format_duration(185), "3m05s");
  const GeometryTexture t = train::GroomTextureSource(*head_, *codec_, 16).texture(1);
  const Image img = train::texture_contact_sheet({t, t}, {0, 1}, 32);
  EXPECT_EQ(img.width, 3 * 32 + 4 * 2);
  EXPECT_EQ(img.height, 2 * 32 + 3 * 2);
  EXPECT_THROW(train::texture_contact_sheet({t}, {99}, 32), std::invalid_argument);
}

TEST_F(Train, TextureDatasetChecksThePoolUpFrontAndMirrorsOnDemand) {
  const fs::path dir = temp_dir("dataset");
  const train::GroomTextureSource src(*head_, *codec_, 12);
  train::build_texture_pool(dir.string(), src, 0, 3);
  const train::TextureDataset ds(dir.string(), *codec_, head_->scalp_bounds(), 12);
  ASSERT_EQ(ds.size(), 3u);
  const GeometryTexture t = ds.get(1), m = ds.get(1, true);
  EXPECT_EQ(m.mask, train::mirror_texture(t, *codec_, head_->scalp_bounds()).mask);
  EXPECT_EQ(ds.batch(7, 3, 5), ds.batch(7, 3, 5));
  EXPECT_NE(ds.batch(7, 3, 8), ds.batch(7, 4, 8));
  for (size_t i : ds.batch(1, 2, 16)) EXPECT_LT(i, 3u);
  EXPECT_NE(error_of([&] { train::TextureDataset(dir.string(), *codec_, head_->scalp_bounds(), 16); }).find("[C, 16, 16]"),
            std::string::npos);
  train::CodecTrainOptions o;
  o.styles = 2, o.strands_per_style = 200, o.first_index = 50;
  const StrandCodec other = train::train_codec(*head_, o);
  EXPECT_NE(error_of([&] { train::TextureDataset(dir.string(), other, head_->scalp_bounds(), 12); }).find("not with this codec"),
            std::string::npos);
  // A pool made with another codec is rebuilt, not reused.
  const train::GroomTextureSource src2(*head_, other, 12);
  EXPECT_EQ(train::build_texture_pool(dir.string(), src2, 0, 3), 3u);
  fs::remove_all(dir);
}
