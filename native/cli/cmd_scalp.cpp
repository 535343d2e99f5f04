// Scalp sub-commands: head (regenerate the head assets), roots, scalp-mask, scalp-uv.
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#include "perm/assets.h"
#include "commands.h"
#include "perm/io.h"
#include "perm/register.h"
#include "perm/scalp.h"

namespace perm::cli {
namespace {



}  // namespace

void register_scalp_commands(CLI::App& app) {
  {
    auto* cmd = app.add_subcommand("head", "Generate the head mesh, scalp, mask, roots and head.json");
    auto out_dir = std::make_shared<std::string>("assets/head");
    auto cell = std::make_shared<float>(HeadParams{}.cell);
    cmd->add_option("--out-dir", *out_dir, "Output directory (created if missing)")->capture_default_str();
    cmd->add_option("--cell", *cell, "Polygonisation grid spacing, metres")->capture_default_str();
    // perm head fit MESH: our head registered onto any head mesh (a user head directory).
    struct FitOpts {
      std::string mesh, out_dir, units = "auto", up = "auto", facing = "none", faces, templ = default_head_dir();
    };
    auto fo = std::make_shared<FitOpts>();
    auto* fit = cmd->add_subcommand("fit", "Register our head onto any head mesh (OBJ; any units, up axis, topology) "
                                           "and write a user head directory that every --head option takes");
    fit->add_option("mesh", fo->mesh, "head or character mesh (.obj)")->required()->check(CLI::ExistingFile);
    fit->add_option("--out-dir", fo->out_dir, "user head directory to write (mesh.obj + registration.safetensors)")
        ->required();
    fit->add_option("--units", fo->units, "auto | m | cm | mm")->capture_default_str();
    fit->add_option("--up", fo->up, "auto | z | y: the mesh's up axis")->capture_default_str();
    fit->add_option("--facing", fo->facing, "none | +x | -x | +y | -y | +z | -z: where the face looks, preferred "
                                            "among orientations that fit nearly as well (Blender's front: -y)")
        ->capture_default_str();
    fit->add_option("--faces", fo->faces, "text file of the face indices (0-based, one per line) that may be the head's "
                                          "skin, e.g. a vertex group's faces");
    fit->add_option("--template", fo->templ, "our head (the model's template)")->capture_default_str();
    fit->callback([fo] {
      const Mesh mesh = read_mesh_obj(fo->mesh);
      const Head templ = Head::load(fo->templ);
      HeadFitOptions o;
      o.units = fo->units;
      o.up = fo->up;
      if (fo->facing != "none") {
        const std::string& f = fo->facing;
        if (f.size() != 2 || (f[0] != '+' && f[0] != '-') || f[1] < 'x' || f[1] > 'z')
          throw std::invalid_argument("--facing: expected none, +x, -x, +y, -y, +z or -z (got '" + f + "')");
        o.facing[f[1] - 'x'] = f[0] == '+' ? 1.f : -1.f;
      }
      if (!fo->faces.empty()) {
        std::ifstream in(fo->faces);
        if (!in) throw std::invalid_argument(fo->faces + ": cannot open");
        o.skin_faces.assign(mesh.num_faces(), 0);
        long long f;
        size_t line = 0;
        while (in >> f) {
          ++line;
          if (f < 0 || size_t(f) >= mesh.num_faces())
            throw std::invalid_argument(fo->faces + ": entry " + std::to_string(line) + " is face " + std::to_string(f) +
                                        ", the mesh has " + std::to_string(mesh.num_faces()));
          o.skin_faces[size_t(f)] = 1;
        }
        if (!in.eof()) throw std::invalid_argument(fo->faces + ": entry " + std::to_string(line + 1) + " is not a face index");
      }
      std::string last;
      o.progress = [&last](const std::string& stage, double) {
        if (stage != last) std::printf("  %s\n", stage.c_str()), std::fflush(stdout), last = stage;
        return true;
      };
      const UserHead h = UserHead::fit(mesh, templ, o);
      h.save(fo->out_dir);
      std::printf("%s: %zu vertices, %zu triangles, %zu scalp triangles (%.4g mesh units^2)\n", fo->mesh.c_str(),
                  mesh.num_vertices(), mesh.num_faces(), h.num_scalp_faces(), h.scalp_area());
      std::printf("registration: %s\n", h.registration().describe().c_str());
      std::printf("wrote %s/{mesh.obj,registration.safetensors}\n", fo->out_dir.c_str());
    });
    cmd->callback([out_dir, cell, cmd] {
      if (cmd->got_subcommand("fit")) return;
      std::filesystem::create_directories(*out_dir);
      HeadParams p;
      p.cell = *cell;
      const Head head = Head::generate(p);
      head.save(*out_dir);
      const auto& b = head.scalp_bounds();
      std::printf("head: %zu vertices, %zu triangles (%zu scalp)\n", head.mesh().num_vertices(),
                  head.mesh().num_faces(), head.num_scalp_faces());
      std::printf("centroid: %.6f %.6f %.6f m\n", head.centroid()[0], head.centroid()[1], head.centroid()[2]);
      std::printf("scalp bounds: u [%.6f, %.6f]  v [%.6f, %.6f]\n", b.u_min, b.u_max, b.v_min, b.v_max);
      std::printf("%s\n", head.measure().to_string().c_str());
      std::printf("wrote %s/{head.obj,scalp.obj,scalp_mask.png,head.json,roots_10k.txt}\n", out_dir->c_str());
    });
  }
  {
    auto* cmd = app.add_subcommand("roots", "Sample hair roots on the scalp (Perm root text format)");
    struct Opts { size_t count = 10000; uint64_t seed = 0; bool poisson = false; std::string out, head, mask; };
    auto o = std::make_shared<Opts>();
    o->head = default_head_dir();
    cmd->add_option("--count", o->count, "Number of roots (1..1000000)")->capture_default_str();
    cmd->add_option("--seed", o->seed, "Random seed")->capture_default_str();
    cmd->add_flag("--poisson", o->poisson, "Poisson-disk (blue noise) instead of uniform by area");
    cmd->add_option("--mask", o->mask, "Keep only roots on white texels of this PNG mask");
    cmd->add_option("--head", o->head, "Head directory (written by `perm head`)")->capture_default_str();
    cmd->add_option("--out", o->out, "Output root file (.txt)")->required();
    cmd->callback([o] {
      const Head head = Head::load(o->head);
      Image mask;
      if (!o->mask.empty()) mask = read_png(o->mask);
      float spacing = 0;
      const RootSet roots = head.sample_roots(o->count, o->seed, o->poisson, o->mask.empty() ? nullptr : &mask, &spacing);
      write_roots(o->out, roots);
      std::printf("wrote %zu roots to %s", roots.size(), o->out.c_str());
      if (o->poisson) std::printf(" (minimum spacing %.2f mm)", spacing * 1000);
      std::printf("\n");
    });
  }
  {
    auto* cmd = app.add_subcommand("scalp-mask", "Write the scalp mask (white where the uv maps onto the scalp)");
    auto out = std::make_shared<std::string>();
    auto size = std::make_shared<int>(256);
    auto head_dir = std::make_shared<std::string>(default_head_dir());
    cmd->add_option("--out", *out, "Output PNG")->required();
    cmd->add_option("--size", *size, "Texture size (2..4096)")->capture_default_str();
    cmd->add_option("--head", *head_dir, "Head directory")->capture_default_str();
    cmd->callback([out, size, head_dir] {
      const Image img = Head::load(*head_dir).scalp_mask(*size);
      write_png(*out, img);
      size_t white = 0;
      for (uint8_t v : img.pixels) white += v > 127;
      std::printf("wrote %s (%dx%d, %.1f%% scalp)\n", out->c_str(), img.width, img.height,
                  100.0 * white / img.pixels.size());
    });
  }
  {
    auto* cmd = app.add_subcommand("scalp-uv", "Map points (x y z per line, metres) to spherical and rescaled uv");
    auto in = std::make_shared<std::string>();
    auto head_dir = std::make_shared<std::string>(default_head_dir());
    cmd->add_option("--points", *in, "Text file with one point per line ('-' = stdin)")->required();
    cmd->add_option("--head", *head_dir, "Head directory")->capture_default_str();
    cmd->callback([in, head_dir] {
      const Head head = Head::load(*head_dir);
      std::ifstream file;
      std::istream* is = &std::cin;
      if (*in != "-") {
        file.open(*in);
        if (!file) throw std::runtime_error(*in + ": cannot open");
        is = &file;
      }
      std::string line;
      size_t line_no = 0;
      std::printf("# u v w u_hat v_hat\n");
      while (std::getline(*is, line)) {
        ++line_no;
        if (line.find_first_not_of(" \t\r") == std::string::npos || line[0] == '#') continue;
        std::istringstream ls(line);
        float p[3];
        if (!(ls >> p[0] >> p[1] >> p[2]))
          throw std::runtime_error(*in + ":" + std::to_string(line_no) + ": expected three numbers x y z");
        float uvw[3], uvh[2];
        cartesian_to_spherical(p, 1, head.centroid(), uvw);
        rescale_uv(uvw, 1, head.scalp_bounds(), uvh);
        std::printf("%.7f %.7f %.7f %.7f %.7f\n", uvw[0], uvw[1], uvw[2], uvh[0], uvh[1]);
      }
    });
  }
}

}  // namespace perm::cli
