// The pybind11 module `perm._perm`. Each area binds itself in bind_<area>.cpp.
#include "bindings.h"

PYBIND11_MODULE(_perm, m) {
  m.doc() = "Native core of Perm Hair: strands, hair files, freq-PCA codec, head and scalp, groom engine.";
  m.attr("__version__") = PERM_VERSION;
  perm::py::bind_hair(m);
  perm::py::bind_io(m);
  perm::py::bind_codec(m);
  perm::py::bind_scalp(m);
  perm::py::bind_groom(m);
  perm::py::bind_fit(m);
  perm::py::bind_train(m);
  perm::py::bind_model(m);
  perm::py::bind_trainers(m);
  perm::py::bind_eval(m);
}
