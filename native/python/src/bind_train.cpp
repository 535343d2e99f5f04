// Bindings for perm/train/*.h: texture fitting, mirror augmentation, datasets, the codec trainer,
// checkpoints and contact sheets. Textures cross as (coeffs float32 (K, R, R), mask uint8 (R, R)).
#include <memory>

#include "bindings.h"
#include "perm/codec.h"
#include "perm/io.h"
#include "perm/scalp.h"
#include "perm/train/augment.h"
#include "perm/train/codec_train.h"
#include "perm/train/dataset.h"
#include "perm/train/progress.h"
#include "perm/texture_fit.h"

namespace perm::py {
namespace {

GeometryTexture texture_from_numpy(pyb::handle coeffs, pyb::handle mask) {
  auto c = pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast>::ensure(coeffs);
  auto k = pyb::array_t<uint8_t, pyb::array::c_style | pyb::array::forcecast>::ensure(mask);
  if (!c || c.ndim() != 3) throw pyb::value_error("coeffs: expected a float array (K, H, W)");
  if (!k || k.ndim() != 2 || k.shape(0) != c.shape(1) || k.shape(1) != c.shape(2))
    throw pyb::value_error("mask: expected a uint8 array (H, W) matching coeffs");
  GeometryTexture t;
  t.channels = int(c.shape(0)), t.height = int(c.shape(1)), t.width = int(c.shape(2));
  t.coeffs.assign(c.data(), c.data() + c.size());
  t.mask.assign(k.data(), k.data() + k.size());
  return t;
}

pyb::tuple texture_to_numpy(GeometryTexture&& t) {
  const pyb::ssize_t C = t.channels, H = t.height, W = t.width;
  return pyb::make_tuple(to_numpy(std::move(t.coeffs), {C, H, W}), to_numpy(std::move(t.mask), {H, W}));
}

pyb::dict eval_to_dict(const train::CodecEval& e) {
  pyb::dict d;
  d["coeffs"] = e.coeffs;
  d["position_error"] = e.position_error;
  d["curvature_error"] = e.curvature_error;
  d["styles"] = e.styles;
  d["strands"] = e.strands;
  return d;
}

// A TextureDataset that owns its codec (the C++ class keeps a pointer).
struct PyTextureDataset {
  StrandCodec codec;
  std::unique_ptr<train::TextureDataset> ds;
};

}  // namespace

void bind_train(pyb::module_& m) {
  pyb::class_<PyTextureDataset, std::shared_ptr<PyTextureDataset>>(m, "TextureDataset", PERM_DOC(train, TextureDataset))
      .def(pyb::init([](const std::string& dir, const StrandCodec& codec, const Head& head, int resolution) {
             auto d = std::make_shared<PyTextureDataset>();
             d->codec = codec;
             d->ds = std::make_unique<train::TextureDataset>(dir, d->codec, head.scalp_bounds(), resolution);
             return d;
           }),
           pyb::arg("dir"), pyb::arg("codec"), pyb::arg("head"), pyb::arg("resolution") = 256)
      .def("__len__", [](const PyTextureDataset& d) { return d.ds->size(); })
      .def("file", [](const PyTextureDataset& d, size_t i) { return d.ds->file(i); }, pyb::arg("i"))
      .def("get", [](const PyTextureDataset& d, size_t i, bool mirror) {
             GeometryTexture t;
             {
               pyb::gil_scoped_release rel;
               t = d.ds->get(i, mirror);
             }
             return texture_to_numpy(std::move(t));
           }, pyb::arg("i"), pyb::arg("mirror") = false)
      .def("batch", [](const PyTextureDataset& d, uint64_t seed, uint64_t step, size_t n) { return d.ds->batch(seed, step, n); },
           pyb::arg("seed"), pyb::arg("step"), pyb::arg("batch_size"));

  m.attr("HELD_OUT_SEED_BASE") = train::kHeldOutSeedBase;
  m.def("training_seed", &train::training_seed, pyb::arg("index"), PERM_DOC(train, training_seed));
  m.def("held_out_seed", &train::held_out_seed, pyb::arg("index"), PERM_DOC(train, held_out_seed));
  m.def("is_held_out_seed", &train::is_held_out_seed, pyb::arg("seed"));
  m.def("groom_pair", [](uint64_t seed) {
    const train::GroomPair p = train::groom_pair(seed);
    return pyb::make_tuple(groom::to_json(p.base), groom::to_json(p.other_curls), groom::to_json(p.other_haircut));
  }, pyb::arg("seed"), PERM_DOC(train, groom_pair));

  m.def(
      "fit_texture",
      [](const Strands& strands, const Head& head, const StrandCodec& codec, int resolution, int iterations,
         float learning_rate, float mask_radius) {
        TextureFitOptions o;
        o.resolution = resolution, o.iterations = iterations, o.learning_rate = learning_rate;
        o.mask_radius = mask_radius;
        TextureFit f;
        {
          pyb::gil_scoped_release rel;
          f = fit_texture(strands, head, codec, o);
        }
        pyb::dict d;
        const auto n = pyb::ssize_t(f.root_texels.size());
        auto tex = texture_to_numpy(std::move(f.texture));
        d["coeffs"] = tex[0];
        d["mask"] = tex[1];
        d["roots_uvw"] = to_numpy(std::move(f.roots_uvw), {n, 3});
        d["root_texels"] = to_numpy(std::move(f.root_texels), {n});
        d["refined_texels"] = f.refined_texels;
        d["position_error_initial"] = f.position_error_initial;
        d["position_error_final"] = f.position_error_final;
        d["loss_initial"] = f.loss_initial.total();
        d["loss_final"] = f.loss_final.total();
        d["seconds"] = f.seconds;
        return d;
      },
      pyb::arg("strands"), pyb::arg("head"), pyb::arg("codec"), pyb::arg("resolution") = 256,
      pyb::arg("iterations") = 500, pyb::arg("learning_rate") = 1e-5f, pyb::arg("mask_radius") = 0.01f,
      PERM_DOC(perm, fit_texture));

  m.def("mirror_strands", &train::mirror_strands, pyb::arg("strands"), PERM_DOC(train, mirror_strands));
  m.def(
      "mirror_texture",
      [](pyb::handle coeffs, pyb::handle mask, const StrandCodec& codec, const Head& head) {
        GeometryTexture t = texture_from_numpy(coeffs, mask);
        GeometryTexture out;
        {
          pyb::gil_scoped_release rel;
          out = train::mirror_texture(t, codec, head.scalp_bounds());
        }
        return texture_to_numpy(std::move(out));
      },
      pyb::arg("coeffs"), pyb::arg("mask"), pyb::arg("codec"), pyb::arg("head"),
      PERM_DOC(train, mirror_texture));

  m.def(
      "train_codec",
      [](const Head& head, size_t styles, size_t strands_per_style, uint64_t first_index, bool mirror, int coeffs) {
        train::CodecTrainOptions o;
        o.styles = styles, o.strands_per_style = strands_per_style, o.first_index = first_index;
        o.mirror = mirror, o.coeffs = coeffs;
        pyb::gil_scoped_release rel;
        return train::train_codec(head, o);
      },
      pyb::arg("head"), pyb::arg("styles") = 512, pyb::arg("strands_per_style") = 2000, pyb::arg("first_index") = 0,
      pyb::arg("mirror") = true, pyb::arg("coeffs") = 64,
      PERM_DOC(train, train_codec));
  m.def(
      "eval_codec",
      [](const StrandCodec& codec, const Head& head, std::vector<int> coeffs, size_t styles, size_t strands) {
        train::CodecEval e;
        {
          pyb::gil_scoped_release rel;
          e = train::eval_codec(codec, head, coeffs, styles, strands);
        }
        return eval_to_dict(e);
      },
      pyb::arg("codec"), pyb::arg("head"), pyb::arg("coeffs") = std::vector<int>{10, 64}, pyb::arg("styles") = 32,
      pyb::arg("strands_per_style") = 2000,
      PERM_DOC(train, eval_codec));

  m.def("list_hair_files", &train::list_hair_files, pyb::arg("dir"),
        PERM_DOC(train, list_hair_files));
  m.def(
      "load_training_strands",
      [](const std::string& path, const std::string& frame) {
        pyb::gil_scoped_release rel;
        return train::load_training_strands(path, frame_from_name(frame));
      },
      pyb::arg("path"), pyb::arg("frame") = "blender",
      PERM_DOC(train, load_training_strands));
  m.def("check_training_codec", &train::check_training_codec, pyb::arg("codec"), pyb::arg("min_coeffs") = 64,
        pyb::arg("what") = "codec", PERM_DOC(train, check_training_codec));
  m.def(
      "fit_hair_folder",
      [](const std::string& dir, const std::string& cache, const Head& head, const StrandCodec& codec,
         const std::string& frame, bool mirror, int iterations, int resolution) {
        train::HairFolderOptions o;
        o.frame = frame_from_name(frame), o.mirror = mirror;
        o.fit.iterations = iterations, o.fit.resolution = resolution;
        pyb::gil_scoped_release rel;
        return train::fit_hair_folder(dir, cache, head, codec, o);
      },
      pyb::arg("dir"), pyb::arg("cache_dir"), pyb::arg("head"), pyb::arg("codec"), pyb::arg("frame") = "blender",
      pyb::arg("mirror") = false, pyb::arg("iterations") = 500, pyb::arg("resolution") = 256,
      PERM_DOC(train, fit_hair_folder));
  m.def(
      "build_texture_pool",
      [](const std::string& dir, const Head& head, const StrandCodec& codec, uint64_t first, uint64_t count,
         int resolution, bool held_out) {
        pyb::gil_scoped_release rel;
        const train::GroomTextureSource src(head, codec, resolution, held_out);
        return train::build_texture_pool(dir, src, first, count);
      },
      pyb::arg("dir"), pyb::arg("head"), pyb::arg("codec"), pyb::arg("first") = 0, pyb::arg("count") = 16,
      pyb::arg("resolution") = 256, pyb::arg("held_out") = false,
      PERM_DOC(train, build_texture_pool));
  m.def("list_texture_files", &train::list_texture_files, pyb::arg("dir"));

  m.def(
      "texture_contact_sheet",
      [](pyb::list textures, std::vector<int> channels, int tile) {
        std::vector<GeometryTexture> ts;
        for (auto item : textures) {
          auto tup = item.cast<pyb::tuple>();
          if (tup.size() < 2) throw pyb::value_error("textures: expected (coeffs, mask) pairs");
          ts.push_back(texture_from_numpy(tup[0], tup[1]));
        }
        Image img = train::texture_contact_sheet(ts, channels, tile);
        const pyb::ssize_t H = img.height, W = img.width;
        return to_numpy(std::move(img.pixels), {H, W, 3});
      },
      pyb::arg("textures"), pyb::arg("channels") = std::vector<int>{0, 1, 2}, pyb::arg("tile") = 128,
      PERM_DOC(train, texture_contact_sheet));

  m.def(
      "write_checkpoint",
      [](const std::string& path, uint64_t step, pyb::dict tensors, const std::string& state_json) {
        train::Checkpoint c;
        c.step = step, c.state_json = state_json;
        for (auto [k, v] : tensors) {
          auto a = pyb::array_t<float, pyb::array::c_style | pyb::array::forcecast>::ensure(v);
          if (!a) throw pyb::type_error("tensors: values must be float arrays");
          std::vector<int64_t> shape(a.shape(), a.shape() + a.ndim());
          c.tensors[k.cast<std::string>()] = Tensor::from(std::vector<float>(a.data(), a.data() + a.size()), shape);
        }
        train::write_checkpoint(path, c);
      },
      pyb::arg("path"), pyb::arg("step"), pyb::arg("tensors"), pyb::arg("state_json") = "{}",
      PERM_DOC(train, write_checkpoint));
  m.def(
      "read_checkpoint",
      [](const std::string& path) {
        train::Checkpoint c = train::read_checkpoint(path);
        pyb::dict d;
        for (auto& [k, t] : c.tensors) {
          if (t.dtype != DType::F32) continue;
          std::vector<pyb::ssize_t> shape(t.shape.begin(), t.shape.end());
          d[pyb::str(k)] = to_numpy(t.as<float>(k), shape);
        }
        return pyb::make_tuple(c.step, d, c.state_json);
      },
      pyb::arg("path"), PERM_DOC(train, read_checkpoint));
  m.def("latest_checkpoint", &train::latest_checkpoint, pyb::arg("dir"), pyb::arg("prefix"),
        PERM_DOC(train, latest_checkpoint));
  m.def("checkpoint_path", &train::checkpoint_path, pyb::arg("dir"), pyb::arg("prefix"), pyb::arg("step"));
}

}  // namespace perm::py
