// Image-fit sub-commands: camera (write a camera file), orientation-map, render-conditions, fit-image
// (the point-fitting skeleton; the model-side fit of theta/beta will take its place).
#include <atomic>
#include <cstdio>
#include <filesystem>
#include <memory>
#include <sstream>
#include <string>
#include <vector>

#include "perm/assets.h"
#include "cli_latents.h"
#include "cli_outputs.h"
#include "commands.h"
#include "perm/fit.h"
#include "perm/fit/image_fit_model.h"
#include "perm/model/perm.h"
#include <fstream>
#include <nlohmann/json.hpp>
#include "perm/io.h"
#include "perm/scalp.h"

namespace perm::cli {
namespace {


std::vector<float> parse_floats(const std::string& s, const char* what) {
  std::vector<float> v;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ',')) {
    try {
      size_t used = 0;
      v.push_back(std::stof(item, &used));
      if (used != item.size()) throw std::invalid_argument("");
    } catch (const std::exception&) {
      throw std::invalid_argument(std::string(what) + ": expected comma-separated numbers, got \"" + s + "\"");
    }
  }
  return v;
}

void head_box(const Head& head, float lo[3], float hi[3]) {
  const auto& v = head.mesh().vertices;
  for (int k = 0; k < 3; ++k) { lo[k] = v[k]; hi[k] = v[k]; }
  for (size_t i = 0; i < v.size(); i += 3)
    for (int k = 0; k < 3; ++k) { lo[k] = std::min(lo[k], v[i + k]); hi[k] = std::max(hi[k], v[i + k]); }
}

}  // namespace

