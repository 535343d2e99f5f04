// `perm texture fit | mirror | sheet`, `perm train codec | pool | hair-folder`, `perm eval-codec`: the data
// side of training (PERM_REFERENCE §5.7, §8) and the codec trainer.
#include <cstdio>
#include <memory>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include "perm/file.h"
#include "perm/assets.h"
#include "commands.h"
#include "perm/codec.h"
#include "perm/image.h"
#include "perm/io.h"
#include "perm/scalp.h"
#include "perm/texture.h"
#include "perm/train/augment.h"
#include "perm/train/codec_train.h"
#include "perm/train/dataset.h"
#include "perm/train/progress.h"
#include "perm/texture_fit.h"

namespace perm::cli {
namespace {


std::vector<int> parse_int_list(const std::string& list, const std::string& option, int lo, int hi) {
  std::vector<int> out;
  std::stringstream ss(list);
  std::string item;
  while (std::getline(ss, item, ',')) {
    size_t used = 0;
    int v = 0;
    try {
      v = std::stoi(item, &used);
    } catch (const std::exception&) {
      used = 0;
    }
    if (used == 0 || used != item.size() || v < lo || v > hi)
      throw std::invalid_argument(option + ": '" + item + "' is not an integer in [" + std::to_string(lo) + ", " +
                                  std::to_string(hi) + "]");
    out.push_back(v);
  }
  if (out.empty()) throw std::invalid_argument(option + ": empty list");
  return out;
}

void print_codec_eval(const train::CodecEval& ev) {
  std::printf("held-out: %zu styles, %zu strands\n", ev.styles, ev.strands);
  std::printf("%8s  %18s  %22s\n", "coeffs", "position error mm", "curvature error 1/mm");
  for (size_t j = 0; j < ev.coeffs.size(); ++j)
    std::printf("%8d  %18.4f  %22.5f\n", ev.coeffs[j], 1e3 * ev.position_error[j], 1e-3 * ev.curvature_error[j]);
}

train::ItemCallback progress_callback(std::shared_ptr<train::ProgressLine> line) {
  return [line](size_t done, size_t, const std::string&) { line->print(done, {}, double(done)); };
}

}  // namespace

void register_train_commands(CLI::App& app) {
  // ---- perm texture ---------------------------------------------------------------------------------
  CLI::App* texture = app.add_subcommand("texture", "geometry textures: fit to a hair file, mirror, contact sheet");
  texture->require_subcommand(1);
  {
    struct Opts {
      std::string hair, codec, out, from_frame = "blender", head = default_head_dir(), sheet;
      TextureFitOptions fit;
      bool mirror = false;
    };
    auto o = std::make_shared<Opts>();
    CLI::App* c = texture->add_subcommand("fit", "fit a 64-channel geometry texture to a hair file (nearest root + Adam)");
    c->add_option("hair", o->hair, "hair file (.data .hair .ply .obj)")->required()->check(CLI::ExistingFile);
    c->add_option("--codec", o->codec, "strand codec (.safetensors, our frame)")->required()->check(CLI::ExistingFile);
    c->add_option("--out,-o", o->out, "output texture (.safetensors)")->required();
    c->add_option("--from-frame", o->from_frame, "frame of the hair file: blender | perm | usc")->capture_default_str();
    c->add_option("--resolution", o->fit.resolution, "texture resolution R")->capture_default_str();
    c->add_option("--iterations", o->fit.iterations, "Adam steps")->capture_default_str();
    c->add_option("--lr", o->fit.learning_rate, "Adam step (metres; the official 0.001 cm)")->capture_default_str();
    c->add_option("--mask-radius", o->fit.mask_radius, "mask radius in normalised uv")->capture_default_str();
    c->add_option("--loss-scale", o->fit.loss_scale,
                  "scale of the strands inside L_geo (0 = to centimetres, as the official fit; larger = more weight "
                  "on position)")->capture_default_str();
    c->add_flag("--mirror", o->mirror, "fit the x-mirrored hairstyle instead");
    c->add_option("--sheet", o->sheet, "also write a contact sheet PNG (channels 0, 1, 2, 10 and the mask)");
    c->add_option("--head", o->head, "head directory")->capture_default_str();
    c->callback([o] {
      const StrandCodec codec = StrandCodec::load(o->codec);
      train::check_training_codec(codec, 1, o->codec);
      check_writable(o->out);
      const Head head = Head::load(o->head);
      SanitizeReport rep;
      Strands s = train::load_training_strands(o->hair, frame_from_name(o->from_frame), &rep);
      if (o->mirror) s = train::mirror_strands(s);
      std::printf("%s: %zu strands%s%s\n", o->hair.c_str(), s.num_strands(), rep.dropped() ? ", " : "",
                  rep.dropped() ? rep.summary().c_str() : "");
      auto line = std::make_shared<train::ProgressLine>(uint64_t(o->fit.iterations), "steps");
      const TextureFit fit = fit_texture(s, head, codec, o->fit, [line](int step, const GeoLoss& l) {
        line->print(uint64_t(step), {{"L_geo", l.total()}, {"pos_mm", 1e3 * l.pos}}, double(step));
        return true;
      });
      size_t masked = 0;
      for (uint8_t m : fit.texture.mask) masked += m;
      write_texture(o->out, fit.texture,
                    {{"source", o->hair}, {"frame", "blender"}, {"units", "m"},
                     {"position_error_initial", std::to_string(fit.position_error_initial)},
                     {"position_error_final", std::to_string(fit.position_error_final)}});
      std::printf("texture %dx%dx%d: %zu hair texels, %zu refined (roots' nearest texels)\n", fit.texture.channels,
                  fit.texture.height, fit.texture.width, masked, fit.refined_texels);
      std::printf("position error %.4f mm -> %.4f mm; L_geo %.6f -> %.6f; %.2f s\n", 1e3 * fit.position_error_initial,
                  1e3 * fit.position_error_final, fit.loss_initial.total(), fit.loss_final.total(), fit.seconds);
      if (!o->sheet.empty()) {
        std::vector<int> ch{0, 1, 2};
        if (fit.texture.channels > 10) ch.push_back(10);
        write_png(o->sheet, train::texture_contact_sheet({fit.texture}, ch, 256));
      }
      std::printf("wrote %s%s%s\n", o->out.c_str(), o->sheet.empty() ? "" : " and ", o->sheet.c_str());
    });
  }
  {
    struct Opts {
      std::string in, codec, out, head = default_head_dir();
    };
    auto o = std::make_shared<Opts>();
    CLI::App* c = texture->add_subcommand("mirror", "mirror a geometry texture through x = 0 (u -> 1 - u)");
    c->add_option("texture", o->in, "input texture (.safetensors)")->required()->check(CLI::ExistingFile);
    c->add_option("--codec", o->codec, "the codec the texture was made with")->required()->check(CLI::ExistingFile);
    c->add_option("--out,-o", o->out, "output texture")->required();
    c->add_option("--head", o->head, "head directory (its scalp bounds)")->capture_default_str();
    c->callback([o] {
      const StrandCodec codec = StrandCodec::load(o->codec);
      std::map<std::string, std::string> meta;
      const GeometryTexture t = read_texture(o->in, &meta);
      const Head head = Head::load(o->head);
      meta["mirrored"] = meta["mirrored"] == "1" ? "0" : "1";
      write_texture(o->out, train::mirror_texture(t, codec, head.scalp_bounds()), meta);
      std::printf("wrote %s\n", o->out.c_str());
    });
  }
  {
    struct Opts {
      std::vector<std::string> textures;
      std::string out, channels = "0,1,2";
      int tile = 128;
    };
    auto o = std::make_shared<Opts>();
    CLI::App* c = texture->add_subcommand("sheet", "contact sheet PNG of textures (a few channels and the mask)");
    c->add_option("textures", o->textures, "texture files")->required()->check(CLI::ExistingFile);
    c->add_option("--out,-o", o->out, "output PNG")->required();
    c->add_option("--channels", o->channels, "comma-separated channels")->capture_default_str();
    c->add_option("--tile", o->tile, "tile size in pixels")->capture_default_str();
    c->callback([o] {
      const std::vector<int> ch = parse_int_list(o->channels, "--channels", 0, kMaxCoeffs - 1);
      std::vector<GeometryTexture> ts;
      for (const auto& p : o->textures) ts.push_back(read_texture(p));
      write_png(o->out, train::texture_contact_sheet(ts, ch, o->tile));
      std::printf("wrote %s (%zu textures)\n", o->out.c_str(), ts.size());
    });
  }

  // ---- perm train -----------------------------------------------------------------------------------
  CLI::App* tr = app.add_subcommand("train", "training: the codec, texture pools, textures of hair folders");
  tr->require_subcommand(1);
  {
    struct Opts {
      train::CodecTrainOptions t;
      std::string out, head = default_head_dir(), coeffs_eval = "10,64";
      bool no_mirror = false;
      size_t eval_styles = 32, eval_strands = 2000;
    };
    auto o = std::make_shared<Opts>();
    CLI::App* c = tr->add_subcommand("codec", "fit the freq-PCA codec on the strands of many groom styles");
    c->add_option("--styles", o->t.styles, "training styles")->capture_default_str();
    c->add_option("--strands", o->t.strands_per_style, "strands per style")->capture_default_str();
    c->add_option("--first-index", o->t.first_index, "first training style index (seed)")->capture_default_str();
    c->add_option("--coeffs,-k", o->t.coeffs, "coefficients K (1..64)")->capture_default_str();
    c->add_flag("--no-mirror", o->no_mirror, "do not add the mirrored strands");
    c->add_option("--out,-o", o->out, "output codec (.safetensors)")->required();
    c->add_option("--eval-styles", o->eval_styles, "held-out styles to evaluate on afterwards (0 = none)")
        ->capture_default_str();
    c->add_option("--eval-strands", o->eval_strands, "strands per held-out style")->capture_default_str();
    c->add_option("--head", o->head, "head directory")->capture_default_str();
    c->callback([o] {
      o->t.mirror = !o->no_mirror;
      check_writable(o->out);
      const Head head = Head::load(o->head);
      auto line = std::make_shared<train::ProgressLine>(o->t.styles, "styles");
      const StrandCodec codec = train::train_codec(head, o->t, progress_callback(line));
      codec.save(o->out);
      std::printf("fitted %d coefficients on %llu strands (%zu styles%s); wrote %s\n", codec.num_coeffs(),
                  (unsigned long long)codec.info().num_strands_fitted, o->t.styles,
                  o->t.mirror ? ", with mirrors" : "", o->out.c_str());
      if (o->eval_styles > 0) {
        std::vector<int> ks = parse_int_list(o->coeffs_eval, "--coeffs", 1, codec.num_coeffs());
        print_codec_eval(train::eval_codec(codec, head, ks, o->eval_styles, o->eval_strands));
      }
    });
  }
  {
    struct Opts {
      std::string codec, out, head = default_head_dir();
      uint64_t first = 0, count = 16;
      int resolution = 256;
      bool held_out = false;
    };
    auto o = std::make_shared<Opts>();
    CLI::App* c = tr->add_subcommand("pool", "write (or complete) a pool of groom textures on disk; resumable");
    c->add_option("--codec", o->codec, "strand codec")->required()->check(CLI::ExistingFile);
    c->add_option("--out,-o", o->out, "pool directory (created)")->required();
    c->add_option("--first", o->first, "first style index")->capture_default_str();
    c->add_option("--count", o->count, "number of styles")->capture_default_str();
    c->add_option("--resolution", o->resolution, "texture resolution")->capture_default_str();
    c->add_flag("--held-out", o->held_out, "held-out styles (seeds 1e9 + index) instead of training styles");
    c->add_option("--head", o->head, "head directory")->capture_default_str();
    c->callback([o] {
      const StrandCodec codec = StrandCodec::load(o->codec);
      const Head head = Head::load(o->head);
      const train::GroomTextureSource src(head, codec, o->resolution, o->held_out);
      auto line = std::make_shared<train::ProgressLine>(o->count, "textures");
      const size_t made = train::build_texture_pool(o->out, src, o->first, o->count, progress_callback(line));
      std::printf("%s: %zu textures made, %llu already there\n", o->out.c_str(), made,
                  (unsigned long long)(o->count - made));
    });
  }
  {
    struct Opts {
      std::string dir, cache, codec, from_frame = "blender", head = default_head_dir();
      train::HairFolderOptions h;
    };
    auto o = std::make_shared<Opts>();
    CLI::App* c = tr->add_subcommand("hair-folder", "fit and cache the textures of a folder of hair files");
    c->add_option("dir", o->dir, "folder of .data .hair .ply files")->required();
    c->add_option("--codec", o->codec, "strand codec (64 coefficients, our frame)")->required()->check(CLI::ExistingFile);
    c->add_option("--cache", o->cache, "cache directory for the textures (created)")->required();
    c->add_option("--from-frame", o->from_frame, "frame of the hair files: blender | perm | usc")->capture_default_str();
    c->add_flag("--mirror", o->h.mirror, "also fit the mirrored hairstyles");
    c->add_option("--iterations", o->h.fit.iterations, "Adam steps per texture")->capture_default_str();
    c->add_option("--resolution", o->h.fit.resolution, "texture resolution")->capture_default_str();
    c->add_option("--head", o->head, "head directory")->capture_default_str();
    c->callback([o] {
      o->h.frame = frame_from_name(o->from_frame);
      const StrandCodec codec = StrandCodec::load(o->codec);
      const Head head = Head::load(o->head);
      const size_t n = train::fit_hair_folder(o->dir, o->cache, head, codec, o->h,
                                              [](size_t done, size_t total, const std::string& path) {
                                                std::printf("[%zu/%zu] %s\n", done, total, path.c_str());
                                                std::fflush(stdout);
                                              });
      std::printf("%zu textures fitted into %s\n", n, o->cache.c_str());
    });
  }

  // ---- perm eval-codec ------------------------------------------------------------------------------
  {
    struct Opts {
      std::string codec, coeffs = "10,64", head = default_head_dir();
      size_t styles = 32, strands = 2000;
    };
    auto o = std::make_shared<Opts>();
    CLI::App* c = app.add_subcommand("eval-codec", "codec position/curvature error on held-out groom styles");
    c->add_option("codec", o->codec, "codec (.safetensors)")->required()->check(CLI::ExistingFile);
    c->add_option("--coeffs,-k", o->coeffs, "comma-separated coefficient counts")->capture_default_str();
    c->add_option("--styles", o->styles, "held-out styles (seeds 1e9 + 0..)")->capture_default_str();
    c->add_option("--strands", o->strands, "strands per style")->capture_default_str();
    c->add_option("--head", o->head, "head directory")->capture_default_str();
    c->callback([o] {
      const StrandCodec codec = StrandCodec::load(o->codec);
      const std::vector<int> ks = parse_int_list(o->coeffs, "--coeffs", 1, codec.num_coeffs());
      const Head head = Head::load(o->head);
      print_codec_eval(train::eval_codec(codec, head, ks, o->styles, o->strands));
    });
  }
}

}  // namespace perm::cli
