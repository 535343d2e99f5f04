// Bindings for perm/train/eval.h: `perm eval MODEL` from Python. The evaluation releases the GIL; the result
// is the JSON of eval_json as a dict plus the printed report under "report".
#include "perm/assets.h"
#include "bindings.h"
#include "perm/model/perm.h"
#include "perm/scalp.h"
#include "perm/train/eval.h"

namespace perm::py {

void bind_eval(pyb::module_& m) {
  m.def(
      "eval_model",
      [](const std::string& model_path, size_t held_out, size_t samples, size_t roots, size_t codec_strands,
         std::vector<float> psis, int k, uint64_t seed, size_t timing_roots, int timing_runs,
         const std::string& head_dir) {
        train::EvalOptions o;
        o.held_out = held_out, o.samples = samples, o.roots = roots, o.codec_strands = codec_strands;
        o.psis = std::move(psis), o.k = k, o.seed = seed, o.timing_roots = timing_roots, o.timing_runs = timing_runs;
        std::string report, json;
        {
          pyb::gil_scoped_release release;
          train::check_eval_options(o);  // before loading anything
          model::PermModel model = model::PermModel::load(model_path);
          const Head head = Head::load(head_dir.empty() ? perm::default_head_dir() : head_dir);
          train::ModelEval e = train::evaluate_model(model, head, o);
          e.model = model_path;
          report = train::eval_report(e);
          json = train::eval_json(e);
        }
        pyb::dict d = pyb::module_::import("json").attr("loads")(json);
        d["report"] = report;
        return d;
      },
      pyb::arg("model_path"), pyb::arg("held_out") = 32, pyb::arg("samples") = 64, pyb::arg("roots") = 2000,
      pyb::arg("codec_strands") = 2000, pyb::arg("psis") = std::vector<float>{1.f, 0.7f}, pyb::arg("k") = 3,
      pyb::arg("seed") = 0, pyb::arg("timing_roots") = 10000, pyb::arg("timing_runs") = 5, pyb::arg("head_dir") = "",
      PERM_DOC(perm, eval_model));
}

}  // namespace perm::py