void register_fit_commands(CLI::App& app) {
  {
    auto* cmd = app.add_subcommand("camera", "Write a camera file (look-at, our frame) for fit-image / render-conditions");
    struct Opts { std::vector<float> eye{0, -0.75f, 0.02f}, target{0, 0, 0.02f}, up{0, 0, 1}; float fov = 30;
                  int width = 512, height = 512; std::string out; };
    auto o = std::make_shared<Opts>();
    cmd->add_option("--eye", o->eye, "Camera position x y z (m)")->expected(3)->capture_default_str();
    cmd->add_option("--target", o->target, "Point looked at x y z (m)")->expected(3)->capture_default_str();
    cmd->add_option("--up", o->up, "Up direction x y z")->expected(3)->capture_default_str();
    cmd->add_option("--fov", o->fov, "Field of view across the larger side, degrees")->capture_default_str();
    cmd->add_option("--width", o->width, "Image width, pixels")->capture_default_str();
    cmd->add_option("--height", o->height, "Image height, pixels")->capture_default_str();
    cmd->add_option("--out", o->out, "Output camera JSON")->required();
    cmd->callback([o] {
      const fit::Camera c = fit::Camera::look_at(o->eye.data(), o->target.data(), o->up.data(), o->fov, o->width, o->height);
      fit::write_camera(o->out, c);
      std::printf("wrote %s (%dx%d, fx %.2f px)\n", o->out.c_str(), c.width, c.height, c.fx);
    });
  }
  {
    auto* cmd = app.add_subcommand("orientation-map", "Dense 2D orientation + confidence of an image (Gabor bank)");
    struct Opts { std::string image, out, npy, mask, wavelengths = "4,8,16"; int orientations = 32, iterations = 1; };
    auto o = std::make_shared<Opts>();
    cmd->add_option("IMAGE", o->image, "Input PNG")->required();
    cmd->add_option("--out", o->out, "Colour view PNG (hue = direction, brightness = confidence)")->required();
    cmd->add_option("--npy", o->npy, "Also write float32 (H, W, 2) [phi, confidence] as .npy");
    cmd->add_option("--mask", o->mask, "Hair mask PNG: darken the view outside it");
    cmd->add_option("--orientations", o->orientations, "Filter orientations")->capture_default_str();
    cmd->add_option("--wavelengths", o->wavelengths, "Filter wavelengths (px), comma-separated")->capture_default_str();
    cmd->add_option("--iterations", o->iterations, "1 = no refinement")->capture_default_str();
    cmd->callback([o] {
      const Image img = fit::read_image(o->image);
      fit::OrientationOptions oo;
      oo.orientations = o->orientations;
      oo.wavelengths = parse_floats(o->wavelengths, "--wavelengths");
      oo.iterations = o->iterations;
      std::vector<float> mask;
      if (!o->mask.empty()) {
        const Image m = fit::read_image(o->mask);
        mask = fit::hair_mask(img, &m, o->image, o->mask);
      }
      const fit::OrientationMap map = fit::orientation_map(fit::grey_of(img), img.width, img.height, oo);
      write_png(o->out, fit::orientation_image(map, mask.empty() ? nullptr : &mask));
      if (!o->npy.empty()) fit::write_orientation_npy(o->npy, map);
      double c = 0;
      for (float v : map.confidence) c += v;
      std::printf("wrote %s (%dx%d, mean confidence %.3f)\n", o->out.c_str(), img.width, img.height,
                  c / double(map.confidence.size()));
    });
  }
  {
    auto* cmd = app.add_subcommand("render-conditions", "Render a hair file's mask, depth, lines and orientation PNGs");
    struct Opts { std::string hair, camera, out, frame = "blender", head = default_head_dir(); float radius = 1.5f;
                  bool no_head = false; };
    auto o = std::make_shared<Opts>();
    cmd->add_option("HAIR", o->hair, "Hair file (.data .hair .ply .obj)")->required();
    cmd->add_option("--camera", o->camera, "Camera JSON")->required();
    cmd->add_option("--out", o->out, "Output directory (created)")->required();
    cmd->add_option("--frame", o->frame, "Frame of the hair file: blender, perm, usc")->capture_default_str();
    cmd->add_option("--radius", o->radius, "Strand footprint radius, pixels")->capture_default_str();
    cmd->add_option("--head", o->head, "Head directory: hair behind the head is hidden")->capture_default_str();
    cmd->add_flag("--no-head", o->no_head, "Render the hair alone (no occlusion by the head)");
    cmd->callback([o] {
      const fit::Camera cam = fit::read_camera(o->camera);
      Strands s = read_hair(o->hair);
      std::vector<float> occ;
      if (!o->no_head) occ = fit::occluder_depth(Head::load(o->head).bvh(), cam);
      convert_frame(s, frame_from_name(o->frame), Frame::Blender);
      std::filesystem::create_directories(o->out);
      fit::ConditionOptions co;
      co.raster.radius_px = o->radius;
      if (!occ.empty()) co.raster.occluder = &occ;
      const fit::ConditionImages im = fit::render_conditions(s, cam, co);
      fit::write_conditions(o->out, im);
      size_t on = 0;
      for (uint8_t v : im.mask.pixels) on += v > 127;
      std::printf("wrote %s/{mask,depth,lines,orientation}.png (%dx%d, %.1f%% hair, depth %.3f..%.3f m)\n",
                  o->out.c_str(), cam.width, cam.height, 100.0 * double(on) / double(im.mask.pixels.size()),
                  im.depth_near, im.depth_far);
    });
  }
  {
    auto* cmd = app.add_subcommand("fit-image",
                                   "Fit strands to an image + hair mask seen from a camera (points optimised directly)");
    struct Opts { std::string image, mask, camera, init, out, overlay, head = default_head_dir(), model, params;
                  int iterations = 150, warmup = 40; size_t roots = 4000; bool from_prior = false;
                  float lr = 1e-3f, orientation = 0.1f, radius = 1.5f;
                  float centre_lr = fit::LatentImageFitOptions{}.centre_learning_rate; };
    auto o = std::make_shared<Opts>();
    cmd->add_option("IMAGE", o->image, "Input PNG (its alpha is the hair mask unless --mask)")->required();
    cmd->add_option("--mask", o->mask, "Hair mask PNG (same size)");
    cmd->add_option("--camera", o->camera, "Camera JSON (perm camera)")->required();
    cmd->add_option("--model", o->model, "Perm model file: fit theta, beta (W+) instead of free points");
    cmd->add_option("--roots", o->roots, "with --model: roots sampled on the scalp")->capture_default_str();
    cmd->add_option("--warmup", o->warmup, "with --model: theta-only steps before --iterations joint ones")
        ->capture_default_str();
    cmd->add_option("--params", o->params, "with --model: write theta, beta (W+) as JSON");
    cmd->add_flag("--init-theta-from-prior", o->from_prior,
                  "with --model: start theta at the kernel theta prior's centre whose render matches the image best");
    cmd->add_option("--centre-lr", o->centre_lr,
                    "with --init-theta-from-prior: peak learning rate when the fit starts at a prior centre")
        ->capture_default_str();
    cmd->add_option("--init", o->init, "Initial hair file (our frame), e.g. from perm groom sample (without --model)");
    cmd->add_option("--out", o->out, "Fitted hair file")->required();
    cmd->add_option("--overlay", o->overlay, "Overlay PNG of the fit over the input");
    cmd->add_option("--head", o->head, "Head directory (penetration term, view check)")->capture_default_str();
    cmd->add_option("--iterations", o->iterations, "Adam iterations")->capture_default_str();
    cmd->add_option("--lr", o->lr, "Adam step, metres")->capture_default_str();
    cmd->add_option("--orientation", o->orientation, "Orientation loss weight (0 = mask only)")->capture_default_str();
    cmd->add_option("--radius", o->radius, "Strand footprint radius, pixels")->capture_default_str();
    cmd->callback([o] {
      // Everything is read and checked before the long work, the outputs first.
      check_hair_output("--out", o->out);
      check_output("--overlay", o->overlay);
      check_output("--params", o->params);
      const fit::Camera cam = fit::read_camera(o->camera);
      const Image img = fit::read_image(o->image);
      Image mask;
      if (!o->mask.empty()) mask = fit::read_image(o->mask);
      const Head head = Head::load(o->head);
      float lo[3], hi[3];
      head_box(head, lo, hi);
      if (o->model.empty() == o->init.empty())
        throw std::invalid_argument("fit-image: give exactly one of --model (fit theta, beta) and --init (free points)");
      std::unique_ptr<model::PermModel> pm;
      if (!o->model.empty()) {
        pm = std::make_unique<model::PermModel>(model::PermModel::load(o->model));
        pm->set_head(head);
      }
      const Strands init = o->init.empty() ? Strands{} : read_hair(o->init);
      fit::OrientationOptions oo;
      const fit::ImageTarget target = fit::make_target(img, o->mask.empty() ? nullptr : &mask, cam, lo, hi,
                                                       o->orientation > 0 ? &oo : nullptr, o->image, o->mask);
      fit::PointFitOptions fo;
      fo.iterations = o->iterations;
      fo.lr = o->lr;
      fo.raster.radius_px = o->radius;
      fo.weights.orientation = o->orientation;
      const std::vector<float> occ = fit::occluder_depth(head.bvh(), cam);  // the face hides hair behind it
      fo.raster.occluder = &occ;
      if (pm) {
        fit::LatentImageFitOptions lo;
        lo.warmup_steps = o->warmup;
        lo.steps = o->iterations;
        lo.raster = fo.raster;
        lo.weights = fo.weights;
        lo.init_theta_from_prior = o->from_prior;
        lo.centre_learning_rate = o->centre_lr;
        const RootSet roots = head.sample_roots(o->roots, 0);
        const fit::LatentImageFitResult r = fit::fit_image_latents(*pm, roots.positions, cam, target, &head.sdf_grid(), lo,
            {}, {}, [](int step, int total, const fit::ImageLossTerms& t) {
              if (step % 10 == 0 || step == total)
                std::printf("step %4d/%d  loss %.5f  IoU %.4f  orient %.4f  penetration %.3g\n", step, total, t.total,
                            t.iou, t.orientation, t.penetration);
              std::fflush(stdout);
              return true;
            });
        write_hair(o->out, r.strands);
        if (!o->overlay.empty()) {
          fit::RasterOutput ren;
          fit::image_loss(r.strands, cam, target, fo.raster, fo.weights, nullptr, nullptr, nullptr, &ren);
          write_png(o->overlay, fit::fit_overlay(target, ren));
        }
        if (!o->params.empty()) {
          nlohmann::json j;
          j["model"] = o->model;
          j["iou"] = r.best.iou;
          write_latents_json(o->params, *pm, r.theta, r.beta, j);
        }
        std::printf("wrote %s (IoU %.4f -> %.4f%s, best step %d, %.1f s)\n", o->out.c_str(), r.initial.iou,
                    r.best.iou, r.started_at_centre ? " from the theta prior's best centre" : "", r.best_step,
                    r.seconds);
        return;
      }
      const fit::PointFitResult r = fit::fit_points(init, cam, target, &head.sdf_grid(), fo,
          [](const fit::FitProgress& p) {
            if (p.iteration % 10 == 0 || p.iteration == p.iterations)
              std::printf("iter %4d/%d  loss %.5f  IoU %.4f  orient %.4f  penetration %.3g\n", p.iteration,
                          p.iterations, p.terms.total, p.terms.iou, p.terms.orientation, p.terms.penetration);
            std::fflush(stdout);
            return true;
          });
      write_hair(o->out, r.strands);
      if (!o->overlay.empty()) {
        fit::RasterOutput ren;
        fit::image_loss(r.strands, cam, target, fo.raster, fo.weights, nullptr, nullptr, nullptr, &ren);
        write_png(o->overlay, fit::fit_overlay(target, ren));
      }
      std::printf("wrote %s (best IoU %.4f, loss %.5f)\n", o->out.c_str(), r.best.iou, r.best.total);
    });
  }
}

}  // namespace perm::cli
