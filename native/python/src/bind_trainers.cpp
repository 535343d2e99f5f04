// Bindings for perm/train/trainers.h: the whole training pipeline (`perm train all`) from Python. The call
// releases the GIL; losses come back as float64 arrays (steps, columns).
#include "bindings.h"
#include "perm/train/trainers.h"

namespace perm::py {

void bind_trainers(pyb::module_& m) {
  m.def(
      "train_all",
      [](const std::string& config, const std::string& out_dir, uint64_t steps_guide, uint64_t steps_superres,
         uint64_t steps_vae, size_t pool, int threads, int batch, uint64_t seed, const std::string& codec,
         const std::string& head_dir, uint64_t checkpoint_every, uint64_t snapshot_every, bool progress) {
        train::PipelineOptions o;
        o.config = config, o.out_dir = out_dir, o.steps_guide = steps_guide, o.steps_superres = steps_superres;
        o.steps_vae = steps_vae, o.pool = pool, o.threads = threads, o.batch = batch, o.seed = seed;
        o.codec = codec, o.head_dir = head_dir, o.checkpoint_every = checkpoint_every;
        o.snapshot_every = snapshot_every, o.progress = progress;
        train::PipelineResult r;
        {
          pyb::gil_scoped_release release;
          r = train::train_all(o);
        }
        pyb::list results;
        for (auto& t : r.results) {
          pyb::dict d;
          d["trainer"] = t.trainer;
          d["first_step"] = t.first_step;
          d["last_step"] = t.last_step;
          d["loss_names"] = t.loss_names;
          std::vector<double> flat;
          for (const auto& row : t.losses) flat.insert(flat.end(), row.begin(), row.end());
          d["losses"] = to_numpy(std::move(flat), {pyb::ssize_t(t.losses.size()), pyb::ssize_t(t.loss_names.size())});
          d["seconds"] = t.seconds;
          results.append(d);
        }
        pyb::dict out;
        out["model_path"] = r.model_path;
        out["seconds"] = r.seconds;
        out["results"] = results;
        return out;
      },
      pyb::arg("config") = "compact", pyb::arg("out_dir"), pyb::arg("steps_guide") = 20000,
      pyb::arg("steps_superres") = 5000, pyb::arg("steps_vae") = 5000, pyb::arg("pool") = 256,
      pyb::arg("threads") = 0, pyb::arg("batch") = 4, pyb::arg("seed") = 1, pyb::arg("codec") = "",
      pyb::arg("head_dir") = "", pyb::arg("checkpoint_every") = 500, pyb::arg("snapshot_every") = 0,
      pyb::arg("progress") = false,
      PERM_DOC(train, train_all));
}

}  // namespace perm::py
